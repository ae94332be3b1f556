"""What a window cache is on disk: its files, their dtype / shape, the missing-value convention, :class:`WindowsError`.

Written by :mod:`biview_touch_ros.data.cache_writer`, read by :mod:`biview_touch_ros.data.cache_reader`;
the label names are those of :func:`biview_touch_ros.data.label_alignment.window_labels`.
T frames, C taxels, H horizons, N windows in all:

=====================  ===========  ==========================================================
file                   dtype/shape  meaning
=====================  ===========  ==========================================================
left.npy, right.npy    f4 (N,T,C)   raw taxel windows, oldest frame first
end_stamp_ns.npy       i8 (N,)      stamp of each window's last paired frame (ns)
frame_end.npy          i8 (N,)      index of that frame among the session's paired frames
session.npy            i4 (N,)      row of ``meta.json`` ``sessions``
task.npy ...split.npy  i4 (N,)      rows of ``meta.json`` ``tables`` (task, participant, split)
phase_{left,right}     i1 (N,)      phase class (labels.PHASE_CLASSES) or -1
contact_{left,right}   i1 (N,)      contact 0/1 or -1
transition_{l,r}       i1 (N,H)     future contact transition per horizon: 0/1, -1 unknown
wrist.npy              i1 (N,)      wrist motion class (labels.WRIST_CLASSES) or -1
force_{left,right}     f4 (N,)      force target (N) or -1.0
meta.json                           config, layout fingerprint, sessions, label stats, sources
=====================  ===========  ==========================================================

A cache is complete when its ``meta.json`` (written last, atomically) parses and every array it
lists is there with its dtype and shape (:func:`cache_problem`). Beside ``out`` live the hidden
siblings of a build (``.<name>.partial-<pid>``: staging) and of an ``--overwrite`` swap
(``.<name>.replaced-<pid>``: the old cache moved aside); when ``out`` is missing, a complete sibling
left by a killed build or swap is the cache (:func:`locate_cache`; the next build renames it back).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

CACHE_FORMAT = "biview_touch_window_cache"
CACHE_VERSION = 1
META_FILE = "meta.json"
MISSING = -1
HANDS = ("left", "right")
UNKNOWN_FIELD = "unknown"
UNASSIGNED_SPLIT = "unassigned"
SESSION_FIELDS = ("task", "participant", "split")
LABEL_ARRAYS = ("phase_left", "phase_right", "contact_left", "contact_right", "transition_left",
                "transition_right", "wrist", "force_left", "force_right")
ID_ARRAYS = ("session", "task", "participant", "split")
STAGING_TAG = "partial"
REPLACED_TAG = "replaced"
OWNER_FILE = "OWNER"


class WindowsError(ValueError):
    """Bad bag set, session or window cache (the message says what, where and what was expected).

    A malformed ``config/windows.yaml`` is a :class:`~biview_touch_ros.core.schema.ConfigError`.
    """


def array_specs(T: int, C: int, H: int) -> dict[str, tuple[Any, tuple[int, ...]]]:
    """Every array of a cache: name -> (dtype, shape of one window's row), in file order (see the table)."""
    return {
        "left": (np.float32, (T, C)), "right": (np.float32, (T, C)),
        "end_stamp_ns": (np.int64, ()), "frame_end": (np.int64, ()),
        **{k: (np.int32, ()) for k in ID_ARRAYS},
        "phase_left": (np.int8, ()), "phase_right": (np.int8, ()),
        "contact_left": (np.int8, ()), "contact_right": (np.int8, ()),
        "transition_left": (np.int8, (H,)), "transition_right": (np.int8, (H,)),
        "wrist": (np.int8, ()), "force_left": (np.float32, ()), "force_right": (np.float32, ()),
    }


# ============================================================================= completeness, siblings


def read_meta(path: Path) -> dict[str, Any]:
    """The parsed ``meta.json`` of the cache directory ``path`` (format and version checked)."""
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise WindowsError(f"{path} is not a window cache: no {META_FILE} (build one with "
                           "`biview-touch windows BAGS --out DIR`; an interrupted build leaves none)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise WindowsError(f"{meta_path} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT or meta.get("version") != CACHE_VERSION:
        got = meta if not isinstance(meta, dict) else f"{meta.get('format')!r} v{meta.get('version')!r}"
        raise WindowsError(f"{meta_path}: format {got}, expected {CACHE_FORMAT!r} v{CACHE_VERSION}")
    return meta


def open_arrays(path: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every array ``meta`` lists, memory-mapped read-only; its dtype and shape checked against ``meta``."""
    arrays: dict[str, np.ndarray] = {}
    for name, spec in meta["arrays"].items():
        f = path / spec["file"]
        if not f.is_file():
            raise WindowsError(f"window cache {path}: array file {f.name} is missing")
        try:
            a = np.lib.format.open_memmap(f, mode="r")
        except (ValueError, OSError) as exc:  # a truncated file, a garbled header
            raise WindowsError(f"window cache {path}: array file {f.name} is unreadable ({exc})") from None
        if list(a.shape) != spec["shape"] or str(a.dtype) != spec["dtype"]:
            raise WindowsError(f"window cache {path}: {f.name} is {a.dtype}{list(a.shape)}, meta.json says "
                               f"{spec['dtype']}{spec['shape']} (the cache was modified)")
        arrays[name] = a
    return arrays


def cache_problem(path: Path) -> str | None:
    """Why ``path`` is not a complete window cache; None when it is one."""
    try:
        open_arrays(path, read_meta(path))
    except (WindowsError, KeyError, TypeError, OSError) as exc:
        return str(exc) or type(exc).__name__
    return None


def staging_dir(out: Path, pid: int | None = None, tag: str = STAGING_TAG) -> Path:
    """The hidden sibling of ``out`` a build uses: ``<parent>/.<out name>.<tag>-<pid>`` (tag partial / replaced)."""
    return out.parent / f".{out.name}.{tag}-{os.getpid() if pid is None else int(pid)}"


def sibling_dirs(out: Path, tag: str) -> list[tuple[Path, int]]:
    """``(folder, pid)`` of each ``.<out name>.<tag>-<pid>`` folder beside ``out``, sorted by name."""
    if not out.parent.is_dir():
        return []
    prefix = f".{out.name}.{tag}-"
    found = []
    for d in sorted(out.parent.iterdir()):
        suffix = d.name[len(prefix):]
        if d.name.startswith(prefix) and suffix.isdigit() and d.is_dir() and not d.is_symlink():
            found.append((d, int(suffix)))
    return found


def left_caches(out: Path) -> list[tuple[Path, int]]:
    """Complete caches a killed build / ``--overwrite`` swap left beside a missing ``out``, best first.

    A finished staging folder (the new cache, its build killed before the last rename) comes before
    a replaced one (the old cache moved aside); the newest ``meta.json`` first within each. Empty when
    ``out`` exists (then ``out`` is the cache, or it is not ours to guess about).
    """
    if out.exists() or out.is_symlink():
        return []
    ranked = []
    for rank, tag in enumerate((STAGING_TAG, REPLACED_TAG)):
        for d, pid in sibling_dirs(out, tag):
            if cache_problem(d) is None:
                ranked.append((rank, -(d / META_FILE).stat().st_mtime_ns, d.name, d, pid))
    return [(d, pid) for *_, d, pid in sorted(ranked)]


def locate_cache(out: Path) -> tuple[Path, str | None]:
    """The folder holding the cache ``out``: ``out`` itself, or (``out`` missing) a complete sibling left by a
    killed build or swap (:func:`left_caches`); with a note saying so (None for ``out`` itself).

    Raises:
        WindowsError: ``out`` is not a cache and no complete sibling stands in for it.
    """
    left = left_caches(out)
    if not left:
        return out, None
    d, pid = left[0]
    what = "finished new" if d.name.rsplit("-", 1)[0].endswith(STAGING_TAG) else "previous"
    return d, (f"{out} is missing (a build or --overwrite swap by process {pid} was killed before its last rename): "
               f"reading the {what} cache left at {d}; the next `biview-touch windows --out {out}` moves it back")
