"""``biview-touch windows BAG ... --out DIR``: bags -> window cache, then its label statistics.

Settings: ``config/windows.yaml`` (:class:`~biview_touch_ros.data.windows_config.WindowsConfig`),
with ``--stride`` / ``--window`` / ``--<role>-topic`` overrides; the build:
:func:`~biview_touch_ros.data.cache_writer.build_cache`.

Faults: malformed frames are dropped and counted per topic and reason (one ``frame drops:`` line,
``meta.json`` ``frame_drops``); a bag that cannot be used is listed (``failed bags:``, ``meta.json``
``failed_bags``) and the others are kept. Exit code 0 when at least one bag produced windows, 1
when none did (every bag failed, or the kept ones were too short) or on a bad argument / config.
``--strict`` aborts on the first malformed frame or failing bag; ``--salvage`` reads a truncated
MCAP up to its intact part; ``--accept-rate`` builds from a bag whose frame rate is not ``rate_hz``;
``--resample`` resamples each glove to ``rate_hz`` before pairing; ``--calibration FILE`` converts
a raw glove's integer taxel topics (default: the ``calibration_path`` of ``node_config``; the shared
options: :func:`biview_touch_ros.commands.bag_args.add_bag_input_arguments`).
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from biview_touch_ros.commands.bag_args import add_bag_input_arguments, bag_topics
from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import BagError
from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.data.cache_writer import build_cache, format_label_stats
from biview_touch_ros.data.windows_config import load_windows_config, shipped_or_path
from biview_touch_ros.stream.calibration_lookup import offline_calibration


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch windows`` arguments."""
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="bag directories, .mcap / .db3 files, or folders of bag directories (one session each)")
    parser.add_argument("--out", required=True, help="cache directory to create")
    parser.add_argument("--config", default=None, help="windows config YAML (default: shipped config/windows.yaml)")
    parser.add_argument("--stride", type=int, default=None, help="frames between windows (default: from config)")
    parser.add_argument("--window", type=int, default=None, help="frames per window T (default: model config)")
    parser.add_argument("--layout", default=None, help="hand layout YAML (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--labels-config", default=None, help="label rules YAML (default: config/labels.yaml)")
    add_bag_input_arguments(parser, topic_default="from config", rate_of="the config's rate_hz")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing window cache at --out")
    parser.add_argument("--quiet", action="store_true",
                        help="print only the fault lines (drops, failed bags) and the final label statistics")


@contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    """SIGTERM unwinds like Ctrl-C (so the staging folder is removed); SIGKILL cannot, the next run cleans up."""
    try:
        previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def fault_lines(meta: dict[str, Any]) -> list[str]:
    """The one-line fault reports of a build: frame drops (always), pipeline drops, unpaired frames, a recovered
    swap, failed bags, salvage, rate."""
    from biview_touch_ros.core.frame_faults import DropCounts

    drops = DropCounts()
    drops.merge(meta.get("frame_drops", {}))
    lines = [f"frame drops: {drops.line()}"]
    pipe = DropCounts()
    pipe.merge(meta.get("pipeline_drops", {}))
    if pipe.total():
        lines.append(f"pipeline drops: {pipe.line()}")
    unpaired = meta.get("unpaired_frames", {})
    if unpaired:
        n = sum(sum(per.values()) for per in unpaired.values())
        listed = "; ".join(f"{side} " + ", ".join(f"{r} {k}" for r, k in per.items()) for side, per in unpaired.items())
        lines.append(f"unpaired frames: {n} frame(s) no pair used: {listed}")
    for r in meta.get("swap_recovered", []):
        lines.append(f"recovered {r['restored_to']}: moved the {r['cache']} cache back from {r['path']} "
                     f"(process {r['pid']} was killed during its build / --overwrite swap)")
    failed = meta.get("failed_bags", [])
    if failed:
        listed = "; ".join(f"{f['bag']} ({f['reason']})" for f in failed)
        lines.append(f"failed bags: {len(failed)} of {meta.get('bags_given', len(failed))} skipped: {listed}")
    for r in meta.get("salvaged", []):
        lines.append(f"salvaged {r['file']}: {r['messages_recovered']} messages recovered, {r['lost_bytes']} bytes "
                     f"lost (last good log time {r['last_good_log_ns']} ns)")
    for w in meta.get("rate_warnings", []):
        lines.append(f"rate accepted (--accept-rate) for {w['bag']}: {w['warning']}")
    for r in meta.get("stale_staging_removed", []):
        lines.append(f"removed stale staging folder {r['path']} ({r['bytes']} bytes, process {r['pid']} gone)")
    return lines


def main(args: argparse.Namespace) -> int:
    """Run ``biview-touch windows``; errors are printed as one clear line, exit code 1."""
    try:
        cfg = load_windows_config(args.config, stride=args.stride, window=args.window, topics=bag_topics(args))
        layout = HandLayout.from_file(config_path("hand_layout.yaml", args.layout))
        calibration = offline_calibration(args.calibration, shipped_or_path(cfg.node_config, "node_config",
                                                                            cfg.source), layout)
        lcfg = L.LabelConfig.from_file(args.labels_config)
        with _sigterm_as_exit():
            meta = build_cache(args.bags, args.out, cfg, layout=layout, label_config=lcfg, overwrite=args.overwrite,
                               log=None if args.quiet else print, strict=args.strict, salvage=args.salvage,
                               accept_rate=args.accept_rate, resample=args.resample or None,
                               calibration=calibration)
    except (BagError, WindowsError, ConfigError, L.LabelError, LayoutError, OSError) as exc:
        print(f"biview-touch windows: error: {exc}", file=sys.stderr)
        return 1
    for line in fault_lines(meta):
        print(line)
    print(format_label_stats(meta["label_stats"]))
    if meta["num_windows"] == 0:
        print(f"biview-touch windows: error: no bag produced windows ({len(meta['sessions'])} bag(s) read, all "
              f"shorter than a window of {meta['window']} paired frames; {len(meta['failed_bags'])} failed); "
              f"{args.out} holds an empty cache", file=sys.stderr)
        return 1
    if meta["failed_bags"]:
        print(f"biview-touch windows: {len(meta['failed_bags'])} bag(s) failed and were skipped; the cache holds "
              f"the other {len(meta['sessions'])} (exit 0: at least one bag produced windows; --strict aborts "
              "instead)", file=sys.stderr)
    return 0
