"""``biview-touch pretrain CACHE --out RUN``: self-supervised pretraining
(:class:`biview_touch_ros.train.pretrain.Pretrainer`), single process or under ``torchrun``."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from pathlib import Path

import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.train import distributed as dist_glue
from biview_touch_ros.train.config import DTYPES, TrainConfig
from biview_touch_ros.train.pretrain import CHECKPOINT_FILE, Pretrainer, PretrainError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``biview-touch pretrain``."""
    parser.add_argument("cache", help="window cache directory (from `biview-touch windows`)")
    parser.add_argument("--out", required=True, help="run directory (checkpoint, state, metrics, plots)")
    parser.add_argument("--config", default="small", help="train settings: name (config/train_<name>.yaml) or path")
    parser.add_argument("--layout", default=None,
                        help="hand layout YAML the cache was built with (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--variant", choices=("cross", "dense", "within", "no_sync", "no_layout"),
                        help="override the settings' variant")
    parser.add_argument("--steps", type=int, help="override the run length in optimizer steps")
    parser.add_argument("--epochs", type=float, help="override the run length in epochs of the split")
    parser.add_argument("--batch-size", type=int, help="override the global batch size")
    parser.add_argument("--seed", type=int, help="override the seed")
    parser.add_argument("--dtype", choices=DTYPES,
                        help="override the compute dtype (auto: bfloat16 where the CPU has native bf16, else float32)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN/train_state.pt")
    parser.add_argument("--stop-after", type=int, metavar="STEP",
                        help="stop at this step (schedules still span the run; continue later with --resume)")
    parser.add_argument("--budget-minutes", type=float, metavar="MIN",
                        help="stop resumably after this much wall time (continue later with --resume)")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads per process (0 = default)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the student step and the teacher (see `biview-touch bench --train`)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda", "auto"))
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    """Entry point of ``biview-touch pretrain``."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        cfg = TrainConfig.load(args.config).replace(variant=args.variant, steps=args.steps, epochs=args.epochs,
                                                    batch_size=args.batch_size, seed=args.seed, dtype=args.dtype)
    except ConfigError as exc:
        print(f"biview-touch pretrain: {exc}", file=sys.stderr)
        return 2
    ctx = dist_glue.init_distributed(args.device)
    try:
        layout = HandLayout.from_file(args.layout) if args.layout else None
        trainer = Pretrainer(args.cache, args.out, cfg, layout=layout, resume=args.resume, ctx=ctx,
                             progress=not args.no_progress, compile=args.compile)
        budget = None if args.budget_minutes is None else 60.0 * args.budget_minutes
        result = trainer.run(stop_after=args.stop_after, budget_s=budget)
    except (PretrainError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch pretrain: {exc}", file=sys.stderr)
        return 2
    finally:
        with contextlib.suppress(Exception):
            dist_glue.shutdown(ctx)
    if ctx.is_main:
        state = ("finished" if result.finished else
                 f"stopped at step {result.end_step}/{result.total_steps} ({result.stop_reason})")
        print(f"pretrain {cfg.variant} ({trainer.cfg.dtype}): {state}; steps {result.start_step}->{result.end_step} in "
              f"{result.seconds:.1f} s ({result.windows_per_s:.2f} windows/s); loss "
              f"{result.final.get('loss', float('nan')):.4f}; collapse warnings {result.collapse_warnings};"
              f" checkpoint {Path(args.out) / CHECKPOINT_FILE}")
    return 0
