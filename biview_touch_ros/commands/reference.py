"""``biview-touch reference CKPT [--cache DIR [--index N]] [--out FILE]``: embed a reference window and its
eager fp32 outputs into an existing checkpoint (weights and everything else unchanged)."""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.serving.checkpoint import CheckpointError
from biview_touch_ros.serving.frozen import OUTPUT_NAMES
from biview_touch_ros.serving.reference_embedding import embed_reference


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch reference``."""
    parser.add_argument("checkpoint", help="checkpoint with readout heads (e.g. models/biview_small.pt)")
    parser.add_argument("--cache", default=None, help="window cache to take the window from (default: a window "
                        "derived from the checkpoint's input statistics)")
    parser.add_argument("--index", type=int, default=None, help="window of --cache (default: the "
                        "validation window whose outputs are least saturated, among 64)")
    parser.add_argument("--out", default=None, help="write here instead of replacing the checkpoint")


def main(args: argparse.Namespace) -> int:
    """``biview-touch reference``; returns the exit code."""
    try:
        ref = embed_reference(args.checkpoint, args.out, cache=args.cache, index=args.index)
    except (CheckpointError, WindowsError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch reference: {exc}", file=sys.stderr)
        return 2
    print(f"reference embedded into {args.out or args.checkpoint}: {ref.source}")
    for name in OUTPUT_NAMES:
        print(f"  {name}: {[round(v, 6) for v in ref.outputs[name].flatten().tolist()]}")
    return 0
