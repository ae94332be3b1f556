"""The inference node's counters and meters, and the :class:`~biview_touch_ros.ros.diagnostics.NodeHealth` they give.

:class:`NodeTelemetry` owns everything the node counts (no ROS): per glove the input rate, frames
received, saturated readings and frames dropped by decoding (per reason), the drops of stream
pipelines replaced since, the recent arrivals (for each window's latency path), the staleness
tracker and the fault monitor; per published window the inference time, stamp -> publish latency,
its overhead and stages (:data:`~biview_touch_ros.ros.diagnostics.LATENCY_STAGES`); the inference,
discard and failure counts, and the windows withheld for a non-finite prediction.
:func:`node_health` gathers one snapshot from its owners: the telemetry, the stream pipeline
(:func:`pipeline_health`), the parameters, the model and the node.
Times are ``time.monotonic()`` seconds unless named otherwise.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from biview_touch_ros.core.frame_faults import FRAME_DROP_REASONS, DropCounts
from biview_touch_ros.ros.diagnostics import LATENCY_STAGES, FaultMonitor, NodeHealth, RateMeter, SampleStats
from biview_touch_ros.ros.node_settings import InferenceNodeParams
from biview_touch_ros.ros.staleness import StaleTracker
from biview_touch_ros.stream.glove_input import SaturationMeter
from biview_touch_ros.stream.pipeline import StreamPipeline, WindowJob, rate_mismatch
from biview_touch_ros.stream.sync import SIDES


@dataclass(slots=True)
class TimedJob:
    """A window on its way to the worker, with the monotonic times (``time.monotonic()`` s) it passed so far.

    Attributes:
        job: the window.
        arrival: callback entry of the later-arriving frame of the window's last pair.
        callback: callback entry of the frame whose offer released the window (>= ``arrival``).
        release: the stream pipeline returned the window.
        queued: the window went into the worker's latest-only slot.
    """

    job: WindowJob
    arrival: float
    callback: float
    release: float
    queued: float = 0.0

    @property
    def stamp_ns(self) -> int:
        """The window's stamp (ns)."""
        return self.job.stamp_ns


def _zeros() -> dict[str, dict[str, int]]:
    return {s: {r: 0 for r in FRAME_DROP_REASONS} for s in SIDES}


class NodeTelemetry:
    """The node's counters, meters, staleness tracker and fault monitor (see the module docstring).

    Args:
        cfg: the node's parameters (sample counts, queue bounds, stale timeout, fault limits).
        now: start time.
    """

    def __init__(self, cfg: InferenceNodeParams, now: float) -> None:
        n = cfg.diagnostics.latency_samples
        self.rates = {s: RateMeter() for s in SIDES}
        self.received = {s: 0 for s in SIDES}
        self.saturated = {s: 0 for s in SIDES}  # calibrated taxel readings at/above their saturation count
        self.saturation = self.new_saturation_meters(cfg)  # per raw glove: saturated fraction over recent frames
        self.frame_drops = _zeros()  # by decoding, per glove and reason
        self.infer_ms = SampleStats(n)
        self.latency_ms = SampleStats(n)
        self.overhead_ms = SampleStats(n)  # stamp -> publish minus inference, per window
        self.stage_ms = {k: SampleStats(n) for k in LATENCY_STAGES}
        # per glove: (stamp, callback entry) of the recent frames offered to the pipeline, for the arrival of
        # each window's last pair; a frame still undecided is among the side's last queue_size frames (plus
        # the ones the stamp gate holds back)
        recent = cfg.sync.queue_size + cfg.sync.outlier_confirm_frames
        self.arrivals: dict[str, collections.deque[tuple[int, float]]] = {
            s: collections.deque(maxlen=recent) for s in SIDES}
        self.inferences = 0
        self.discarded = 0
        self.failures = 0
        self.last_failure = ""
        self.withheld = 0  # windows whose prediction was not finite: never published
        self.last_withheld: float | None = None
        self.oversized_at: dict[str, float | None] = {s: None for s in SIDES}  # last oversized message, not released
        self.resubscribed = 0  # subscriptions recreated to release what oversized messages grew
        self.live = StaleTracker(cfg.stale.timeout_s, now)
        self.faults = self.new_fault_monitor(cfg, now)
        self.pipe_drops_base = DropCounts(SIDES)  # drops of pipelines replaced by a rebuild
        self.pipe_drops_seen = _zeros()  # the current pipeline's drops already logged
        self.last_marker = 0.0

    # ------------------------------------------------------------------ watch (activation, parameters)
    @staticmethod
    def new_fault_monitor(cfg: InferenceNodeParams, now: float) -> FaultMonitor:
        """A fresh :class:`FaultMonitor` of ``cfg``'s limits."""
        return FaultMonitor(cfg.diagnostics.limits, cfg.stale.timeout_s, now)

    def restart_watch(self, cfg: InferenceNodeParams, now: float) -> None:
        """Activation: staleness and faults watched from ``now``."""
        self.live = StaleTracker(cfg.stale.timeout_s, now)
        self.faults = self.new_fault_monitor(cfg, now)

    def set_limits(self, cfg: InferenceNodeParams) -> None:
        """Changed fault limits or stale timeout (parameter change)."""
        self.faults.set_limits(cfg.diagnostics.limits, cfg.stale.timeout_s)
        meter = self.saturation["left"]
        if (meter.window, meter.warn_fraction) != (cfg.input.saturation_window_frames,
                                                   cfg.input.saturation_warn_fraction):
            self.saturation = self.new_saturation_meters(cfg)

    @staticmethod
    def new_saturation_meters(cfg: InferenceNodeParams) -> dict[str, SaturationMeter]:
        """Per glove a :class:`SaturationMeter` of ``cfg``'s ``input.saturation_*``."""
        return {s: SaturationMeter(cfg.input.saturation_window_frames, cfg.input.saturation_warn_fraction)
                for s in SIDES}

    # ------------------------------------------------------------------ drops
    def count_drop(self, side: str, reason: str) -> int:
        """One frame of ``side`` dropped by decoding; returns that reason's count so far."""
        self.frame_drops[side][reason] += 1
        return self.frame_drops[side][reason]

    def retire(self, pipeline: StreamPipeline) -> None:
        """``pipeline`` is replaced: its drops keep counting in :meth:`frame_drop_counts`."""
        self.pipe_drops_base.merge(pipeline.drops)
        self.pipe_drops_seen = _zeros()

    def new_pipeline_drops(self, pipeline: StreamPipeline, side: str) -> Iterator[tuple[str, int]]:
        """``(reason, total so far)`` of each reason ``pipeline`` dropped ``side``'s frames for since the last call."""
        seen = self.pipe_drops_seen[side]
        for reason in FRAME_DROP_REASONS:
            n = pipeline.drops.get(side, reason)
            if n != seen[reason]:
                seen[reason] = n
                yield reason, n + self.pipe_drops_base.get(side, reason)

    def frame_drop_counts(self, pipeline: StreamPipeline | None) -> dict[str, dict[str, int]]:
        """Per glove and reason: frames dropped by decoding plus by the stream pipelines (every one so far)."""
        return {s: {r: self.frame_drops[s][r] + self.pipe_drops_base.get(s, r)
                    + (pipeline.drops.get(s, r) if pipeline is not None else 0) for r in FRAME_DROP_REASONS}
                for s in SIDES}

    # ------------------------------------------------------------------ published windows
    def record_published(self, timed: TimedJob, latency_ms: float, times: tuple[float, ...]) -> None:
        """One published window: its stamp -> publish latency (ms) and stages (:data:`LATENCY_STAGES`).

        ``times``: the worker's monotonic times (s): started, inference start, inference end, message built,
        publish returned.
        """
        self.inferences += 1
        self.faults.published(times[-1])
        path = (timed.arrival, timed.callback, timed.release, timed.queued, *times)
        stages = {name: (b - a) * 1e3 for name, a, b in zip(LATENCY_STAGES[1:], path[:-1], path[1:], strict=True)}
        stages["transport"] = latency_ms - (path[-1] - timed.arrival) * 1e3  # the ROS clock's part: before arrival
        self.latency_ms.add(latency_ms)
        self.overhead_ms.add(latency_ms - stages["inference"])
        for name, ms in stages.items():
            self.stage_ms[name].add(ms)

    def note_oversized(self, side: str, now: float) -> None:
        """An oversized message of ``side`` arrived at ``now``: its subscription's buffers are due for release."""
        self.oversized_at[side] = now

    def release_due(self, now: float, quiet_s: float) -> list[str]:
        """Sides whose last oversized message is ``quiet_s`` old (each returned once per burst)."""
        due = [s for s, t in self.oversized_at.items() if t is not None and now - t >= quiet_s]
        for s in due:
            self.oversized_at[s] = None
        self.resubscribed += len(due)
        return due

    def record_withheld(self, now: float) -> int:
        """A window's prediction was not finite (not published) at ``now``; returns the count so far."""
        self.withheld += 1
        self.last_withheld = now
        return self.withheld

    def record_failure(self, exc: BaseException) -> str:
        """An inference failed; returns its description (``Type: message``)."""
        self.failures += 1
        self.last_failure = f"{type(exc).__name__}: {exc}"
        return self.last_failure

    # ------------------------------------------------------------------ snapshot
    def snapshot(self, now: float, pipeline: StreamPipeline | None, cfg: InferenceNodeParams) -> dict[str, Any]:
        """The :class:`NodeHealth` fields the telemetry owns."""
        window_pairs = cfg.window + cfg.stride
        fill_hz = (pipeline.resample_hz if pipeline is not None else None) or cfg.frame_rate_hz
        pair_stall, inference_stall = self.faults.stalls(now, window_pairs / fill_hz, window_pairs)
        return dict(
            rates_hz={s: self.rates[s].rate(now) for s in SIDES},
            received=dict(self.received),
            frame_drops=self.frame_drop_counts(pipeline),
            inferences=self.inferences,
            discarded_after_reset=self.discarded,
            inference_failures=self.failures,
            last_failure=self.last_failure,
            outputs_withheld=self.withheld,
            withheld_age_s=None if self.last_withheld is None else max(0.0, now - self.last_withheld),
            inference_ms=self.infer_ms.percentiles(50, 99),
            latency_ms=self.latency_ms.percentiles(50, 99),
            overhead_ms=self.overhead_ms.percentiles(50, 99),
            stage_ms={k: v.percentiles(50, 99) for k, v in self.stage_ms.items()},
            stale=dict(self.live.stale),
            waiting=self.live.waiting(now),
            since_last_frame_s=self.live.since_last(now),
            limits=self.faults.limits,
            frame_window=dict(self.faults.frame_window),
            sync_window=dict(self.faults.sync_window),
            spacing_window=dict(self.faults.spacing_window),
            saturation={s: (m.fraction, m.frames, m.persistent(), m.warn_fraction)
                        for s, m in self.saturation.items() if m.frames},
            pair_stall=pair_stall,
            inference_stall=inference_stall,
        )


def pipeline_health(pipeline: StreamPipeline | None) -> dict[str, Any]:
    """The :class:`NodeHealth` fields the stream pipeline gives (empty / zero without one)."""
    if pipeline is None:
        return dict(sync={}, buffer_fill={s: 0 for s in SIDES}, pipeline_resets=0, last_reset_reason="",
                    pair_dt={}, pair_rate_hz=None)
    return dict(sync=pipeline.sync.stats.as_dict(), buffer_fill=pipeline.fill, pipeline_resets=pipeline.resets,
                last_reset_reason=pipeline.last_reset_reason, pair_dt=pipeline.pair_dt.summary(),
                pair_rate_hz=pipeline.pair_rate_hz())


def settings_health(cfg: InferenceNodeParams) -> dict[str, Any]:
    """The :class:`NodeHealth` fields the parameters give."""
    return dict(nominal_rate_hz=cfg.frame_rate_hz, min_rate_fraction=cfg.diagnostics.min_rate_fraction,
                window=cfg.window, stride=cfg.stride, stale_policy=cfg.stale.policy,
                rate_tolerance=cfg.frame_rate_tolerance, output_error_hold_s=cfg.diagnostics.output_error_hold_s)


def node_health(telemetry: NodeTelemetry, pipeline: StreamPipeline | None, cfg: InferenceNodeParams, now: float,
                model: dict[str, Any], node: dict[str, Any]) -> NodeHealth:
    """One snapshot of the node (what ``/diagnostics`` reports).

    Args:
        model: ``model_id``, ``model_rate_hz``, ``last_reload``, ``reload_failed`` of the serving model.
        node: ``node_name``, ``stamp_ns``, ``slot_dropped``, ``type_mismatches``, ``extra`` of the node.
    """
    piped = pipeline_health(pipeline)
    model_hz = model["model_rate_hz"]
    rate_problem = (rate_mismatch(piped["pair_rate_hz"], model_hz, cfg.frame_rate_tolerance)
                    if model_hz is not None else None)
    return NodeHealth(**telemetry.snapshot(now, pipeline, cfg), **piped, **settings_health(cfg), **model, **node,
                      rate_problem=rate_problem)
