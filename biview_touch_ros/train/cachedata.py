"""The training tools' view of a window cache (:class:`~biview_touch_ros.data.cache_reader.WindowCache`).

Adds what pretraining, probing and evaluation need on top of the cache reader: per-hand labels
stacked the way the readout heads emit them (hand axis 0 = left, 1 = right), per-window task /
session ids, split sizes, an identity record for resume checks, and the ground-truth cross-hand
coupling matrices the corpus generator stores in each session's metadata.

Label arrays (N windows, H horizons; -1 = missing everywhere):
``phase`` (N, 2) int64, ``contact`` (N, 2) int64, ``transition`` (N, 2, H) int64, ``wrist`` (N,)
int64, ``force`` (N, 2) float32 newtons.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.cache_format import WindowsError
from biview_touch_ros.data.cache_reader import WindowCache

__all__ = ["CacheView", "open_cache"]

DIRECTIONS = ("L<-R", "R<-L")


class CacheView:
    """Read-only helper around a :class:`WindowCache`.

    Args:
        cache: an opened window cache.
    """

    def __init__(self, cache: WindowCache) -> None:
        self.cache = cache
        self.path = cache.path
        self.left = cache.left
        self.right = cache.right
        self.frame_end = np.asarray(cache.frame_end, dtype=np.int64)
        self.session_code = np.asarray(cache.session_of, dtype=np.int64)
        self.sessions: list[dict[str, Any]] = cache.sessions
        self.meta = cache.meta

    # ------------------------------------------------------------------ sizes
    def __len__(self) -> int:
        return len(self.cache)

    @property
    def window(self) -> int:
        """T."""
        return self.cache.window

    @property
    def num_taxels(self) -> int:
        """C."""
        return int(self.meta["num_taxels"])

    @property
    def horizons_ms(self) -> tuple[int, ...]:
        """Transition horizons of the cache's labels (ms)."""
        return tuple(int(round(h)) for h in self.meta["horizons_ms"])

    def split_indices(self, split: str) -> np.ndarray:
        """(n,) window indices of ``split`` (ascending; empty if the split does not exist)."""
        return self.cache.split_indices(split)

    def split_sizes(self) -> dict[str, int]:
        """Windows per split."""
        return {s: int(self.split_indices(s).size) for s in self.meta["tables"]["split"]}

    def identity(self) -> dict[str, Any]:
        """What must not change between a run and its resume: path, size, layout, session ids."""
        return {
            "path": str(Path(self.path).resolve()),
            "num_windows": len(self),
            "layout_fingerprint": self.cache.layout_fingerprint,
            "sessions": len(self.sessions),
        }

    # ------------------------------------------------------------------ ids
    @cached_property
    def task_names(self) -> list[str]:
        """Task table (rows of :attr:`task_code`)."""
        return list(self.meta["tables"]["task"])

    @cached_property
    def task_code(self) -> np.ndarray:
        """(N,) int64 row of :attr:`task_names` per window."""
        return np.asarray(self.cache.ids("task"), dtype=np.int64)

    def session_ids(self, index: np.ndarray) -> np.ndarray:
        """Session id strings of the windows ``index``."""
        ids = np.array([s["session_id"] for s in self.sessions], dtype=object)
        return ids[self.session_code[index]]

    def budget_indices(self, fraction: float, seed: int | None = None, draw: int = 0) -> np.ndarray:
        """Train-split windows of the ``fraction`` session-level label budget of ``draw`` (nested across fractions)."""
        if fraction >= 1.0:
            return self.split_indices("train")
        return self.cache.budget_indices(fraction, seed, draw)

    def budget_sessions(self, fraction: float, seed: int | None = None, draw: int = 0) -> list[str]:
        """Sorted session ids of the ``fraction`` budget of ``draw``."""
        if fraction >= 1.0:
            return sorted(s["session_id"] for s in self.sessions if s["split"] == "train")
        return sorted(self.cache.budget_sessions(fraction, seed, draw))

    def ordered_budget(self, fraction: float, seed: int | None = None, draw: int = 0) -> list[str]:
        """Session ids of the ``fraction`` budget of ``draw`` in budget order (fraction 1: every train session)."""
        return self.cache.ordered_budget(fraction, seed, draw)

    def session_index(self, session_ids) -> np.ndarray:
        """(n,) ascending window indices of the given sessions."""
        return self.cache.session_indices(session_ids)

    @cached_property
    def task_coupled(self) -> dict[str, bool]:
        """Task name -> whether its sessions carry any non-zero ground-truth cross-hand coupling."""
        out: dict[str, bool] = {}
        for s in self.sessions:
            mats = _coupling_mats(s.get("coupling") or {})
            out[s["task"]] = out.get(s["task"], False) or any(bool(np.abs(m).sum() > 0) for m in mats.values())
        return out

    # ------------------------------------------------------------------ labels
    def labels(self, index: np.ndarray) -> dict[str, np.ndarray]:
        """Labels of windows ``index`` stacked per hand (see module docstring)."""
        lab = self.cache.labels
        idx = np.asarray(index, dtype=np.int64)
        return {
            "phase": np.stack([lab["phase_left"][idx], lab["phase_right"][idx]], axis=1).astype(np.int64),
            "contact": np.stack([lab["contact_left"][idx], lab["contact_right"][idx]], axis=1).astype(np.int64),
            "transition": np.stack([lab["transition_left"][idx], lab["transition_right"][idx]],
                                   axis=1).astype(np.int64),
            "wrist": np.asarray(lab["wrist"][idx], dtype=np.int64),
            "force": np.stack([lab["force_left"][idx], lab["force_right"][idx]], axis=1).astype(np.float32),
        }

    def target_labels(self, index: np.ndarray, target: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Labels of windows ``index`` where each sample scores only its target hand.

        ``target`` (n,): -1 = both hands (full visibility), 0 / 1 = left / right target (the other
        hand's per-hand labels are set to -1, missing); None = all -1. Wrist motion is kept.
        """
        lab = self.labels(index)
        if target is None:
            return lab
        target = np.asarray(target)
        for t in (0, 1):
            rows = target == t
            if rows.any():
                for k in ("phase", "contact", "transition", "force"):
                    lab[k][rows, 1 - t] = -1
        return lab

    # ------------------------------------------------------------------ ground truth
    def coupling_groups(self) -> dict[str, dict[str, Any]]:
        """Ground-truth cross-hand region coupling per (task, active hand) group of sessions.

        The corpus stores, per session, ``coupling`` = {"L<-R": (K, K), "R<-L": (K, K)} (rows =
        target region, columns = source region; which hand is active changes the matrices, so
        role-swapped sessions of a task form separate groups).

        Returns:
            ``"<task>|<active>-active"`` -> {"task", "active", "sessions": [ids], "L<-R": M, "R<-L": M,
            "coupled": bool}; sessions without coupling metadata are left out.
        """
        groups: dict[str, dict[str, Any]] = {}
        for s in self.sessions:
            mats = _coupling_mats(s.get("coupling") or {})
            if len(mats) != len(DIRECTIONS):
                continue
            roles = s.get("roles") or {}
            active = str(roles.get("active", "unknown"))
            key = f"{s['task']}|{active}-active"
            g = groups.setdefault(key, {"task": s["task"], "active": active, "sessions": [], **mats,
                                        "coupled": bool(any(np.abs(m).sum() > 0 for m in mats.values()))})
            for d in DIRECTIONS:
                if not np.allclose(g[d], mats[d]):
                    raise WindowsError(
                        f"window cache {self.path}: sessions of task {s['task']!r} with {active} active carry"
                        f" different {d} coupling matrices (session {s['session_id']!r})"
                    )
            g["sessions"].append(s["session_id"])
        return groups


def _coupling_mats(rec: dict) -> dict[str, np.ndarray]:
    mats = {}
    for d in DIRECTIONS:
        if d in rec:
            m = np.asarray(rec[d], dtype=np.float64)
            if m.ndim == 2 and m.shape[0] == m.shape[1]:
                mats[d] = m
    return mats


def open_cache(path: str | os.PathLike, layout: HandLayout | None = None) -> CacheView:
    """Open a window cache and check it was built for ``layout`` (default: the shipped layout).

    Raises:
        WindowsError: not a cache, modified arrays, or another layout.
    """
    cache = WindowCache(path)
    lay = layout or HandLayout.default()
    cache.check_layout(lay)
    if len(cache) == 0:
        raise WindowsError(f"window cache {path} holds no windows")
    return CacheView(cache)
