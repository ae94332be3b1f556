"""HandLayout: the glove's taxels, anatomical regions, canonical geometry and mask groups.

Shapes: C taxels per hand, K regions, G functional groups. One mirrored canonical taxel order is
shared by both hands (DESIGN.md §3). Loaded from YAML and validated; any inconsistency raises
:class:`LayoutError` naming the problem.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.core.resources import config_path, load_yaml


class LayoutError(ValueError):
    """A hand-layout file is malformed or inconsistent."""


def _parse_indices(spec: Any, where: str) -> list[int]:
    """Parse ``"0-25, 30"`` / ``[0, 1, "4-6"]`` / ``5`` into a list of ints."""
    items: list[Any]
    if isinstance(spec, (list, tuple)):
        items = list(spec)
    elif isinstance(spec, (int, np.integer)):
        items = [int(spec)]
    elif isinstance(spec, str):
        items = [s for s in spec.replace(" ", "").split(",") if s]
    else:
        raise LayoutError(f"{where}: taxels must be a list or a range string like '0-25', got {spec!r}")
    out: list[int] = []
    for it in items:
        if isinstance(it, (int, np.integer)) and not isinstance(it, bool):
            out.append(int(it))
            continue
        s = str(it)
        try:
            if "-" in s:
                a, b = s.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise LayoutError(f"{where}: range {s!r} runs backwards")
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(s))
        except ValueError as exc:
            raise LayoutError(f"{where}: cannot parse taxel index {s!r} (expected int or 'a-b')") from exc
    return out


@dataclass(frozen=True)
class HandLayout:
    """Validated glove layout.

    Attributes:
        name: layout identifier.
        region_names: K region names, in region-id order.
        region_kinds: K entries, ``"finger"`` or ``"palm"``.
        region_of_taxel: (C,) int64 region id of each taxel.
        coordinates: (C, 2) float32 canonical mirrored 2-D coordinates (metres).
        region_centroids: (K, 2) float32 region centroids in the same frame.
        functional_groups: ordered mapping group name -> tuple of region ids.
        index_map: optional (C,) wiring index of each canonical taxel (the file's ``index_map`` key: a
            raw glove's array order; see :mod:`biview_touch_ros.stream.glove_input`), or None. Not part of
            the fingerprint (the model does not depend on the wiring).
    """

    name: str
    region_names: tuple[str, ...]
    region_kinds: tuple[str, ...]
    region_of_taxel: np.ndarray
    coordinates: np.ndarray
    region_centroids: np.ndarray
    functional_groups: dict[str, tuple[int, ...]] = field(default_factory=dict)
    source: str = ""
    index_map: tuple[int, ...] | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(cls) -> "HandLayout":
        """The shipped layout, ``config/hand_layout.yaml``."""
        return cls.from_file(config_path("hand_layout.yaml"))

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "HandLayout":
        """Load and validate a YAML layout file."""
        p = Path(path)
        if not p.exists():
            raise LayoutError(f"hand layout file not found: {p}")
        return cls.from_dict(load_yaml(p, LayoutError), source=str(p))

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<dict>") -> "HandLayout":
        """Build from the parsed YAML structure (see ``config/hand_layout.yaml``)."""
        if not isinstance(doc, dict):
            raise LayoutError(f"{source}: expected a mapping at top level, got {type(doc).__name__}")
        for key in ("num_taxels", "regions", "coordinates", "functional_groups"):
            if key not in doc:
                raise LayoutError(f"{source}: missing required key '{key}'")
        n = doc["num_taxels"]
        if not isinstance(n, int) or n <= 0:
            raise LayoutError(f"{source}: num_taxels must be a positive int, got {n!r}")
        region_of, names, kinds, explicit_centroids = _parse_regions(doc["regions"], n, source)
        coords = _parse_coordinates(doc["coordinates"], n, source)
        cents = _region_centroids(coords, region_of, names, explicit_centroids, source)
        groups = _parse_groups(doc["functional_groups"], names, source)
        return cls(
            name=str(doc.get("name", "unnamed")),
            region_names=tuple(names),
            region_kinds=tuple(kinds),
            region_of_taxel=region_of,
            coordinates=coords.astype(np.float32),
            region_centroids=cents.astype(np.float32),
            functional_groups=groups,
            source=source,
            index_map=_parse_index_map(doc.get("index_map"), n, source),
        )

    # ------------------------------------------------------------------ derived views
    @property
    def num_taxels(self) -> int:
        """C."""
        return int(self.region_of_taxel.shape[0])

    @property
    def num_regions(self) -> int:
        """K."""
        return len(self.region_names)

    @property
    def group_names(self) -> tuple[str, ...]:
        """Functional group names in file order."""
        return tuple(self.functional_groups)

    def taxels_of_region(self, k: int) -> np.ndarray:
        """Indices of the taxels of region ``k``."""
        return np.flatnonzero(self.region_of_taxel == k)

    def region_sizes(self) -> np.ndarray:
        """(K,) number of taxels per region."""
        return np.bincount(self.region_of_taxel, minlength=self.num_regions)

    def group_region_mask(self) -> np.ndarray:
        """(G, K) bool: which regions each functional group covers."""
        m = np.zeros((len(self.functional_groups), self.num_regions), dtype=bool)
        for g, ids in enumerate(self.functional_groups.values()):
            m[g, list(ids)] = True
        return m

    def fingerprint(self) -> str:
        """Stable hash of everything the model depends on (regions, coordinates, groups)."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.region_of_taxel).tobytes())
        h.update(np.round(self.coordinates.astype(np.float64), 6).tobytes())
        h.update("|".join(self.region_names).encode())
        for g, ids in self.functional_groups.items():
            h.update(f"{g}:{ids}".encode())
        return h.hexdigest()[:16]


def _parse_regions(regions: Any, n: int, source: str) -> tuple[np.ndarray, list[str], list[str], dict[int, Any]]:
    """The ``regions`` list -> (C,) region id per taxel, K names, K kinds, region id -> centroid as written."""
    if not isinstance(regions, list) or not regions:
        raise LayoutError(f"{source}: 'regions' must be a non-empty list")
    region_of = np.full(n, -1, dtype=np.int64)
    names: list[str] = []
    kinds: list[str] = []
    explicit_centroids: dict[int, Any] = {}
    for k, reg in enumerate(regions):
        where = f"{source}: regions[{k}]"
        if not isinstance(reg, dict) or "name" not in reg or "taxels" not in reg:
            raise LayoutError(f"{where}: each region needs 'name' and 'taxels'")
        rname = str(reg["name"])
        if rname in names:
            raise LayoutError(f"{where}: duplicate region name '{rname}'")
        kind = str(reg.get("kind", "palm"))
        if kind not in ("finger", "palm"):
            raise LayoutError(f"{where} ('{rname}'): kind must be 'finger' or 'palm', got '{kind}'")
        _assign_taxels(region_of, k, _parse_indices(reg["taxels"], f"{where} ('{rname}')"), names, rname, where)
        if "centroid" in reg:
            explicit_centroids[k] = reg["centroid"]
        names.append(rname)
        kinds.append(kind)
    missing = np.flatnonzero(region_of < 0)
    if missing.size:
        raise LayoutError(
            f"{source}: {missing.size} taxel(s) belong to no region, e.g. {missing[:10].tolist()}"
            " (every taxel must be in exactly one region)"
        )
    return region_of, names, kinds, explicit_centroids


def _assign_taxels(region_of: np.ndarray, k: int, idx: list[int], names: list[str], rname: str, where: str) -> None:
    """Mark taxels ``idx`` as region ``k`` (in place); each in range and in no other region."""
    n = len(region_of)
    if not idx:
        raise LayoutError(f"{where}: region '{rname}' is empty (no taxels)")
    for i in idx:
        if not 0 <= i < n:
            raise LayoutError(f"{where} ('{rname}'): taxel {i} out of range 0..{n - 1}")
        if region_of[i] != -1:
            raise LayoutError(
                f"{where}: taxel {i} is in both '{names[region_of[i]]}' and '{rname}'"
                " (every taxel must be in exactly one region)"
            )
        region_of[i] = k


def _parse_coordinates(doc: Any, n: int, source: str) -> np.ndarray:
    """(C, 2) float64 finite coordinates."""
    coords = np.asarray(doc, dtype=np.float64)
    if coords.shape != (n, 2):
        raise LayoutError(f"{source}: coordinates must be {n}x2 (one [x, y] per taxel), got {coords.shape}")
    if not np.isfinite(coords).all():
        raise LayoutError(f"{source}: coordinates contain NaN or inf")
    return coords


def _region_centroids(coords: np.ndarray, region_of: np.ndarray, names: list[str], explicit: dict[int, Any],
                      source: str) -> np.ndarray:
    """(K, 2) float64: the centroid written in the file, else the mean of the region's coordinates."""
    K = len(names)
    cents = np.zeros((K, 2))
    for k in range(K):
        if k in explicit:
            c = np.asarray(explicit[k], dtype=np.float64)
            if c.shape != (2,):
                raise LayoutError(f"{source}: centroid of region '{names[k]}' must be [x, y]")
            cents[k] = c
        else:
            cents[k] = coords[region_of == k].mean(axis=0)
    return cents


def _parse_groups(groups_doc: Any, names: list[str], source: str) -> dict[str, tuple[int, ...]]:
    """``functional_groups`` -> group name -> region ids (known regions, none twice)."""
    if not isinstance(groups_doc, dict) or not groups_doc:
        raise LayoutError(f"{source}: functional_groups must be a non-empty mapping name -> [regions]")
    groups: dict[str, tuple[int, ...]] = {}
    for gname, members in groups_doc.items():
        if not isinstance(members, list) or not members:
            raise LayoutError(f"{source}: functional group '{gname}' must be a non-empty list of region names")
        ids = []
        for m in members:
            if m not in names:
                raise LayoutError(
                    f"{source}: functional group '{gname}' references unknown region '{m}'"
                    f" (known: {', '.join(names)})"
                )
            ids.append(names.index(m))
        if len(set(ids)) != len(ids):
            raise LayoutError(f"{source}: functional group '{gname}' lists a region twice")
        groups[str(gname)] = tuple(ids)
    return groups


def _parse_index_map(index_map: Any, n: int, source: str) -> tuple[int, ...] | None:
    """The optional ``index_map``: C distinct wiring indices >= 0, or None."""
    if index_map is None:
        return None
    if (not isinstance(index_map, list) or len(index_map) != n
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in index_map)):
        raise LayoutError(f"{source}: index_map must be a list of {n} wiring indices >= 0 (one per taxel),"
                          f" got {index_map!r}")
    if len(set(index_map)) != n:
        raise LayoutError(f"{source}: index_map lists a wiring index twice (expected distinct indices)")
    return tuple(index_map)
