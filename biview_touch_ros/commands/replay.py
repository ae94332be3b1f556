"""``biview-touch replay BAG --out DIR``: the node's pipeline and Predictor over a bag
(:func:`biview_touch_ros.train.replay.replay_bag`), printing the fault lines and the metrics."""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.commands.bag_args import add_bag_input_arguments, bag_topics
from biview_touch_ros.core.vocab import DTYPE_CHOICES
from biview_touch_ros.serving.runtime_settings import RUNTIME_CHOICES
from biview_touch_ros.stream.calibration_lookup import offline_calibration
from biview_touch_ros.stream.settings import StreamSettings, ms_to_ns
from biview_touch_ros.stream.sync import SIDES
from biview_touch_ros.train.replay import ReplayError, replay_bag, replay_fault_lines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch replay``."""
    parser.add_argument("bag", help="bag directory, .mcap or .db3 file")
    parser.add_argument("--out", required=True, help="output directory (predictions.csv/.npz, metrics.json)")
    parser.add_argument("--model", default=None, help="checkpoint (default: the shipped models/biview_small.pt)")
    parser.add_argument("--layout", default=None, help="hand layout file (default: the shipped one)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=DTYPE_CHOICES,
                        help="compute dtype (auto: bf16 where the runtime and CPU compute it natively; with "
                             "--runtime auto, each candidate's own dtype)")
    parser.add_argument("--runtime", default="torch", choices=RUNTIME_CHOICES,
                        help="inference runtime (default: torch, eager); auto = the fastest that passes the check "
                             "against eager fp32 on the checkpoint's reference window (config/runtimes.yaml)")
    parser.add_argument("--runtime-cache-dir", default=None, metavar="DIR",
                        help="where converted / compiled models are cached (default: $BIVIEW_TOUCH_CACHE_DIR or "
                             "~/.cache/biview_touch_ros)")
    parser.add_argument("--stride", type=int, default=None, help="override the node's stride")
    parser.add_argument("--window", type=int, default=None, help="override the node's window T (must match the model)")
    parser.add_argument("--slop-ms", type=float, default=None, help="override the node's sync slop (ms)")
    parser.add_argument("--node-config", default=None, help="node parameter file (default: config/node.yaml)")
    add_bag_input_arguments(parser, topic_default="the package's", rate_of="the checkpoint's training frame rate")
    parser.add_argument("--batch-size", type=int, default=64, help="windows per forward pass")


def main(args: argparse.Namespace) -> int:
    """``biview-touch replay``; returns the exit code."""
    from biview_touch_ros.core.layout import HandLayout, LayoutError
    from biview_touch_ros.core.schema import ConfigError
    from biview_touch_ros.data.bagio import BagError
    from biview_touch_ros.serving.checkpoint import CheckpointError
    from biview_touch_ros.serving.inference import Predictor
    from biview_touch_ros.serving.runtimes import RuntimeBuildError, RuntimeCheckError

    try:
        cfg = StreamSettings.from_node_config(
            args.node_config, stride=args.stride, window=args.window,
            slop_ns=None if args.slop_ms is None else ms_to_ns(args.slop_ms), resample=args.resample or None)
        layout = HandLayout.from_file(args.layout) if args.layout else HandLayout.default()
        calibration = offline_calibration(args.calibration, args.node_config, layout)
        predictor = Predictor.from_checkpoint(args.model, device=args.device, dtype=args.dtype, layout=layout,
                                              runtime=args.runtime, cache_dir=args.runtime_cache_dir)
        print(f"runtime: {predictor.runtime_summary()}")
        res = replay_bag(args.bag, args.out, predictor, cfg, batch_size=args.batch_size, topics=bag_topics(args),
                         strict=args.strict, salvage=args.salvage, accept_rate=args.accept_rate,
                         calibration=calibration)
    except (ReplayError, ConfigError, BagError, CheckpointError, LayoutError, FileNotFoundError, RuntimeBuildError,
            RuntimeCheckError) as exc:
        print(f"biview-touch replay: {exc}", file=sys.stderr)
        return 2
    print(f"{res.windows} windows from {res.summary['pairs']} paired frames -> {res.out_dir}/predictions.csv")
    for line in replay_fault_lines(res.summary):
        print(line)
    if res.metrics is not None:
        for hand in SIDES:
            m = res.metrics[hand]
            print(f"  {hand}: phase acc {_fmt(m['phase.acc'])} bacc {_fmt(m['phase.bacc'])} (n={m['phase.n']}), "
                  f"contact bacc {_fmt(m['contact.bacc'])} auprc {_fmt(m['contact.auprc'])}, "
                  f"force mae {_fmt(m['force.mae'])} N")
        w = res.metrics["both"]
        print(f"  wrist: acc {_fmt(w['wrist.acc'])} bacc {_fmt(w['wrist.bacc'])} (n={w['wrist.n']})")
        print(f"  metrics -> {res.out_dir}/metrics.json")
    else:
        print("  no force / pose topics in the bag: no labels, no metrics")
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"
