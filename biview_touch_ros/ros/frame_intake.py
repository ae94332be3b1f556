"""The inference node's input path (executor thread): glove message -> frame -> stream pipeline -> worker.

Each message is size-checked before anything is converted (more than ``oversize_factor`` x a
frame's values: ``oversized``), decoded and validated (:func:`decode_frame`; a bad one is dropped,
counted per reason and logged throttled), offered to the node's
:class:`~biview_touch_ros.stream.pipeline.StreamPipeline` (held when the other glove is stale under
the ``flag`` policy), and every window the pipeline releases goes into the worker's latest-only
slot as a :class:`~biview_touch_ros.ros.telemetry.TimedJob`. No message stops the node.
"""

from __future__ import annotations

import ctypes
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray

from biview_touch_ros.core.frame_faults import DROP_TEXT, EXPECTED_REASONS, PIPELINE_LATER_REASONS, FrameError
from biview_touch_ros.ros.messages import image_stamp_ns, image_to_frame, int_multiarray_to_raw, multiarray_to_frame
from biview_touch_ros.ros.telemetry import NodeTelemetry, TimedJob
from biview_touch_ros.stream.glove_input import GloveCalibration
from biview_touch_ros.stream.pipeline import StreamPipeline, WindowJob

if TYPE_CHECKING:
    from biview_touch_ros.ros.inference_node import InferenceNode


def message_values(msg: Any) -> int:
    """How many values a glove message carries (an ``Image``: its data bytes / 4), read before any conversion."""
    n = len(msg.data)
    return n // 4 if isinstance(msg, Image) else n


def check_size(msg: Any, expected: int, oversize_factor: float, topic: str) -> None:
    """Refuse a message of more than ``oversize_factor`` x ``expected`` values (the frame's C or wiring width).

    Raises:
        FrameError: ``oversized``, naming both counts.
    """
    n = message_values(msg)
    if n > oversize_factor * expected:
        raise FrameError("oversized", f"{topic}: message carries {n} values, more than oversize_factor "
                                      f"{oversize_factor:g} x the {expected} of a frame; dropped before conversion")


def trim_heap() -> bool:
    """Hand the C heap's free memory back to the OS (glibc ``malloc_trim``); False where there is none."""
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def decode_frame(msg: Any, num_taxels: int, calibration: GloveCalibration | None, topic: str,
                 now_ns: Callable[[], int], oversize_factor: float = math.inf) -> tuple[np.ndarray, int, int]:
    """``(frame (C,) float32, stamp ns, saturated readings)`` of one glove message.

    An ``Image`` carries its sample stamp; the multiarrays are stamped ``now_ns()`` once decoded (arrival); raw integer
    counts go through ``calibration``. A message of more than ``oversize_factor`` x the values of a frame (C, raw
    counts: the calibration's wiring width) is refused before anything is converted (:func:`check_size`).

    Raises:
        FrameError: the message cannot be a frame (reason and text).
    """
    raw_input = not isinstance(msg, (Image, Float32MultiArray)) and calibration is not None
    check_size(msg, calibration.wiring_width if raw_input else num_taxels, oversize_factor, topic)
    if isinstance(msg, Image):
        return image_to_frame(msg, num_taxels, topic), image_stamp_ns(msg, topic), 0
    if isinstance(msg, Float32MultiArray):
        return multiarray_to_frame(msg, num_taxels, topic), now_ns(), 0
    if calibration is None:
        raise FrameError("undecodable", f"{topic}: raw counts but no calibration (calibration_path)")
    raw = int_multiarray_to_raw(msg, calibration.wiring_width, topic)
    frame, saturated = calibration.apply_counted(raw)  # finite by construction (checked at load)
    return frame, now_ns(), int(saturated)


def pair_arrival(tm: NodeTelemetry, job: WindowJob, now: float) -> float:
    """Callback entry (monotonic s) of the later-arriving frame of ``job``'s last pair; ``now`` if unknown.

    A synchronizer stamp's frame is the side's first offered frame stamped at or after it: the frame
    itself, or (resampling) the input frame that completed that grid stamp. A held side (``flag``
    policy) has none and does not count.
    """
    latest = None
    for side, stamp in (("left", int(job.left_stamps[-1])), ("right", int(job.right_stamps[-1]))):
        found = None
        for st, t in reversed(tm.arrivals[side]):
            if st < stamp:
                break
            found = t
        if found is not None and (latest is None or found > latest):
            latest = found
    return now if latest is None else min(latest, now)


class FrameIntake:
    """The input callback of ``node`` (its pipeline, layout, calibration, telemetry and worker)."""

    def __init__(self, node: InferenceNode) -> None:
        self._node = node

    def on_frame(self, side: str, msg: Any) -> None:
        """One message of ``side`` (``left`` / ``right``)."""
        now = time.monotonic()  # callback entry: the frame's arrival (latency stages)
        node = self._node
        pipeline, layout = node._pipeline, node._layout
        if pipeline is None or layout is None:
            return
        model_hz = node.model_rate_hz() if pipeline.resample_hz is not None else None
        if model_hz is not None and model_hz != pipeline.resample_hz:  # a hot-swapped model of another rate
            pipeline = node.rebuild_pipeline()
            node.get_logger().info(f"pipeline rebuilt: resampling to the new model's {pipeline.resample_hz:g} Hz")
        tm = node._tm
        tm.received[side] += 1
        other = "right" if side == "left" else "left"
        held = bool(tm.live.stale[other] and node.p.settings.stale.policy == "flag")
        tm.faults.received(side, now, held)
        decoded = self._decode(side, msg, layout.num_taxels)
        if decoded is None:
            return
        stamp, frame = decoded
        if tm.live.arrived(side, now):
            node.get_logger().info(f"{side} glove live again")
            pipeline.restart_windows(f"{side} glove recovered")
        tm.arrivals[side].append((stamp, now))
        self._offer(pipeline, side, stamp, frame, held, now)

    def _decode(self, side: str, msg: Any, num_taxels: int) -> tuple[int, np.ndarray] | None:
        """``(stamp, frame)``, or None after counting and logging the drop."""
        node, tm, topic = self._node, self._node._tm, f"{side}/taxels"
        try:
            frame, stamp, saturated = decode_frame(msg, num_taxels, node._calibration, topic,
                                                   lambda: node.get_clock().now().nanoseconds,
                                                   node.p.settings.oversize_factor)
        except FrameError as exc:
            if exc.reason == "oversized":  # its DDS history buffers are released later (InferenceNode)
                tm.note_oversized(side, time.monotonic())
            node._log.drop(side, exc.reason, str(exc), tm.count_drop(side, exc.reason))
            self._unusable(side)
            return None
        except Exception as exc:  # noqa: BLE001 - no message may stop the node
            node._log.drop(side, "undecodable", f"{topic}: {type(exc).__name__}: {exc}",
                           tm.count_drop(side, "undecodable"))
            self._unusable(side)
            return None
        tm.saturated[side] += saturated
        if node._calibration is not None and not isinstance(msg, (Image, Float32MultiArray)):
            tm.saturation[side].add(saturated, node._calibration.live_taxels)
        return stamp, frame

    def _unusable(self, side: str) -> None:
        """A received frame dropped by decoding: its stamp gap is no DDS loss (``lost``)."""
        if self._node._pipeline is not None:
            self._node._pipeline.note_unusable(side)

    def _offer(self, pipeline: StreamPipeline, side: str, stamp: int, frame: np.ndarray, held: bool,
               now: float) -> None:
        """Offer the frame to the pipeline; windows it releases go to the worker."""
        node, tm = self._node, self._node._tm
        pairs_before = pipeline.pairs_pushed
        drops_before = pipeline.drops.get(side)
        try:
            jobs = pipeline.add_held(side, stamp, frame) if held else pipeline.add(side, stamp, frame)
        except Exception as exc:  # noqa: BLE001 - no message may stop the node; counted and logged instead
            node._log.drop(side, "undecodable", f"{side}/taxels: the stream pipeline refused the frame stamped "
                           f"{stamp} ns: {type(exc).__name__}: {exc}", tm.count_drop(side, "undecodable"))
            return
        own_drop = pipeline.drops.get(side) != drops_before and self._log_pipeline_drops(pipeline, side, stamp)
        if not own_drop:
            tm.rates[side].tick(now)
        if jobs:
            released = time.monotonic()
            worker = node._worker
            if worker is not None:
                for job in jobs:
                    timed = TimedJob(job, pair_arrival(tm, job, now), now, released)
                    timed.queued = time.monotonic()
                    worker.submit(timed)
        if pipeline.pairs_pushed != pairs_before:
            tm.faults.paired(now, pipeline.pairs_pushed - pairs_before)

    def _log_pipeline_drops(self, pipeline: StreamPipeline, side: str, stamp: int) -> bool:
        """Log the pipeline's new drops of ``side``; True when the frame just offered was one of them."""
        own = False
        for reason, total in self._node._tm.new_pipeline_drops(pipeline, side):
            if reason in EXPECTED_REASONS:  # counted in /diagnostics, not a fault
                continue
            if reason in PIPELINE_LATER_REASONS:  # about earlier frames (resampler) or frames never received
                text = f"{side}/taxels: {DROP_TEXT[reason]} (up to the frame stamped {stamp} ns)"
            else:
                own = True
                what = pipeline.last_drop if pipeline.last_drop.startswith(reason) else DROP_TEXT.get(reason, reason)
                text = f"{side}/taxels: frame stamped {stamp} ns: {what}"
            self._node._log.drop(side, reason, text, total)
        return own
