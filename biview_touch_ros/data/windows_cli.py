"""``biview-touch windows BAG ... --out DIR``: bags -> window cache, then its label statistics.

Settings: ``config/windows.yaml`` (:class:`~biview_touch_ros.data.windows_config.WindowsConfig`),
with ``--stride`` / ``--window`` / ``--<role>-topic`` overrides; the build:
:func:`~biview_touch_ros.data.cache_writer.build_cache`.
"""

from __future__ import annotations

import argparse
import sys

from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import DEFAULT_TOPICS, BagError
from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.data.cache_writer import build_cache, format_label_stats
from biview_touch_ros.data.windows_config import load_windows_config
from biview_touch_ros.layout import HandLayout, LayoutError
from biview_touch_ros.resources import config_path
from biview_touch_ros.schema import ConfigError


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
    for role in DEFAULT_TOPICS:
        parser.add_argument(f"--{role.replace('_', '-')}-topic", dest=f"topic_{role}", default=None,
                            help=f"{role.replace('_', ' ')} topic (default: from config)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing window cache at --out")
    parser.add_argument("--quiet", action="store_true", help="print only the final label statistics")


def main(args: argparse.Namespace) -> int:
    """Run ``biview-touch windows``; errors are printed as one clear line, exit code 1."""
    try:
        cfg = load_windows_config(args.config, stride=args.stride, window=args.window,
                                  topics={r: getattr(args, f"topic_{r}") for r in DEFAULT_TOPICS})
        layout = HandLayout.from_file(config_path("hand_layout.yaml", args.layout))
        lcfg = L.LabelConfig.from_file(args.labels_config)
        meta = build_cache(args.bags, args.out, cfg, layout=layout, label_config=lcfg, overwrite=args.overwrite,
                           log=None if args.quiet else print)
    except (BagError, WindowsError, ConfigError, L.LabelError, LayoutError, OSError) as exc:
        print(f"biview-touch windows: error: {exc}", file=sys.stderr)
        return 1
    print(format_label_stats(meta["label_stats"]))
    return 0
