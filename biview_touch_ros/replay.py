"""Offline replay (``biview-touch replay BAG --out DIR``): the node's pipeline and Predictor over a bag.

The bag's frames are fed to :class:`~biview_touch_ros.stream.StreamPipeline` (the one frame ->
pair -> window path, shared with the live node and the window cache) in live arrival order
(:func:`~biview_touch_ros.stream.merged_frames`: by stamp, each stream keeping its recording order),
which (the synchronizer's documented property) produces the same pairs as any in-order live
arrival, so online and offline predictions on one bag agree. Labels, when the bag has force / pose
topics, come from the window cache's label functions
(:func:`~biview_touch_ros.data.windows.session_label_inputs`,
:func:`~biview_touch_ros.data.windows.window_labels`), so replay metrics and cache labels agree.

No ROS import here: this module is part of the ML core.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.resources import config_path, load_settings
from biview_touch_ros.stream import StreamPipeline, WindowJob, stream_recording
from biview_touch_ros.sync import SIDES


@dataclass(frozen=True)
class ReplayConfig:
    """The node's stream settings (``config/node.yaml``, section ``inference_node``) used offline.

    Attributes:
        stride: S; slop_ns, queue_size, regression_tolerance_ns: synchronizer; stale_gap_ns: window
        restart gap (the node's ``stale.timeout_s``); window: T.
    """

    window: int
    stride: int
    slop_ns: int
    queue_size: int
    regression_tolerance_ns: int
    stale_gap_ns: int

    @classmethod
    def from_node_config(cls, path: str | os.PathLike | None = None, **overrides: Any) -> ReplayConfig:
        """Read the inference node's defaults (no ROS needed); keyword overrides win when not None."""
        p = config_path("node.yaml", path)
        doc = load_settings(p, ReplayError)
        try:
            prm = doc["inference_node"]["ros__parameters"]
            values = {
                "window": int(prm["window"]),
                "stride": int(prm["stride"]),
                "slop_ns": int(round(float(prm["sync"]["slop_ms"]) * 1e6)),
                "queue_size": int(prm["sync"]["queue_size"]),
                "regression_tolerance_ns": int(round(float(prm["sync"]["regression_tolerance_ms"]) * 1e6)),
                "stale_gap_ns": int(round(float(prm["stale"]["timeout_s"]) * 1e9)),
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise ReplayError(f"{p}: inference_node parameters incomplete or malformed ({exc!r})") from None
        values.update({k: v for k, v in overrides.items() if v is not None})
        for k in ("window", "stride", "queue_size"):
            if values[k] < 1:
                raise ReplayError(f"{k} must be >= 1, got {values[k]}")
        return cls(**values)


class ReplayError(ValueError):
    """Replay cannot run: bad arguments, a model/bag mismatch."""


@dataclass
class ReplayResult:
    """What :func:`replay_bag` produced."""

    out_dir: Path
    windows: int
    stamps_ns: np.ndarray
    values: np.ndarray
    names: list[str]
    metrics: dict[str, Any] | None
    summary: dict[str, Any] = field(default_factory=dict)


def evaluate_windows(labels: dict[str, np.ndarray], batch: dict[str, np.ndarray],
                     horizons_ms: Sequence[int]) -> dict[str, Any]:
    """Metrics of predictions against labels (missing labels, -1, are left out by the metric functions).

    Per hand: phase accuracy / balanced accuracy / macro-F1, contact accuracy and average precision,
    transition average precision per horizon, force MAE / RMSE (N); wrist motion accuracy /
    balanced accuracy. Each entry also reports its number of labelled windows ``n``.
    """
    from biview_touch_ros.train import metrics as M

    def guarded(fn: Any, *a: Any) -> float | None:
        try:
            return float(fn(*a))
        except ValueError:
            return None  # no labelled window, or one class only where the metric needs both

    out: dict[str, Any] = {}
    for h, hand in enumerate(SIDES):
        phase = labels[f"phase_{hand}"].astype(np.int64)
        pred_phase = batch["phase_probs"][:, h].argmax(axis=1)
        contact = labels[f"contact_{hand}"].astype(np.int64)
        force = labels[f"force_{hand}"].astype(np.float64)
        ok_force = force >= 0
        trans = labels[f"transition_{hand}"].astype(np.int64)
        out[hand] = {
            "phase": {"n": int((phase >= 0).sum()), "accuracy": guarded(M.accuracy, phase, pred_phase),
                      "balanced_accuracy": guarded(M.balanced_accuracy, phase, pred_phase),
                      "macro_f1": guarded(M.macro_f1, phase, pred_phase)},
            "contact": {"n": int((contact >= 0).sum()),
                        "accuracy": guarded(M.accuracy, contact, (batch["contact_prob"][:, h] >= 0.5).astype(int)),
                        "average_precision": guarded(M.average_precision, contact, batch["contact_prob"][:, h])},
            "transition_ap": {f"{int(ms)}ms": guarded(M.average_precision, trans[:, k],
                                                      batch["transition_probs"][:, h, k])
                              for k, ms in enumerate(horizons_ms)},
            "force": {"n": int(ok_force.sum()),
                      "mae_n": guarded(M.mae, force[ok_force], batch["force"][ok_force, h]),
                      "rmse_n": guarded(M.rmse, force[ok_force], batch["force"][ok_force, h])},
        }
    wrist = labels["wrist"].astype(np.int64)
    pred_wrist = batch["wrist_motion_probs"].argmax(axis=1)
    out["wrist"] = {"n": int((wrist >= 0).sum()), "accuracy": guarded(M.accuracy, wrist, pred_wrist),
                    "balanced_accuracy": guarded(M.balanced_accuracy, wrist, pred_wrist)}
    return out


def replay_bag(
    bag: str | os.PathLike,
    out_dir: str | os.PathLike,
    predictor: Any,
    config: ReplayConfig,
    left_topic: str | None = None,
    right_topic: str | None = None,
    batch_size: int = 64,
) -> ReplayResult:
    """Run the node's pipeline and the Predictor over a bag without ROS transport; write the results.

    Writes ``out_dir``/``predictions.csv`` (``window, generation, stamp_ns`` then one column per
    ``prediction_names`` entry), ``predictions.npz`` (stamps, names, values (N, F) and the per-head
    arrays phase_probs (N,2,6), contact_prob (N,2), transition_probs (N,2,H), force (N,2),
    wrist_motion_probs (N,4), plus the labels when derivable), ``metrics.json`` (when the bag has
    force / pose topics) and ``summary.json``. Deterministic: same bag, model and config -> same files.
    """
    from biview_touch_ros.data.bagio import DEFAULT_TOPICS, read_glove_streams
    from biview_touch_ros.inference import prediction_names

    bag_path = Path(bag)
    out = Path(out_dir)
    if predictor.window != config.window:
        raise ReplayError(f"model window T={predictor.window} but the replay config has window={config.window}")
    streams = read_glove_streams(bag_path, left_topic or DEFAULT_TOPICS["left"], right_topic or DEFAULT_TOPICS["right"],
                                 num_taxels=predictor.num_taxels)
    pipe = StreamPipeline(predictor.num_taxels, config.window, config.stride, config.slop_ns, config.queue_size,
                          config.regression_tolerance_ns, config.stale_gap_ns, keep_pairs=True)
    names = prediction_names(predictor.horizons_ms)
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
                                streams.right.values, order="arrival"):
        pending.append(job)
        if len(pending) >= batch_size:
            run(pending)
    run(pending)

    n = len(meta["stamp_ns"])
    H = len(predictor.horizons_ms)
    empty = {"phase_probs": (0, 2, 6), "contact_prob": (0, 2), "transition_probs": (0, 2, H), "force": (0, 2),
             "wrist_motion_probs": (0, 4)}
    arrays = {k: (np.concatenate(v) if v else np.zeros(empty[k], np.float32)) for k, v in heads.items()}
    stamps = np.asarray(meta["stamp_ns"], dtype=np.int64)
    values = _flat_values(arrays)
    pair_index = np.stack(meta["pair_index"]) if n else np.zeros((0, config.window), np.int64)
    labels = _labels(streams, pipe.pair_stamps(), pair_index, predictor.horizons_ms, bag_path) if n else None
    metrics = evaluate_windows(labels, arrays, predictor.horizons_ms) if labels is not None else None

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "predictions.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["window", "generation", "stamp_ns", *names])
        for r in range(n):
            w.writerow([meta["index"][r], meta["generation"][r], int(stamps[r]),
                        *(f"{v:.9g}" for v in values[r].tolist())])
    npz: dict[str, Any] = {"stamp_ns": stamps, "names": np.asarray(names), "values": values,
                           "generation": np.asarray(meta["generation"], np.int64), **arrays}
    if labels is not None:
        npz.update({f"label_{k}": v for k, v in labels.items()})
    np.savez(out / "predictions.npz", **npz)
    summary = {
        "bag": str(bag_path), "model_id": predictor.model_id, "config": asdict(config), "windows": n,
        "pairs": pipe.pairs_pushed, "pipeline_resets": pipe.resets, "sync": pipe.sync.stats.as_dict(),
        "streams": streams.stats(), "session": streams.info.session and {
            k: streams.info.session.get(k) for k in ("session_id", "task", "participant", "split", "roles")},
        "labels": labels is not None,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    if metrics is not None:
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return ReplayResult(out, n, stamps, values, names, metrics, summary)


HEAD_ARRAYS = ("phase_probs", "contact_prob", "transition_probs", "force", "wrist_motion_probs")


def _labels(streams: Any, pairs: np.ndarray, pair_index: np.ndarray, horizons_ms: Sequence[int],
            bag: Path) -> dict[str, np.ndarray] | None:
    """Labels of the replayed windows by the window cache's rules; None when the bag has no force / pose topic.

    Args:
        streams: the bag's :class:`~biview_touch_ros.data.bagio.GloveStreams`.
        pairs: (P, 3) ``[left_stamp, right_stamp, pair_stamp]`` of every pair (:meth:`StreamPipeline.pair_stamps`).
        pair_index: (M, T) pair index of each window's frames.
        horizons_ms: transition horizons of the model (H).
    """
    from biview_touch_ros.data import labels as L
    from biview_touch_ros.data import windows as W

    if all(getattr(streams, r) is None for r in ("left_force", "right_force", "left_pose", "right_pose")):
        return None
    wcfg = W.load_windows_config()
    hands = W.session_label_inputs(streams, pairs, wcfg, bag)
    return W.window_labels(pair_index, hands, wcfg, L.horizon_frames(horizons_ms, wcfg.rate_hz), L.default_config())


def _flat_values(a: dict[str, np.ndarray]) -> np.ndarray:
    """(N, F) float64 in ``prediction_names`` order (the same flattening as ``Prediction.values``)."""
    n = a["phase_probs"].shape[0]
    cols = []
    for h in range(2):
        cols += [a["phase_probs"][:, h], a["contact_prob"][:, h, None], a["transition_probs"][:, h],
                 a["force"][:, h, None]]
    cols.append(a["wrist_motion_probs"])
    return np.concatenate(cols, axis=1).astype(np.float64) if n else np.zeros((0, sum(c.shape[1] for c in cols)))


# ================================================================================ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch replay``."""
    parser.add_argument("bag", help="bag directory, .mcap or .db3 file")
    parser.add_argument("--out", required=True, help="output directory (predictions.csv/.npz, metrics.json)")
    parser.add_argument("--model", default=None, help="checkpoint (default: the shipped models/biview_small.pt)")
    parser.add_argument("--layout", default=None, help="hand layout file (default: the shipped one)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--stride", type=int, default=None, help="override the node's stride")
    parser.add_argument("--window", type=int, default=None, help="override the node's window T (must match the model)")
    parser.add_argument("--slop-ms", type=float, default=None, help="override the node's sync slop (ms)")
    parser.add_argument("--node-config", default=None, help="node parameter file (default: config/node.yaml)")
    parser.add_argument("--left-topic", default=None, help="left taxel topic (default /glove/left/taxels)")
    parser.add_argument("--right-topic", default=None, help="right taxel topic (default /glove/right/taxels)")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per forward pass")


def main(args: argparse.Namespace) -> int:
    """``biview-touch replay``; returns the exit code."""
    from biview_touch_ros.data.bagio import BagError
    from biview_touch_ros.inference import Predictor
    from biview_touch_ros.layout import HandLayout, LayoutError
    from biview_touch_ros.model.checkpoint import CheckpointError

    try:
        cfg = ReplayConfig.from_node_config(
            args.node_config, stride=args.stride, window=args.window,
            slop_ns=None if args.slop_ms is None else int(round(args.slop_ms * 1e6)))
        layout = HandLayout.from_file(args.layout) if args.layout else HandLayout.default()
        predictor = Predictor.from_checkpoint(args.model, device=args.device, dtype=args.dtype, layout=layout)
        res = replay_bag(args.bag, args.out, predictor, cfg, args.left_topic, args.right_topic, args.batch_size)
    except (ReplayError, BagError, CheckpointError, LayoutError, FileNotFoundError) as exc:
        print(f"biview-touch replay: {exc}", file=sys.stderr)
        return 2
    print(f"{res.windows} windows from {res.summary['pairs']} paired frames -> {res.out_dir}/predictions.csv")
    if res.metrics is not None:
        for hand in SIDES:
            m = res.metrics[hand]
            print(f"  {hand}: phase acc {_fmt(m['phase']['accuracy'])} (n={m['phase']['n']}), contact AP "
                  f"{_fmt(m['contact']['average_precision'])}, force MAE {_fmt(m['force']['mae_n'])} N")
        print(f"  wrist: acc {_fmt(res.metrics['wrist']['accuracy'])} (n={res.metrics['wrist']['n']})")
        print(f"  metrics -> {res.out_dir}/metrics.json")
    else:
        print("  no force / pose topics in the bag: no labels, no metrics")
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"
