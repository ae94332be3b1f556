"""The inference node's worker-thread side: run the Predictor on a window, publish ``~/prediction`` and ``~/markers``.

A window from before the latest pipeline reset (its generation is old, also when the reset came
while it was inferred) or arriving while a glove is stale under the ``stop`` policy is discarded
(counted). A prediction with any NaN / inf value is never published: it is counted
(``NodeTelemetry.withheld``), logged throttled, and the ``inference`` status of ``/diagnostics`` is
ERROR until ``diagnostics.output_error_hold_s`` after the last one. Every published window's times go to the node's
:class:`~biview_touch_ros.ros.telemetry.NodeTelemetry`; ``~/markers`` follow at most at
``markers.max_rate_hz``.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from biview_touch_ros.ros.markers import HandSummary
from biview_touch_ros.ros.messages import prediction_to_joint_state
from biview_touch_ros.ros.telemetry import TimedJob
from biview_touch_ros.stream.pipeline import WindowJob

if TYPE_CHECKING:
    from biview_touch_ros.ros.inference_node import InferenceNode


class PredictionPublisher:
    """The worker handlers of ``node``: :meth:`infer` per window, :meth:`on_error` per failure."""

    def __init__(self, node: InferenceNode) -> None:
        self._node = node

    def infer(self, timed: TimedJob) -> None:
        """Run the serving model on ``timed``'s window and publish the prediction (worker thread)."""
        started = time.monotonic()
        node, job = self._node, timed.job
        tm = node._tm
        pred, names = node._model.current()
        pipeline = node._pipeline
        if pred is None or pipeline is None:
            return
        if job.generation != pipeline.generation or (node.p.settings.stale.policy == "stop" and tm.live.any_stale):
            tm.discarded += 1
            return
        t0 = time.monotonic()
        out = pred.predict(job.left, job.right)
        t1 = time.monotonic()
        tm.infer_ms.add((t1 - t0) * 1e3)
        if job.generation != pipeline.generation:  # reset while inferring: the result is from old data
            tm.discarded += 1
            return
        values = out.values()
        if not np.isfinite(values).all():  # never published: counted, logged, /diagnostics ERROR for a while
            self._withhold(job, values, t1)
            return
        stale = (job.stale[0] or tm.live.stale["left"], job.stale[1] or tm.live.stale["right"])
        msg = prediction_to_joint_state(names, values, job.stamp_ns, stale=stale)
        built = time.monotonic()
        pub = node._pred_pub
        if pub is None or not node.context.ok():  # shutting down
            return
        pub.publish(msg)
        done = time.monotonic()
        latency_ms = (node.get_clock().now().nanoseconds - job.stamp_ns) / 1e6
        tm.record_published(timed, latency_ms, (started, t0, t1, built, done))
        self._maybe_publish_markers(job, out)

    def _withhold(self, job: WindowJob, values: np.ndarray, now: float) -> None:
        """A prediction with NaN / inf values: not published (nor its markers), counted and logged throttled."""
        node = self._node
        bad = int(np.count_nonzero(~np.isfinite(values)))
        total = node._tm.record_withheld(now)
        node._log.throttled("output_non_finite", "error",
                            f"model output non-finite on the window ending {job.stamp_ns} ns: {bad} of {values.size} "
                            f"values NaN/inf; not published [{total} windows withheld so far]")

    def _maybe_publish_markers(self, job: WindowJob, out: Any) -> None:
        node = self._node
        markers, pub, cfg = node._markers, node._marker_pub, node.p.settings.markers
        if not cfg.enabled or markers is None or pub is None:
            return
        now = time.monotonic()
        if now - node._tm.last_marker < 1.0 / cfg.max_rate_hz:
            return
        node._tm.last_marker = now
        summaries = {
            hand: HandSummary(h.phase, float(np.max(h.phase_probs)), float(h.contact_prob))
            for hand, h in (("left", out.left), ("right", out.right))
        }
        pub.publish(markers.build(job.stamp_ns, {"left": job.left[-1], "right": job.right[-1]}, summaries))

    def on_error(self, job: Any, exc: BaseException, tb: str) -> None:
        """An inference (or its publishing) raised: counted and logged throttled per exception type."""
        node = self._node
        if not node.context.ok():  # publishing raced the shutdown: not an inference failure
            return
        failure = node._tm.record_failure(exc)
        node._log.throttled(("inference_failure", type(exc).__name__), "error",
                            f"inference failed on the window ending {getattr(job, 'stamp_ns', '?')} ns: "
                            f"{failure} [{node._tm.failures} failures so far]")
