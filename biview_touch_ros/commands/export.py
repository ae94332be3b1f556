"""``biview-touch export CKPT --format openvino|onnx --out DIR``: the frozen model as a deployable directory,
checked after writing (exit 2 when the exported model does not reproduce the reference outputs)."""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.serving.checkpoint import CheckpointError
from biview_touch_ros.serving.export import CHECK_BATCHES, ExportResult, export_model
from biview_touch_ros.serving.export_format import FORMATS
from biview_touch_ros.serving.frozen import OUTPUT_NAMES
from biview_touch_ros.serving.runtimes import RuntimeBuildError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch export``."""
    parser.add_argument("checkpoint", help="checkpoint with readout heads (e.g. models/biview_small.pt)")
    parser.add_argument("--format", required=True, choices=FORMATS, dest="fmt", help="openvino (IR .xml/.bin) or onnx")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--layout", default=None, help="hand layout file (default: the shipped one)")
    parser.add_argument("--runtimes-config", default=None, help="tolerances (default: config/runtimes.yaml)")


def main(args: argparse.Namespace) -> int:
    """``biview-touch export``; returns the exit code (2: an error, or the check beyond tolerance)."""
    try:
        layout = HandLayout.from_file(args.layout) if args.layout else None
        res = export_model(args.checkpoint, args.out, args.fmt, layout=layout, settings=args.runtimes_config)
    except (CheckpointError, ConfigError, LayoutError, RuntimeBuildError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch export: {exc}", file=sys.stderr)
        return 2
    _print_result(args, res)
    if not res.check.passed:
        print("biview-touch export: the exported model does not reproduce the reference outputs: "
              + "; ".join(res.check.failures()), file=sys.stderr)
        return 2
    return 0


def _print_result(args: argparse.Namespace, res: ExportResult) -> None:
    """The files written and every output's difference from the reference outputs with its tolerance."""
    files = sorted(p.name for p in res.out_dir.iterdir() if p.is_file())
    print(f"exported {args.checkpoint} -> {res.out_dir} ({args.fmt}: {', '.join(files)}) in {res.seconds:.1f} s")
    c = res.check
    print(f"check: the exported model on OpenVINO (float32, batch {' and '.join(map(str, CHECK_BATCHES))}) vs "
          f"the reference outputs ({c.reference}):")
    for n in OUTPUT_NAMES:
        ok = "ok" if c.max_abs_diff[n] <= c.tolerance[n] else "BEYOND TOLERANCE"
        print(f"  {n:<10} max abs diff {c.max_abs_diff[n]:.3g} (tolerance {c.tolerance[n]:.3g}) {ok}")
