"""``biview-touch layout``: build and check a ``hand_layout.yaml`` (+ PNG) from a grid spec or a CSV.

The inputs and the rules: :mod:`biview_touch_ros.core.layout_builder`. Nothing is written unless
the layout validates and loads back; exit code 2 on a validation error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.layout_builder import BuiltLayout, build_from_csv, build_from_grid, write_layout
from biview_touch_ros.core.schema import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch layout``."""
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--grid", metavar="SPEC.yaml", help="grid glove spec (rows x cols, active cells, region masks)")
    src.add_argument("--csv", metavar="FILE.csv", help="taxel CSV: header index,x_m,y_m,region[,kind]")
    parser.add_argument("--out", required=True, metavar="hand_layout.yaml", help="layout file to write")
    parser.add_argument("--png", default=None, metavar="FILE.png",
                        help="picture of the layout (default: the --out path with .png)")
    parser.add_argument("--no-png", action="store_true", help="do not draw the picture")
    parser.add_argument("--name", default=None, help="layout name (default: the spec's name or the input's stem)")
    parser.add_argument("--hand", choices=("left", "right"), default=None,
                        help="--csv only: the hand whose palm-view positions the CSV gives (default left; right is"
                             " mirrored into the canonical frame); a grid spec says it in 'hand'")
    parser.add_argument("--keep-origin", action="store_true",
                        help="--csv only: keep the CSV's origin (default: centre x, most proximal taxel at y = 0)")


def _build(args: argparse.Namespace) -> BuiltLayout:
    """The layout of ``--grid`` or ``--csv``."""
    if args.grid is not None:
        if args.hand is not None or args.keep_origin:
            raise LayoutError("--hand and --keep-origin apply to --csv only (a grid spec states 'hand')")
        return build_from_grid(args.grid, name=args.name)
    return build_from_csv(args.csv, hand=args.hand or "left", name=args.name, keep_origin=args.keep_origin)


def _report(lay: HandLayout, out: Path, png: Path | None) -> None:
    """Counts, fingerprint, one line per region, the groups, what was written."""
    print(f"layout '{lay.name}': {lay.num_taxels} taxels, {lay.num_regions} regions,"
          f" {len(lay.functional_groups)} functional groups (fingerprint {lay.fingerprint()})")
    sizes = lay.region_sizes()
    for k, nm in enumerate(lay.region_names):
        cx, cy = lay.region_centroids[k]
        print(f"  {nm:<24} {lay.region_kinds[k]:<6} {int(sizes[k]):>5} taxels  centroid [{cx:+.4f}, {cy:+.4f}] m")
    print("  groups: " + ", ".join(lay.group_names))
    print(f"wrote {out}" + (f" and {png}" if png is not None else ""))


def main(args: argparse.Namespace) -> int:
    """``biview-touch layout``; returns the exit code (2 on a validation error, nothing written)."""
    try:
        built = _build(args)
        png = None if args.no_png else (args.png or Path(args.out).with_suffix(".png"))
        out, png_p = write_layout(built, args.out, png)
    except (ConfigError, LayoutError) as exc:
        print(f"biview-touch layout: {exc}", file=sys.stderr)
        return 2
    _report(built.layout, out, png_p)
    return 0
