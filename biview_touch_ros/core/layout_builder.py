"""Build and check a ``hand_layout.yaml`` for another glove, from a grid spec or a CSV (``biview-touch layout``).

Two inputs describe a glove; both give the same output, a layout file that
:class:`~biview_touch_ros.core.layout.HandLayout` loads (it is loaded back and validated before the
command reports success) and a PNG picture of it (taxels coloured by region, centroids marked).
No ROS and no torch import.

**Grid spec** (``--grid SPEC.yaml``, a settings file read through :mod:`biview_touch_ros.core.schema`,
table :class:`GridSpec`): a ``rows`` x ``cols`` sensor matrix of which some cells are active.

- ``rows``, ``cols``, ``pitch_m`` (cell pitch in metres; ``row_pitch_m`` when rows are spaced
  differently), ``hand`` (``left`` / ``right``: the glove the picture shows), ``view`` (``palm``, the
  default: the picture is seen looking at the palm; ``back``: seen from the back of the hand) and
  ``fingers_toward`` (``top``, the default: the fingertips are at row 0; ``bottom``, ``left``,
  ``right``).
- Active cells and region masks. A *mask* is given either as a **picture** -- ``rows`` strings of
  ``cols`` characters, row 0 first, ``.`` = no cell -- or as **blocks**, a list of
  ``{rows: [r0, r1], cols: [c0, c1]}`` inclusive index ranges (a single index for one row/column).
  ``picture`` (top level) marks the active cells; each of its characters other than ``.`` and
  ``#`` is a region *symbol*. ``active`` (blocks) marks them instead of a picture; without either,
  the active cells are the union of the regions' cells.
- ``regions``: region name -> ``{kind, symbol | cells | picture}``: its cells are the picture cells
  carrying ``symbol``, or the ``cells`` blocks, or its own ``picture`` (``#`` = in the region), in
  each case only the active cells of it (blocks may overshoot the hand's outline). ``kind``
  (``finger`` / ``palm``) defaults from the name (:func:`infer_kind`). Every active cell must be in
  exactly one region; the file's region order is the spec's.
- Wiring (the taxel index a driver publishes each cell at): ``order`` ``row_major`` (default) or
  ``col_major`` over the active cells, or ``index_map``: ``rows`` lists of ``cols`` integers, the
  taxel index of every active cell (a permutation of ``0..N-1``) and ``-1`` elsewhere.
- ``functional_groups`` (optional): group name -> region names, replacing the default groups.

**CSV** (``--csv FILE.csv``): one row per taxel, a header row naming the columns ``index`` (the
taxel's wiring index, ``0..N-1`` each once, rows in any order), ``x_m``, ``y_m`` (position in
metres, seen looking at the palm, fingers toward +y, of the hand given by ``--hand``) and
``region``; an optional ``kind`` column (``finger`` / ``palm``). Blank lines and lines starting
with ``#`` are skipped. Regions appear in the file in the order of their first row. Errors name the
file, the line and the column.

**Canonical coordinates** (as ``config/hand_layout.yaml`` defines them): metres, palm up, fingers
toward +y and the thumb (radial side) toward -x for *both* hands -- so a right hand seen from the
palm (or a left hand seen from the back) is mirrored, x -> -x. The origin is then moved to the
middle of the taxels' x extent and their most proximal y (``--keep-origin`` keeps a CSV's origin).
Coordinates are rounded to 1 um. A region's **centroid** is the mean of its taxels' coordinates
(written into the file).

**Default functional groups** (:func:`default_functional_groups`), the families of the shipped
layout, in its order (on the shipped regions the rule gives exactly its 23 groups):

1. each finger region alone;
2. adjacent finger pairs, fingers ordered radial -> ulnar by centroid x (``thumb+index``, ...);
3. each palm region alone;
4. proximal-distal palm pairs: a palm region whose centroid lies above the mean palm-centroid y is
   *distal*, the others *proximal*; each distal region pairs with the proximal region nearest in x;
5. finger-palm pairs: each finger with one palm region, distinct fingers with distinct palm
   regions, choosing the pairing of least total centroid distance (an exact minimum-cost
   matching); fingers left over when there are fewer palm regions take their nearest one.

Group names join the region names with ``+``. Repeated groups and groups covering every region
(masking them would leave nothing visible; :func:`~biview_touch_ros.model.masking.sample_functional_mask`
refuses them) are dropped, so a layout needs at least two regions.

Nothing is written unless everything validates: the YAML and the PNG go to temporary files next
to their targets and are renamed into place at the end.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.resources import load_settings, parse_yaml
from biview_touch_ros.core.schema import ConfigError, Field, Settings, fail

__all__ = [
    "CSV_COLUMNS",
    "FINGER_WORDS",
    "BuiltLayout",
    "CellBlock",
    "GridSpec",
    "RegionSpec",
    "build_from_csv",
    "build_from_grid",
    "canonical_coordinates",
    "default_functional_groups",
    "dump_layout_yaml",
    "infer_kind",
    "plot_layout",
    "write_layout",
]

#: a region name: letters, digits, ``_`` and ``-``, starting with a letter (``+`` joins group names)
REGION_NAME = r"[A-Za-z][A-Za-z0-9_\-]*"
#: first word of a region name (split at ``_`` / ``-``) that makes it a finger region by default
FINGER_WORDS = ("thumb", "index", "middle", "ring", "little", "pinky", "pinkie", "finger")
#: required CSV columns, in the documented order (``kind`` is optional)
CSV_COLUMNS = ("index", "x_m", "y_m", "region")
_CSV_OPTIONAL = ("kind",)
_ROUND = 6  # decimals of the written coordinates (1 um), as HandLayout.fingerprint rounds


def infer_kind(name: str) -> str:
    """``"finger"`` if the name's first word (split at ``_`` / ``-``) is a finger word, else ``"palm"``."""
    first = re.split(r"[_\-]", name.lower(), maxsplit=1)[0]
    return "finger" if first in FINGER_WORDS or "finger" in name.lower() else "palm"


# ------------------------------------------------------------------------------------ grid spec
@dataclass(frozen=True)
class CellBlock(Settings):
    """A rectangle of grid cells, inclusive index ranges (one entry of ``active`` / ``regions.*.cells``)."""

    TABLE: ClassVar = {
        "rows": Field("int_range", lo=0, doc="[first, last] row (or one row index)"),
        "cols": Field("int_range", lo=0, doc="[first, last] column (or one column index)"),
    }

    rows: tuple[int, int]
    cols: tuple[int, int]


@dataclass(frozen=True)
class RegionSpec(Settings):
    """One region of a grid spec: its kind and its cells (exactly one of ``symbol``, ``cells``, ``picture``)."""

    TABLE: ClassVar = {
        "kind": Field("choice", choices=("finger", "palm"), optional=True, default=None,
                      doc="finger or palm (default: from the name, see infer_kind)"),
        "symbol": Field("str", pattern=r"[^.#\s]", optional=True, default=None,
                        doc="the character marking this region's cells in the top-level picture"),
        "cells": Field("list", item=Field("map", record=CellBlock), optional=True, default=None,
                       doc="blocks of cells {rows: [r0, r1], cols: [c0, c1]}"),
        "picture": Field("list", item=Field("str"), optional=True, default=None,
                         doc="rows strings of cols characters, '#' = in the region, '.' = not"),
    }

    kind: str | None
    symbol: str | None
    cells: tuple[CellBlock, ...] | None
    picture: tuple[str, ...] | None


@dataclass(frozen=True)
class GridSpec(Settings):
    """A grid glove: ``rows`` x ``cols`` matrix, active cells, region masks, wiring (module docstring)."""

    TABLE: ClassVar = {
        "name": Field("str", pattern=r"[A-Za-z0-9_.\-]+", optional=True, default=None,
                      doc="layout name (default: --name, else the spec file's stem)"),
        "rows": Field("int", lo=1, hi=4096, doc="matrix rows"),
        "cols": Field("int", lo=1, hi=4096, doc="matrix columns"),
        "pitch_m": Field("float", lo=0.0, hi=0.1, lo_open=True, doc="cell pitch in metres (column spacing)"),
        "row_pitch_m": Field("float", lo=0.0, hi=0.1, lo_open=True, optional=True, default=None,
                             doc="row spacing in metres (default: pitch_m)"),
        "hand": Field("choice", choices=("left", "right"), doc="the hand the picture shows"),
        "view": Field("choice", choices=("palm", "back"), optional=True, default="palm",
                      doc="the picture is seen looking at the palm or at the back of the hand"),
        "fingers_toward": Field("choice", choices=("top", "bottom", "left", "right"), optional=True,
                                default="top", doc="where the fingertips point in the picture (top = row 0)"),
        "picture": Field("list", item=Field("str"), optional=True, default=None,
                         doc="rows strings of cols characters: '.' no cell, '#' active, other = region symbol"),
        "active": Field("list", item=Field("map", record=CellBlock), min_len=1, optional=True, default=None,
                        doc="active cells as blocks (instead of a picture)"),
        "regions": Field("str_map", item=Field("map", record=RegionSpec), doc="region name -> its cells"),
        "order": Field("choice", choices=("row_major", "col_major"), optional=True, default=None,
                       doc="wiring order of the active cells (default row_major)"),
        "index_map": Field("list", item=Field("list", item=Field("int", lo=-1)), optional=True, default=None,
                           doc="rows lists of cols taxel indices (-1 = no cell)"),
        "functional_groups": Field("str_map", item=Field("list", item=Field("str"), min_len=1, unique=True),
                                   optional=True, default=None,
                                   doc="group name -> region names (default: the default groups)"),
    }
    WHAT: ClassVar[str] = "grid layout spec"

    name: str | None
    rows: int
    cols: int
    pitch_m: float
    row_pitch_m: float | None
    hand: str
    view: str
    fingers_toward: str
    picture: tuple[str, ...] | None
    active: tuple[CellBlock, ...] | None
    regions: Mapping[str, RegionSpec]
    order: str | None
    index_map: tuple[tuple[int, ...], ...] | None
    functional_groups: Mapping[str, tuple[str, ...]] | None

    def validate(self, source: str) -> None:
        """Shapes, bounds, symbols, region coverage and wiring (:meth:`cells`)."""
        self.cells(source)

    # -------------------------------------------------------------------- masks
    def _picture(self, rows: Sequence[str], path: str, source: str) -> np.ndarray:
        """(rows, cols) array of the picture's characters; shape and whitespace checked."""
        if len(rows) != self.rows:
            raise fail(source, path, f"expected {self.rows} picture rows (rows: {self.rows}), got {len(rows)}")
        for r, line in enumerate(rows):
            if len(line) != self.cols:
                raise fail(source, f"{path}[{r}]",
                           f"expected {self.cols} characters (cols: {self.cols}), got {len(line)}: {line!r}")
            ws = [c for c, ch in enumerate(line) if ch.isspace()]
            if ws:
                raise fail(source, f"{path}[{r}]",
                           f"whitespace at column {ws[0]} (use '.' for no cell, '#' or a region symbol for a cell)")
        return np.array([list(line) for line in rows], dtype="<U1").reshape(self.rows, self.cols)

    def _blocks(self, blocks: Sequence[CellBlock], path: str, source: str) -> np.ndarray:
        """(rows, cols) bool union of the blocks; every block inside the grid."""
        m = np.zeros((self.rows, self.cols), dtype=bool)
        for i, b in enumerate(blocks):
            for key, n in (("rows", self.rows), ("cols", self.cols)):
                lo, hi = getattr(b, key)
                if hi >= n:
                    raise fail(source, f"{path}[{i}].{key}",
                               f"[{lo}, {hi}] lies outside the grid (expected indices in 0..{n - 1}, {key}: {n})")
            m[b.rows[0]:b.rows[1] + 1, b.cols[0]:b.cols[1] + 1] = True
        return m

    def cells(self, source: str = "<grid spec>") -> tuple[np.ndarray, np.ndarray]:
        """The active cells in wiring order and their regions.

        Returns:
            cells: (N, 2) int64 [row, col] of taxel 0..N-1.
            region: (N,) int64 region id (index into ``regions``) of each taxel.

        Raises:
            ConfigError: naming the key path of the problem (shape, bounds, unknown symbol, empty
                region, a cell in two regions or in none, a bad index map, unknown group region).
        """
        names = list(self.regions)
        self._check_region_names(names, source)
        if self.picture is not None and self.active is not None:
            raise fail(source, "active", "give the active cells as 'picture' or as 'active' blocks, not both")
        pic = self._picture(self.picture, "picture", source) if self.picture is not None else None
        symbols = self._symbols(pic, source)
        active = self._given_active(pic, symbols, source)
        masks = [self._region_mask(name, reg, pic, source) for name, reg in self.regions.items()]
        if active is None:
            active = np.logical_or.reduce(masks)
        owner = self._owners(names, masks, active, source)
        cells = np.argwhere(active)  # row-major
        if self.index_map is not None:
            if self.order is not None:
                raise fail(source, "order", "give 'order' or 'index_map', not both")
            cells = self._wired(cells, active, source)
        elif self.order == "col_major":
            cells = cells[np.lexsort((cells[:, 0], cells[:, 1]))]
        region = owner[cells[:, 0], cells[:, 1]]
        self._check_groups(names, source)
        return cells.astype(np.int64), region.astype(np.int64)

    @staticmethod
    def _check_region_names(names: list[str], source: str) -> None:
        for name in names:
            if re.fullmatch(REGION_NAME, name) is None:
                raise fail(source, f"regions.{name}",
                           f"region name {name!r} must match {REGION_NAME!r} (letters, digits, '_', '-')")
        if len(names) < 2:
            raise fail(source, "regions", f"expected at least 2 regions (the functional masking hides one group"
                                          f" and needs another visible), got {len(names)}")

    def _symbols(self, pic: np.ndarray | None, source: str) -> dict[str, str]:
        """Symbol -> region name; each region gives exactly one of symbol, cells, picture."""
        symbols: dict[str, str] = {}
        for name, reg in self.regions.items():
            given = [k for k in ("symbol", "cells", "picture") if getattr(reg, k) is not None]
            if len(given) != 1:
                raise fail(source, f"regions.{name}",
                           f"expected exactly one of symbol, cells, picture, got {given or 'none'}")
            if reg.symbol is not None:
                if pic is None:
                    raise fail(source, f"regions.{name}.symbol", "a symbol needs the top-level 'picture'")
                if reg.symbol in symbols:
                    raise fail(source, f"regions.{name}.symbol",
                               f"symbol {reg.symbol!r} already marks region '{symbols[reg.symbol]}'")
                symbols[reg.symbol] = name
        return symbols

    def _given_active(self, pic: np.ndarray | None, symbols: Mapping[str, str], source: str) -> np.ndarray | None:
        """(rows, cols) bool active cells of the picture or the ``active`` blocks; None when neither is given."""
        if pic is not None:
            active = pic != "."
            bad = sorted(set(np.unique(pic[active]).tolist()) - set(symbols) - {"#"})
            if bad:
                r, c = np.argwhere(pic == bad[0])[0]
                raise fail(source, f"picture[{r}]",
                           f"unknown region symbol {bad[0]!r} at column {c} (declared: "
                           f"{', '.join(f'{s!r} = {n}' for s, n in symbols.items()) or 'none'}; '.' = no cell,"
                           " '#' = active cell of a region given by cells/picture)")
            return active
        if self.active is not None:
            return self._blocks(self.active, "active", source)
        return None

    def _region_mask(self, name: str, reg: RegionSpec, pic: np.ndarray | None, source: str) -> np.ndarray:
        """(rows, cols) bool cells of one region, from its symbol, cells blocks or own picture."""
        if reg.symbol is not None:
            return pic == reg.symbol
        if reg.cells is not None:
            return self._blocks(reg.cells, f"regions.{name}.cells", source)
        rp = self._picture(reg.picture, f"regions.{name}.picture", source)
        odd = sorted(set(np.unique(rp).tolist()) - {".", "#"})
        if odd:
            r, c = np.argwhere(rp == odd[0])[0]
            raise fail(source, f"regions.{name}.picture[{r}]",
                       f"unexpected character {odd[0]!r} at column {c} (expected '#' = in the region or '.')")
        return rp == "#"

    def _owners(self, names: list[str], masks: list[np.ndarray], active: np.ndarray, source: str) -> np.ndarray:
        """(rows, cols) region id of each active cell (-1 off the hand); every active cell in exactly one region."""
        owner = np.full((self.rows, self.cols), -1, dtype=np.int64)
        for k, (name, m) in enumerate(zip(names, masks, strict=True)):
            m = m & active
            if not m.any():
                raise fail(source, f"regions.{name}", f"region '{name}' is empty (none of its cells is active)")
            clash = m & (owner >= 0)
            if clash.any():
                r, c = np.argwhere(clash)[0]
                raise fail(source, f"regions.{name}",
                           f"cell [{r}, {c}] is also in region '{names[owner[r, c]]}'"
                           " (every active cell must be in exactly one region)")
            owner[m] = k
        loose = np.argwhere(active & (owner < 0))
        if len(loose):
            eg = ", ".join(f"[{r}, {c}]" for r, c in loose[:5])
            raise fail(source, "regions", f"{len(loose)} active cell(s) belong to no region, e.g. {eg}"
                                          " (every active cell must be in exactly one region)")
        return owner

    def _check_groups(self, names: list[str], source: str) -> None:
        """Explicit functional groups name known regions and none covers every region."""
        if self.functional_groups is None:
            return
        for g, members in self.functional_groups.items():
            for i, m in enumerate(members):
                if m not in names:
                    raise fail(source, f"functional_groups.{g}[{i}]",
                               f"unknown region '{m}' (known: {', '.join(names)})")
            if len(members) == len(names):
                raise fail(source, f"functional_groups.{g}",
                           "covers every region (masking it would leave no visible region)")

    def _wired(self, cells: np.ndarray, active: np.ndarray, source: str) -> np.ndarray:
        """Active cells ordered by ``index_map`` (checked: shape, -1 off the hand, a permutation on it)."""
        imap = self.index_map
        assert imap is not None
        if len(imap) != self.rows:
            raise fail(source, "index_map", f"expected {self.rows} rows (rows: {self.rows}), got {len(imap)}")
        for r, row in enumerate(imap):
            if len(row) != self.cols:
                raise fail(source, f"index_map[{r}]",
                           f"expected {self.cols} entries (cols: {self.cols}), got {len(row)}")
        m = np.asarray(imap, dtype=np.int64)
        n = len(cells)
        seen: dict[int, tuple[int, int]] = {}
        for r, c in np.argwhere(m >= 0):
            if not active[r, c]:
                raise fail(source, f"index_map[{r}][{c}]", f"{m[r, c]} at a cell that is not active (expected -1)")
        for r, c in cells:
            v = int(m[r, c])
            if not 0 <= v < n:
                raise fail(source, f"index_map[{r}][{c}]",
                           f"active cell has index {v}, expected a taxel index in 0..{n - 1} ({n} active cells)")
            if v in seen:
                raise fail(source, f"index_map[{r}][{c}]", f"taxel index {v} is also cell {list(seen[v])}")
            seen[v] = (int(r), int(c))
        return cells[np.argsort(m[cells[:, 0], cells[:, 1]], kind="stable")]

    def coordinates(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) float64 positions of the cells in the palm-view frame of ``hand`` (before mirroring).

        Picture frame: u = column * pitch_m (rightward), v = -row * row_pitch_m (upward); rotated so
        the fingertips point to +y; seen from the back, mirrored.
        """
        u = cells[:, 1] * self.pitch_m
        v = -cells[:, 0] * (self.row_pitch_m or self.pitch_m)
        x, y = {"top": (u, v), "bottom": (-u, -v), "left": (v, -u), "right": (-v, u)}[self.fingers_toward]
        if self.view == "back":
            x = -x
        return np.stack([x, y], axis=1).astype(np.float64)


# ------------------------------------------------------------------------------------ geometry
def canonical_coordinates(xy: np.ndarray, hand: str, recentre: bool = True) -> np.ndarray:
    """Palm-view positions of ``hand`` -> canonical mirrored coordinates (module docstring), rounded to 1 um.

    Args:
        xy: (N, 2) metres, palm view, fingers toward +y.
        hand: ``"left"`` (already canonical: thumb toward -x) or ``"right"`` (mirrored, x -> -x).
        recentre: move the origin to the middle of the x extent and the smallest y.
    """
    out = np.array(xy, dtype=np.float64, copy=True)
    if hand == "right":
        out[:, 0] = -out[:, 0]
    elif hand != "left":
        raise LayoutError(f"hand must be 'left' or 'right', got {hand!r}")
    if recentre:
        out[:, 0] -= 0.5 * (out[:, 0].min() + out[:, 0].max())
        out[:, 1] -= out[:, 1].min()
    return np.round(out, _ROUND) + 0.0  # + 0.0: no -0.0


def _centroids(coords: np.ndarray, region: np.ndarray, k: int) -> np.ndarray:
    return np.stack([coords[region == i].mean(axis=0) for i in range(k)])


def default_functional_groups(names: Sequence[str], kinds: Sequence[str],
                              centroids: np.ndarray) -> dict[str, list[str]]:
    """The default mask groups of a layout's regions (the rule of the module docstring).

    Args:
        names: K region names; kinds: K ``"finger"`` / ``"palm"``; centroids: (K, 2) canonical.

    Raises:
        LayoutError: fewer than two regions (no group would leave a region visible).
    """
    K = len(names)
    if K < 2:
        raise LayoutError(f"a layout needs at least 2 regions for the functional masking, got {K}")
    cen = np.asarray(centroids, dtype=np.float64)
    fingers = sorted((k for k in range(K) if kinds[k] == "finger"), key=lambda k: (cen[k, 0], k))
    palms = [k for k in range(K) if kinds[k] == "palm"]
    groups: list[tuple[int, ...]] = []
    groups += [(f,) for f in fingers]
    groups += list(zip(fingers, fingers[1:], strict=False))
    groups += [(p,) for p in palms]
    if len(palms) >= 2:
        mean_y = cen[palms, 1].mean()
        distal = [p for p in palms if cen[p, 1] > mean_y + 1e-9]
        proximal = [p for p in palms if p not in distal]
        for d in distal:
            if proximal:
                groups.append((d, min(proximal, key=lambda p: (abs(cen[p, 0] - cen[d, 0]), p))))
    groups += _finger_palm_pairs(fingers, palms, cen)
    out: dict[str, list[str]] = {}
    seen: set[frozenset[int]] = set()
    for g in groups:
        key = frozenset(g)
        if key in seen or len(key) == K:
            continue
        seen.add(key)
        out["+".join(names[i] for i in g)] = [names[i] for i in g]
    if not out:
        raise LayoutError(f"no functional group leaves a region visible (regions: {', '.join(names)})")
    return out


def _finger_palm_pairs(fingers: Sequence[int], palms: Sequence[int], cen: np.ndarray) -> list[tuple[int, int]]:
    """One palm region per finger, distinct palms, least total centroid distance (fingers in the given order).

    Exact minimum-cost matching by dynamic programming over the palm regions and the subset of
    fingers already matched (at most 12 fingers; beyond that each finger takes its nearest free
    palm, in order). As many fingers as there are palm regions are matched; the rest take their
    nearest palm region. Ties go to the earlier region ids.
    """
    F, P = len(fingers), len(palms)
    if not F or not P:
        return []
    d = [[float(np.hypot(*(cen[p] - cen[f]))) for p in palms] for f in fingers]
    match: dict[int, int] = {}
    if F <= 12:
        best: dict[int, tuple[float, tuple[tuple[int, int], ...]]] = {0: (0.0, ())}
        for j in range(P):
            new = dict(best)  # palm j left unmatched
            for mask, (cost, pairs) in best.items():
                for i in range(F):
                    if not mask >> i & 1:
                        cand = (round(cost + d[i][j], 9), (*pairs, (i, j)))
                        m2 = mask | 1 << i
                        if m2 not in new or cand < new[m2]:
                            new[m2] = cand
            best = new
        mask = min(best, key=lambda m: (-bin(m).count("1"), best[m]))
        match = dict(best[mask][1])
    else:
        free = list(range(P))
        for i in range(F):
            if free:
                j = min(free, key=lambda q: (d[i][q], q))
                free.remove(j)
                match[i] = j
    out = []
    for i, f in enumerate(fingers):
        j = match.get(i, min(range(P), key=lambda q: (d[i][q], q)))
        out.append((f, palms[j]))
    return out


# ------------------------------------------------------------------------------------ result
@dataclass(frozen=True)
class BuiltLayout:
    """A layout built from a grid spec or a CSV, validated.

    Attributes:
        doc: the ``hand_layout.yaml`` mapping (``HandLayout.from_dict`` accepts it).
        layout: the validated :class:`HandLayout`.
        header: comment lines written at the top of the file.
        cells: (N, 2) [row, col] of each taxel for a grid glove, else None.
    """

    doc: dict[str, Any]
    layout: HandLayout
    header: tuple[str, ...]
    cells: np.ndarray | None = None


def _assemble(name: str, names: Sequence[str], kinds: Sequence[str], region: np.ndarray, coords: np.ndarray,
              groups: Mapping[str, Sequence[str]] | None, header: Sequence[str], source: str,
              cells: np.ndarray | None = None) -> BuiltLayout:
    K = len(names)
    cents = np.round(_centroids(coords, region, K), _ROUND) + 0.0
    if groups is None:
        groups = default_functional_groups(names, kinds, cents)
    doc: dict[str, Any] = {
        "name": name,
        "num_taxels": int(len(region)),
        "regions": [{"name": names[k], "kind": kinds[k], "taxels": _ranges(np.flatnonzero(region == k)),
                     "centroid": [float(v) for v in cents[k]]} for k in range(K)],
        "coordinates": [[float(x), float(y)] for x, y in coords],
        "functional_groups": {str(g): list(m) for g, m in groups.items()},
    }
    layout = HandLayout.from_dict(doc, source=source)
    return BuiltLayout(doc=doc, layout=layout, header=tuple(header), cells=cells)


def _ranges(idx: np.ndarray) -> str:
    """Sorted indices as ``"0-25, 30, 32-40"``."""
    parts: list[str] = []
    idx = np.sort(np.asarray(idx, dtype=np.int64))
    start = prev = int(idx[0])
    for i in [int(v) for v in idx[1:]] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(parts)


def build_from_grid(spec: GridSpec | str | os.PathLike, name: str | None = None) -> BuiltLayout:
    """Grid spec (a :class:`GridSpec` or its YAML file) -> validated layout.

    Args:
        spec: the spec or its path.
        name: layout name (default: the spec's ``name``, else the file's stem, else ``"grid_glove"``).

    Raises:
        ConfigError: the spec is malformed (file, key path, what was expected).
        LayoutError: the resulting layout does not validate.
    """
    source = "<grid spec>"
    stem = None
    if not isinstance(spec, GridSpec):
        path = Path(spec)
        if not path.is_file():
            raise ConfigError(f"grid layout spec not found: {path}")
        source, stem = str(path), path.name.split(".")[0]
        spec = GridSpec.from_dict(load_settings(path, ConfigError), source)
    cells, region = spec.cells(source)
    names = list(spec.regions)
    kinds = [spec.regions[n].kind or infer_kind(n) for n in names]
    coords = canonical_coordinates(spec.coordinates(cells), spec.hand)
    groups = None if spec.functional_groups is None else {g: list(m) for g, m in spec.functional_groups.items()}
    lay_name = name or spec.name or stem or "grid_glove"
    header = [
        f"Hand layout '{lay_name}': a {spec.rows} x {spec.cols} grid glove, {len(cells)} active cells, "
        f"{len(names)} regions.",
        f"Built by `biview-touch layout --grid {source}`",
        f"from the {spec.hand} hand, {spec.view} view, fingers toward {spec.fingers_toward}, pitch"
        f" {spec.pitch_m * 1000:g} mm; taxel i is the i-th active cell in "
        + ("index_map order" if spec.index_map is not None else f"{spec.order or 'row_major'} order")
        + ".",
    ]
    return _assemble(lay_name, names, kinds, region, coords, groups, header + _COMMON_HEADER, source, cells)


_COMMON_HEADER = [
    "Coordinates: canonical mirrored metres (palm up, fingers +y, thumb toward -x for both hands).",
    "centroid: mean of the region's taxel coordinates. functional_groups: the default rule of",
    "biview_touch_ros/core/layout_builder.py (fingers, adjacent finger pairs, palm regions, proximal-distal",
    "palm pairs, finger-palm pairs).",
]


def _csv_rows(p: Path) -> tuple[list[int], list[list[str]]]:
    """Line numbers and parsed fields of the file's non-blank, non-comment lines (the header first)."""
    if not p.is_file():
        raise LayoutError(f"taxel CSV not found: {p}")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise LayoutError(f"{p}: cannot read: {exc}") from exc
    rows = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise LayoutError(f"{p}: empty file (expected a header row {','.join(CSV_COLUMNS)} and one row per taxel)")
    parsed = [next(csv.reader([line])) for _, line in rows]  # line by line: errors name the line
    return [n for n, _ in rows], parsed


def _csv_header(fields: list[str], where: str) -> list[str]:
    """The header's column names; unknown, repeated or missing columns raise."""
    header = [h.strip() for h in fields]
    for col in header:
        if col not in CSV_COLUMNS + _CSV_OPTIONAL:
            raise LayoutError(f"{where}: unknown column {col!r} in the header (a header row is required;"
                              f" expected the columns {', '.join(CSV_COLUMNS)}, optional: {', '.join(_CSV_OPTIONAL)})")
        if header.count(col) > 1:
            raise LayoutError(f"{where}: column {col!r} appears twice in the header")
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise LayoutError(f"{where}: header lacks column(s) {', '.join(missing)} (expected the columns "
                          f"{', '.join(CSV_COLUMNS)}, optional: {', '.join(_CSV_OPTIONAL)})")
    return header


def _csv_index(raw: str, where: str, first_line: Mapping[int, int]) -> int:
    """A row's taxel index: a non-negative integer not used before."""
    try:
        idx = int(raw)
    except ValueError:
        idx = -1
    if idx < 0:
        raise LayoutError(f"{where}, column 'index': expected a non-negative integer taxel index, got {raw!r}")
    if idx in first_line:
        raise LayoutError(f"{where}, column 'index': taxel index {idx} is repeated (already on line"
                          f" {first_line[idx]}; each taxel needs exactly one row)")
    return idx


def _csv_position(fields: list[str], col: Mapping[str, int], where: str) -> tuple[float, float]:
    """A row's (x_m, y_m): finite, within 1 m."""
    vals = []
    for c in ("x_m", "y_m"):
        s = fields[col[c]]
        try:
            v = float(s)
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise LayoutError(f"{where}, column '{c}': expected a finite number (metres), got {s!r}")
        if abs(v) > 1.0:
            raise LayoutError(f"{where}, column '{c}': {v:g} m is not a position on a hand "
                              "(expected metres, |value| <= 1; millimetres?)")
        vals.append(v)
    return vals[0], vals[1]


@dataclass
class _CsvTaxels:
    """The taxel rows read so far: index -> line, position, region; regions in order of first row."""

    first_line: dict[int, int]
    pos_line: dict[tuple[float, float], int]
    xy: dict[int, tuple[float, float]]
    reg_of: dict[int, str]
    names: list[str]
    kinds: dict[str, tuple[str, int]]

    def add(self, lineno: int, fields: list[str], col: Mapping[str, int], where: str) -> None:
        """Check one row against the file so far and record it."""
        idx = _csv_index(fields[col["index"]], where, self.first_line)
        x, y = _csv_position(fields, col, where)
        key = (round(x, _ROUND), round(y, _ROUND))
        if key in self.pos_line:
            raise LayoutError(f"{where}, columns 'x_m', 'y_m': position {list(key)} is already taxel on line"
                              f" {self.pos_line[key]} (two taxels at one place)")
        rname = fields[col["region"]]
        if re.fullmatch(REGION_NAME, rname) is None:
            raise LayoutError(f"{where}, column 'region': region name {rname!r} must match {REGION_NAME!r}"
                              " (letters, digits, '_', '-')")
        if "kind" in col:
            self._add_kind(rname, fields[col["kind"]] or infer_kind(rname), lineno, where)
        self.first_line[idx], self.pos_line[key], self.xy[idx], self.reg_of[idx] = lineno, key, (x, y), rname
        if rname not in self.names:
            self.names.append(rname)

    def _add_kind(self, rname: str, kind: str, lineno: int, where: str) -> None:
        if kind not in ("finger", "palm"):
            raise LayoutError(f"{where}, column 'kind': expected finger or palm, got {kind!r}")
        if rname in self.kinds and self.kinds[rname][0] != kind:
            raise LayoutError(f"{where}, column 'kind': region '{rname}' is {self.kinds[rname][0]!r} on line"
                              f" {self.kinds[rname][1]} but {kind!r} here")
        self.kinds.setdefault(rname, (kind, lineno))

    def check_indices(self, p: Path) -> int:
        """N; the indices must be exactly 0..N-1."""
        n = len(self.xy)
        if n == 0:
            raise LayoutError(f"{p}: no taxel rows after the header")
        gaps = sorted(set(range(n)) - set(self.xy))
        if gaps:
            extra = sorted(i for i in self.xy if i >= n)
            raise LayoutError(f"{p}: column 'index': the {n} taxel indices must be 0..{n - 1}, each once; missing"
                              f" {gaps[:10]}, beyond the range {extra[:10]} (lines"
                              f" {[self.first_line[i] for i in extra[:10]]})")
        return n


def _read_csv_taxels(p: Path) -> _CsvTaxels:
    """Every taxel row of the CSV, checked (errors name the file, the line and the column)."""
    linenos, parsed = _csv_rows(p)
    header = _csv_header(parsed[0], f"{p}: line {linenos[0]}")
    col = {c: header.index(c) for c in header}
    table = _CsvTaxels({}, {}, {}, {}, [], {})
    for lineno, fields in zip(linenos[1:], parsed[1:], strict=True):
        where = f"{p}: line {lineno}"
        fields = [f.strip() for f in fields]
        if len(fields) != len(header):
            raise LayoutError(f"{where}: expected {len(header)} comma-separated values ({', '.join(header)}),"
                              f" got {len(fields)}")
        table.add(lineno, fields, col, where)
    return table


def build_from_csv(path: str | os.PathLike, hand: str = "left", name: str | None = None,
                   keep_origin: bool = False) -> BuiltLayout:
    """CSV of taxel positions and regions (module docstring) -> validated layout.

    Args:
        path: the CSV file.
        hand: the hand whose palm-view positions the file gives (``right`` is mirrored).
        name: layout name (default: the file's stem).
        keep_origin: keep the file's origin (no recentring; the mirroring still applies).

    Raises:
        LayoutError: ``"<file>: line N, column 'x': <problem>, expected <...>"``.
    """
    p = Path(path)
    t = _read_csv_taxels(p)
    n = t.check_indices(p)
    names = t.names
    order = list(range(n))
    region = np.array([names.index(t.reg_of[i]) for i in order], dtype=np.int64)
    kind_list = [t.kinds[nm][0] if nm in t.kinds else infer_kind(nm) for nm in names]
    coords = canonical_coordinates(np.array([t.xy[i] for i in order]), hand, recentre=not keep_origin)
    lay_name = name or p.name.split(".")[0]
    header = [
        f"Hand layout '{lay_name}': {n} taxels, {len(names)} regions.",
        f"Built by `biview-touch layout --csv {p} --hand {hand}` (taxel i = the CSV row with index i).",
    ]
    return _assemble(lay_name, names, kind_list, region, coords, None, header + _COMMON_HEADER, str(p))


# ------------------------------------------------------------------------------------ output
def _scalar(s: str) -> str:
    """A YAML plain scalar if it reads back as the same string, else double-quoted."""
    try:
        plain_ok = parse_yaml(f"k: {s}", "a layout scalar") == {"k": s} and not any(ch in s for ch in ",[]{}#")
    except ValueError:
        plain_ok = False
    return s if plain_ok else '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _num(v: float) -> str:
    """A float written with at most 6 decimals and always a decimal point (PyYAML reads it as a float)."""
    s = f"{v:.{_ROUND}f}".rstrip("0")
    return s + "0" if s.endswith(".") else s


def dump_layout_yaml(built: BuiltLayout) -> str:
    """The layout file's text, in the style of ``config/hand_layout.yaml`` (flow rows, header comments)."""
    d = built.doc
    out = [f"# {line}" if line else "#" for line in built.header]
    out += [f"name: {_scalar(d['name'])}", f"num_taxels: {d['num_taxels']}", "regions:"]
    for r in d["regions"]:
        cx, cy = r["centroid"]
        taxels = r["taxels"] if r["taxels"].isdigit() else _scalar(r["taxels"])  # one index: a plain int
        out.append(f"- {{name: {_scalar(r['name'])}, kind: {r['kind']}, taxels: {taxels},"
                   f" centroid: [{_num(cx)}, {_num(cy)}]}}")
    out.append("coordinates:")
    out += [f"- [{_num(x)}, {_num(y)}]" for x, y in d["coordinates"]]
    out.append("functional_groups:")
    out += [f"  {_scalar(g)}: [{', '.join(_scalar(m) for m in ms)}]" for g, ms in d["functional_groups"].items()]
    return "\n".join(out) + "\n"


def plot_layout(layout: HandLayout, path: str | os.PathLike, title: str | None = None) -> Path:
    """PNG of the layout: taxels coloured by region, centroids (x) with the region names, canonical frame.

    Args:
        layout: the layout to draw.
        path: output PNG.
        title: figure title (default: name, taxel / region / group counts).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    xy = layout.coordinates.astype(np.float64)
    K = layout.num_regions
    cmap = plt.get_cmap("tab20" if K > 10 else "tab10")
    span = float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-3))
    size = float(np.clip(9000.0 / max(layout.num_taxels, 1), 8.0, 160.0))
    fig, ax = plt.subplots(figsize=(6.4, 7.2))
    for k in range(K):
        sel = layout.taxels_of_region(k)
        marker = "o" if layout.region_kinds[k] == "finger" else "s"
        ax.scatter(xy[sel, 0], xy[sel, 1], s=size, c=[cmap(k % cmap.N)], marker=marker, edgecolors="none",
                   label=f"{layout.region_names[k]} ({len(sel)})")
    for k in range(K):
        cx, cy = layout.region_centroids[k]
        ax.plot(cx, cy, marker="x", color="black", markersize=7, mew=1.6)
        ax.annotate(layout.region_names[k], (cx, cy), xytext=(3, 3), textcoords="offset points", fontsize=7,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "alpha": 0.7, "lw": 0})
    ax.set_aspect("equal")
    pad = 0.06 * span
    ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_xlabel("x (m, canonical: thumb / radial side toward -x)")
    ax.set_ylabel("y (m, fingers toward +y)")
    ax.set_title(title or f"{layout.name}: {layout.num_taxels} taxels, {K} regions,"
                          f" {len(layout.functional_groups)} mask groups", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              title="region (taxels)\n\u25cf finger  \u25a0 palm", title_fontsize=6)
    ax.grid(alpha=0.2)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)
    return p


def write_layout(built: BuiltLayout, out: str | os.PathLike, png: str | os.PathLike | None = None
                 ) -> tuple[Path, Path | None]:
    """Write the layout file (and its PNG), loading the written file back through :class:`HandLayout`.

    Both go to temporary files next to their targets first; only when the written layout loads back
    with the same fingerprint (and the PNG is drawn) are they renamed into place. On any error
    nothing is left behind.

    Raises:
        LayoutError: the written file does not load back identically.
    """
    out_p = Path(out)
    png_p = Path(png) if png is not None else None
    tmp_yaml = out_p.with_name(f".{out_p.name}.tmp{os.getpid()}")
    tmp_png = png_p.with_name(f".{png_p.name}.tmp{os.getpid()}") if png_p is not None else None
    try:
        out_p.parent.mkdir(parents=True, exist_ok=True)
        tmp_yaml.write_text(dump_layout_yaml(built))
        back = HandLayout.from_file(tmp_yaml)
        if back.fingerprint() != built.layout.fingerprint():
            raise LayoutError(f"{out_p}: the written layout does not load back identically (internal error)")
        if tmp_png is not None:
            plot_layout(back, tmp_png)
            if tmp_png.stat().st_size == 0:
                raise LayoutError(f"{png_p}: the PNG came out empty")
        os.replace(tmp_yaml, out_p)
        if tmp_png is not None:
            os.replace(tmp_png, png_p)  # type: ignore[arg-type]
    finally:
        for t in (tmp_yaml, tmp_png):
            if t is not None and t.exists():
                t.unlink()
    return out_p, png_p
