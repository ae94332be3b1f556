"""Offline replay (``biview-touch replay BAG --out DIR``): the node's pipeline and Predictor over a bag.

The bag's frames are fed to :class:`~biview_touch_ros.stream.pipeline.StreamPipeline` (the one frame ->
pair -> window path, shared with the live node and the window cache), configured by the node's
:class:`~biview_touch_ros.stream.settings.StreamSettings` (``config/node.yaml``), in live arrival
order (:func:`~biview_touch_ros.stream.pipeline.merged_frames`: by stamp, each stream keeping its recording
order), which (the synchronizer's documented property) produces the same pairs as any in-order live
arrival, so online and offline predictions on one bag agree. Labels, when the bag has force / pose
topics, come from the window cache's label functions
(:func:`~biview_touch_ros.data.label_alignment.session_label_inputs`,
:func:`~biview_touch_ros.data.label_alignment.window_labels`), so replay metrics and cache labels
agree; the metrics are the evaluation's (:func:`biview_touch_ros.train.scoring.score`, its key
vocabulary).

Faults, as ``windows`` handles them (the same options, ``commands.bag_args``):
a malformed frame is dropped and counted per topic and reason (``summary.json`` ``frame_drops``,
one ``frame drops:`` line) and the other frames are used; ``--strict`` aborts on the first one.
``--salvage`` reads a truncated MCAP up to its intact part (``salvaged``). A raw glove's integer
taxel topics are converted by ``--calibration FILE`` (default: node.yaml's ``calibration_path``),
the node's conversion (:mod:`biview_touch_ros.stream.glove_input`). The paired frame rate is
checked against the checkpoint's training frame rate with the one rate rule
(:func:`~biview_touch_ros.stream.pipeline.rate_mismatch`, node.yaml's ``frame_rate_tolerance``): a mismatch
is an error naming both rates unless ``--accept-rate`` (then it is recorded in ``rate``).
``--resample`` (or node.yaml ``resample: true``) resamples each glove to that rate before pairing,
as the node does (:class:`~biview_touch_ros.stream.pipeline.StreamResampler`), so the check passes.

Outputs (:func:`replay_bag`): ``predictions.csv`` (``window, generation, stamp_ns`` then one column
per ``prediction_names`` entry), ``predictions.npz`` (stamps, names, values (N, F) and the per-head
arrays phase_probs (N,2,6), contact_prob (N,2), transition_probs (N,2,H), force (N,2),
wrist_motion_probs (N,4), plus the labels when derivable), ``metrics.json`` (when the bag has
force / pose topics; :func:`replay_metrics`) and ``summary.json`` (counts, ``frame_drops``
``{topic: {reason: n}}``, ``pipeline_drops`` ``{side: {reason: n}}``, ``pair_dt``, ``reset_log``,
``rate``, ``salvaged``, ``failed_bags``).

No ROS import here: this module is part of the ML core.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.stream.glove_input import GloveCalibration
from biview_touch_ros.stream.pipeline import StreamPipeline, WindowJob, rate_mismatch, span_rate_hz, stream_recording
from biview_touch_ros.stream.settings import StreamSettings

#: the force / pose topic roles (labels), passed to ``read_glove_streams`` as ``<role>_topic``
_LABEL_ROLES = ("left_force", "right_force", "left_pose", "right_pose")


class ReplayError(ValueError):
    """Replay cannot run: bad arguments, a model/bag mismatch (window, frame rate)."""


def model_rate_hz(predictor: Any) -> float:
    """The frame rate (Hz) the predictor's model was trained at: the checkpoint's ``frame_rate_hz``,
    else the model config's ``heads.rate_hz``."""
    rate = getattr(predictor, "frame_rate_hz", None)
    return float(rate) if rate else float(predictor.cfg.heads.rate_hz)


@dataclass
class ReplayResult:
    """What :func:`replay_bag` produced (``metrics``: :func:`replay_metrics`, or None without labels)."""

    out_dir: Path
    windows: int
    stamps_ns: np.ndarray
    values: np.ndarray
    names: list[str]
    metrics: dict[str, Any] | None
    summary: dict[str, Any] = field(default_factory=dict)


#: the Predictor's batch arrays (``BatchPrediction``) -> the scorer's prediction keys
SCORER_KEYS = {"phase_probs": "phase", "contact_prob": "contact", "transition_probs": "transition",
               "force": "force", "wrist_motion_probs": "wrist"}


def replay_metrics(labels: dict[str, np.ndarray], batch: dict[str, np.ndarray],
                   horizons_ms: Sequence[int]) -> dict[str, dict[str, float | int | None]]:
    """Metrics of predictions against labels: :func:`biview_touch_ros.train.scoring.score_by_hand`.

    Args:
        labels: the windows' labels by :func:`~biview_touch_ros.data.label_alignment.window_labels`
            (``phase_left`` ... (M,), ``transition_*`` (M, H)); -1 = missing, left out by the metrics.
        batch: the Predictor's arrays of the same windows (:data:`HEAD_ARRAYS`: ``phase_probs``
            (M, 2, 6), ``contact_prob`` (M, 2), ``transition_probs`` (M, 2, H), ``force`` (M, 2) N,
            ``wrist_motion_probs`` (M, 4)).
        horizons_ms: transition horizons (H; key names).

    Returns:
        ``{"both" | "left" | "right": {key: value}}`` in the scorer's key vocabulary
        (``phase.bacc``, ``contact.acc``, ``transition.500ms.auprc``, ``force.mae``, ``phase.n`` ...);
        a metric without labelled windows (or undefined, e.g. AUPRC without a positive) is None.
    """
    from biview_touch_ros.data.label_alignment import stack_hands
    from biview_touch_ros.train.scoring import score_by_hand

    preds = {SCORER_KEYS[k]: np.asarray(v) for k, v in batch.items() if k in SCORER_KEYS}
    scored = score_by_hand(preds, stack_hands(labels), horizons_ms)
    return {group: {k: _finite_or_none(v) for k, v in rec.items()} for group, rec in scored.items()}


def _finite_or_none(v: float | int) -> float | int | None:
    if isinstance(v, int):
        return v
    return float(v) if math.isfinite(v) else None


def replay_bag(
    bag: str | os.PathLike,
    out_dir: str | os.PathLike,
    predictor: Any,
    config: StreamSettings,
    left_topic: str | None = None,
    right_topic: str | None = None,
    batch_size: int = 64,
    *,
    topics: Mapping[str, str | None] | None = None,
    strict: bool = False,
    salvage: bool = False,
    accept_rate: bool = False,
    calibration: GloveCalibration | None = None,
) -> ReplayResult:
    """Run the node's pipeline and the Predictor over a bag without ROS transport; write the results.

    ``config``: the node's stream settings (:meth:`StreamSettings.from_node_config`, ``config/node.yaml``).
    Writes the files of the module docstring's *Outputs* into ``out_dir``. Deterministic: same bag,
    model and config -> same files.

    Args:
        topics: role -> topic (``left``, ``right``, ``left_force``, ``right_force``, ``left_pose``,
            ``right_pose``; a role left out or None: its default topic); ``left_topic`` /
            ``right_topic`` are the same for the taxel topics.
        strict: abort on the first malformed frame (default: drop and count it).
        salvage: read a truncated / corrupt MCAP up to its intact part.
        accept_rate: replay even when the bag's paired frame rate is not the model's (recorded in ``rate``).
        calibration: converts raw (integer) taxel topics, as the node's ``calibration_path`` does
            (:func:`~biview_touch_ros.stream.calibration_lookup.offline_calibration`); recorded in ``calibration``.

    Raises:
        ReplayError: window or frame-rate mismatch; BagError: the bag cannot be used.
    """
    from biview_touch_ros.data.bagio import read_glove_streams
    from biview_touch_ros.serving.inference import prediction_names

    bag_path = Path(bag)
    out = Path(out_dir)
    if predictor.window != config.window:
        raise ReplayError(f"model window T={predictor.window} but the replay config has window={config.window}")
    role_topic = _role_topics(left_topic, right_topic, topics)
    streams = read_glove_streams(bag_path, role_topic["left"], role_topic["right"], num_taxels=predictor.num_taxels,
                                 strict=strict, salvage=salvage, calibration=calibration,
                                 **{f"{r}_topic": role_topic[r] for r in _LABEL_ROLES})
    model_hz = model_rate_hz(predictor)
    pipe = StreamPipeline.from_settings(config, predictor.num_taxels, keep_pairs=True, model_rate_hz=model_hz)
    names = prediction_names(predictor.horizons_ms)
    heads, meta = _predict_stream(pipe, streams, predictor, batch_size)
    pairs = pipe.pair_stamps()
    measured, warning = _check_rate(bag_path, pairs, model_hz, config.rate_tolerance, accept_rate)
    n = len(meta["stamp_ns"])
    arrays = _head_arrays(heads, len(predictor.horizons_ms))
    stamps = np.asarray(meta["stamp_ns"], dtype=np.int64)
    values = _flat_values(arrays)
    pair_index = np.stack(meta["pair_index"]) if n else np.zeros((0, config.window), np.int64)
    labels = (_labels(streams, pairs, pair_index, predictor.horizons_ms, bag_path, pipe.resample_hz is not None)
              if n else None)
    metrics = replay_metrics(labels, arrays, predictor.horizons_ms) if labels is not None else None
    out.mkdir(parents=True, exist_ok=True)
    _write_predictions(out, names, meta, stamps, values, arrays, labels)
    rate = {"measured_hz": None if measured is None else round(measured, 4), "model_hz": model_hz,
            "tolerance": config.rate_tolerance, "warning": warning, "accepted": warning is not None}
    summary = _summary(bag_path, predictor, config, pipe, streams, n, role_topic, rate, labels is not None,
                       {"strict": strict, "salvage": salvage, "accept_rate": accept_rate}, calibration)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    if metrics is not None:
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return ReplayResult(out, n, stamps, values, names, metrics, summary)


def _check_rate(bag_path: Path, pairs: np.ndarray, model_hz: float, tolerance: float,
                accept_rate: bool) -> tuple[float | None, str | None]:
    """(measured paired rate Hz, mismatch warning); a mismatch is a :class:`ReplayError` unless ``accept_rate``."""
    measured = span_rate_hz(pairs[:, 2])  # resampled (config.resample): the model's rate
    warning = rate_mismatch(measured, model_hz, tolerance)
    if warning is not None and not accept_rate:
        raise ReplayError(
            f"bag {bag_path}: {warning}; the model was trained on {model_hz:g} Hz frames (the checkpoint's frame "
            "rate), so its windows and horizons would span other times than it learned -- replay a bag recorded at "
            "that rate, or pass --accept-rate to replay anyway (the warning is recorded in summary.json)"
        )
    return measured, warning


def _role_topics(left_topic: str | None, right_topic: str | None,
                 topics: Mapping[str, str | None] | None) -> dict[str, str]:
    """Role -> topic: the given ones, the package's defaults for the rest; an unknown role is an error."""
    from biview_touch_ros.data.bagio import DEFAULT_TOPICS

    given = {**{"left": left_topic, "right": right_topic}, **{r: t for r, t in (topics or {}).items() if t}}
    unknown = sorted(set(given) - set(DEFAULT_TOPICS))
    if unknown:
        raise ReplayError(f"unknown topic role(s) {unknown}; expected some of {list(DEFAULT_TOPICS)}")
    return {r: given.get(r) or DEFAULT_TOPICS[r] for r in DEFAULT_TOPICS}


def _predict_stream(pipe: StreamPipeline, streams: Any, predictor: Any, batch_size: int
                    ) -> tuple[dict[str, list[np.ndarray]], dict[str, list[Any]]]:
    """Feed the bag's frames through ``pipe`` in arrival order, predicting in batches of ``batch_size`` windows.

    Returns (head -> per-batch arrays, window metadata lists ``index``, ``generation``, ``stamp_ns``,
    ``pair_index``).
    """
    heads: dict[str, list[np.ndarray]] = {k: [] for k in HEAD_ARRAYS}
    meta: dict[str, list[Any]] = {"index": [], "generation": [], "stamp_ns": [], "pair_index": []}
    pending: list[WindowJob] = []

    def run(jobs: list[WindowJob]) -> None:
        if not jobs:
            return
        b = predictor.predict_batch(np.stack([j.left for j in jobs]), np.stack([j.right for j in jobs]),
                                    batch_size=batch_size)
        for k in HEAD_ARRAYS:
            heads[k].append(getattr(b, k))
        for j in jobs:
            meta["index"].append(j.index)
            meta["generation"].append(j.generation)
            meta["stamp_ns"].append(j.stamp_ns)
            meta["pair_index"].append(j.pair_index)
        jobs.clear()

    for job in stream_recording(pipe, streams.left.stamps_ns, streams.left.values, streams.right.stamps_ns,
                                streams.right.values, order="arrival",
                                sources={"left": streams.left, "right": streams.right}):
        pending.append(job)
        if len(pending) >= batch_size:
            run(pending)
    run(pending)
    return heads, meta


def _head_arrays(heads: Mapping[str, list[np.ndarray]], num_horizons: int) -> dict[str, np.ndarray]:
    """Per-head arrays of every window (empty ones shaped (0, ...) when the bag gave no window)."""
    H = num_horizons
    empty = {"phase_probs": (0, 2, 6), "contact_prob": (0, 2), "transition_probs": (0, 2, H), "force": (0, 2),
             "wrist_motion_probs": (0, 4)}
    return {k: (np.concatenate(v) if v else np.zeros(empty[k], np.float32)) for k, v in heads.items()}


def _write_predictions(out: Path, names: Sequence[str], meta: Mapping[str, list[Any]], stamps: np.ndarray,
                       values: np.ndarray, arrays: Mapping[str, np.ndarray],
                       labels: Mapping[str, np.ndarray] | None) -> None:
    """``predictions.csv`` and ``predictions.npz`` (with the labels when derivable)."""
    with open(out / "predictions.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["window", "generation", "stamp_ns", *names])
        for r in range(len(meta["stamp_ns"])):
            w.writerow([meta["index"][r], meta["generation"][r], int(stamps[r]),
                        *(f"{v:.9g}" for v in values[r].tolist())])
    npz: dict[str, Any] = {"stamp_ns": stamps, "names": np.asarray(names), "values": values,
                           "generation": np.asarray(meta["generation"], np.int64), **arrays}
    if labels is not None:
        npz.update({f"label_{k}": v for k, v in labels.items()})
    np.savez(out / "predictions.npz", **npz)


def _summary(bag_path: Path, predictor: Any, config: StreamSettings, pipe: StreamPipeline, streams: Any, n: int,
             role_topic: Mapping[str, str], rate: dict[str, Any], labelled: bool, options: dict[str, bool],
             calibration: GloveCalibration | None) -> dict[str, Any]:
    """``summary.json``: counts, pipeline state, the rate check (``rate`` + resampling), drops, salvage, session."""
    return {
        "bag": str(bag_path), "model_id": predictor.model_id, "config": config.to_dict(), "windows": n,
        "pairs": pipe.pairs_pushed, "pipeline_resets": pipe.resets,
        "reset_log": [[int(st), str(why)] for st, why in pipe.reset_log], "sync": pipe.sync.stats.as_dict(),
        "pair_dt": pipe.pair_dt.summary(), "rate": {**rate, "resampled": pipe.resample_stats()},
        "topics": role_topic,
        "frame_drops": streams.drops.as_dict(), "frame_drops_line": streams.drops.line(),
        "frame_drop_examples": streams.drop_examples(), "pipeline_drops": pipe.drops.as_dict(),
        "failed_bags": [], "salvaged": [r.as_dict() for r in streams.info.salvaged],
        "options": options,
        "calibration": None if calibration is None else calibration.describe(),
        "streams": streams.stats(), "session": streams.info.session and {
            k: streams.info.session.get(k) for k in ("session_id", "task", "participant", "split", "roles")},
        "labels": labelled, "label_topics_missing": list(streams.missing),
    }


HEAD_ARRAYS = ("phase_probs", "contact_prob", "transition_probs", "force", "wrist_motion_probs")


def _labels(streams: Any, pairs: np.ndarray, pair_index: np.ndarray, horizons_ms: Sequence[int],
            bag: Path, resampled: bool = False) -> dict[str, np.ndarray] | None:
    """Labels of the replayed windows by the window cache's rules; None when the bag has no force / pose topic.

    Args:
        streams: the bag's :class:`~biview_touch_ros.data.bagio.GloveStreams`.
        pairs: (P, 3) ``[left_stamp, right_stamp, pair_stamp]`` of every pair (:meth:`StreamPipeline.pair_stamps`).
        pair_index: (M, T) pair index of each window's frames.
        horizons_ms: transition horizons of the model (H).
        bag: the bag (messages).
        resampled: the frames were resampled to the model's rate (force is interpolated at their stamps).
    """
    from biview_touch_ros.data import labels as L
    from biview_touch_ros.data.label_alignment import session_label_inputs, window_labels
    from biview_touch_ros.data.windows_config import WindowsConfig

    if all(getattr(streams, r) is None for r in _LABEL_ROLES):
        return None
    wcfg = WindowsConfig.load()
    hands = session_label_inputs(streams, pairs, wcfg, bag, resampled)
    return window_labels(pair_index, hands, wcfg, L.horizon_frames(horizons_ms, wcfg.rate_hz), L.default_config())


def _flat_values(a: dict[str, np.ndarray]) -> np.ndarray:
    """(N, F) float64 in ``prediction_names`` order (the same flattening as ``Prediction.values``)."""
    n = a["phase_probs"].shape[0]
    cols = []
    for h in range(2):
        cols += [a["phase_probs"][:, h], a["contact_prob"][:, h, None], a["transition_probs"][:, h],
                 a["force"][:, h, None]]
    cols.append(a["wrist_motion_probs"])
    return np.concatenate(cols, axis=1).astype(np.float64) if n else np.zeros((0, sum(c.shape[1] for c in cols)))


def replay_fault_lines(summary: dict[str, Any]) -> list[str]:
    """The one-line fault reports of a replay: frame drops (always), pipeline drops, salvage, an accepted rate."""
    from biview_touch_ros.core.frame_faults import DropCounts

    lines = [f"frame drops: {summary['frame_drops_line']}"]
    pipe = DropCounts()
    pipe.merge(summary.get("pipeline_drops", {}))
    if pipe.total():
        lines.append(f"pipeline drops: {pipe.line()}")
    for r in summary.get("salvaged", []):
        lines.append(f"salvaged {r['file']}: {r['messages_recovered']} messages recovered, {r['lost_bytes']} bytes "
                     f"lost (last good log time {r['last_good_log_ns']} ns)")
    if summary["rate"]["warning"]:
        lines.append(f"rate accepted (--accept-rate): {summary['rate']['warning']}")
    return lines
