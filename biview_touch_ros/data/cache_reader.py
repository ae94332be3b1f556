"""The window cache reader: :class:`WindowCache`, a finished cache memory-mapped read-only.

The files and their dtypes / shapes: :mod:`biview_touch_ros.data.cache_format`; a cache is built by
:func:`biview_touch_ros.data.cache_writer.build_cache` (``biview-touch windows``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.budgets import BudgetError, ordered_budget, session_budget
from biview_touch_ros.data.cache_format import SESSION_FIELDS, WindowsError, locate_cache, open_arrays, read_meta

__all__ = ["WindowCache", "WindowsError"]

_LOCATE_TRIES = 3  # a sibling read while a swap renames it into place: look again (the swap is a few renames)


class WindowCache:
    """A finished window cache, memory-mapped read-only.

    Attributes:
        path: the cache directory.
        meta: the parsed ``meta.json``.
        left, right: (N, T, C) float32 memmaps.
        labels: name -> memmap (see :data:`~biview_touch_ros.data.cache_format.LABEL_ARRAYS`).
        end_stamp_ns, frame_end: (N,) int64.
        session_of: (N,) int32 row into :attr:`sessions`.
        sessions: per-session records (session_id, task, participant, split, window_start, window_stop, ...).
        found_at: the folder read: ``path``, or while ``path`` is missing after a killed build / ``--overwrite``
            swap, the complete cache it left beside it (:func:`~biview_touch_ros.data.cache_format.locate_cache`).
        found_note: why ``found_at`` is not ``path`` (None when it is).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.found_at, self.found_note, meta, self._arrays = self._open(self.path)
        self.meta = meta
        self.left = self._arrays["left"]
        self.right = self._arrays["right"]
        self.end_stamp_ns = self._arrays["end_stamp_ns"]
        self.frame_end = self._arrays["frame_end"]
        self.session_of = self._arrays["session"]
        self.labels = {k: self._arrays[k] for k in meta["label_arrays"]}
        self.sessions: list[dict[str, Any]] = meta["sessions"]

    @staticmethod
    def _open(path: Path) -> tuple[Path, str | None, dict[str, Any], dict[str, np.ndarray]]:
        """Locate, read and map the cache; a sibling that a finishing swap moves away meanwhile is looked up again."""
        for attempt in range(_LOCATE_TRIES):
            found, note = locate_cache(path)
            try:
                meta = read_meta(found)
                return found, note, meta, open_arrays(found, meta)
            except WindowsError:
                if found == path or attempt == _LOCATE_TRIES - 1:
                    raise
        raise AssertionError("unreachable")

    def __len__(self) -> int:
        return int(self.meta["num_windows"])

    @property
    def window(self) -> int:
        """T, frames per window."""
        return int(self.meta["window"])

    @property
    def layout_fingerprint(self) -> str:
        """Fingerprint of the hand layout the cache was built with."""
        return str(self.meta["layout"]["fingerprint"])

    def check_layout(self, layout: HandLayout) -> None:
        """Raise :class:`WindowsError` if ``layout`` is not the one the cache was built with."""
        if layout.fingerprint() != self.layout_fingerprint or layout.num_taxels != self.meta["num_taxels"]:
            raise WindowsError(
                f"window cache {self.path} was built for layout {self.meta['layout']['name']!r} "
                f"({self.layout_fingerprint}, C={self.meta['num_taxels']}), got {layout.name!r} "
                f"({layout.fingerprint()}, C={layout.num_taxels})"
            )

    def ids(self, key: str) -> np.ndarray:
        """(N,) int32 row into ``meta['tables'][key]`` for ``key`` in task / participant / split."""
        if key not in SESSION_FIELDS:
            raise KeyError(f"unknown id array {key!r} (expected one of {SESSION_FIELDS})")
        return self._arrays[key]

    def split_indices(self, split: str) -> np.ndarray:
        """(n,) int64 indices of the windows of sessions in ``split`` (e.g. ``"train"``), ascending."""
        table = self.meta["tables"]["split"]
        if split not in table:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.asarray(self._arrays["split"]) == table.index(split)).astype(np.int64)

    def session_indices(self, session_ids: Sequence[str] | set[str]) -> np.ndarray:
        """(n,) int64 indices of the windows of the given sessions, ascending."""
        wanted = set(session_ids)
        unknown = wanted - {s["session_id"] for s in self.sessions}
        if unknown:
            raise WindowsError(f"window cache {self.path}: unknown session id(s) {sorted(unknown)}")
        parts = [np.arange(s["window_start"], s["window_stop"], dtype=np.int64)
                 for s in self.sessions if s["session_id"] in wanted]
        return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    def budget_seed(self, seed: int | None = None) -> int:
        """``seed``, or the cache's budget seed (``config/windows.yaml`` budgets.seed) when None."""
        return int(self.meta["config"]["budget_seed"]) if seed is None else int(seed)

    def budget_sessions(self, fraction: float, seed: int | None = None, draw: int = 0) -> set[str]:
        """Session ids of the ``fraction`` label budget of ``draw`` (train split, nested across fractions)."""
        try:
            return session_budget(self.sessions, [fraction], self.budget_seed(seed), draw=draw)[float(fraction)]
        except BudgetError as exc:
            raise WindowsError(f"window cache {self.path}: {exc}") from None

    def ordered_budget(self, fraction: float, seed: int | None = None, draw: int = 0) -> list[str]:
        """The ``fraction`` budget's session ids of ``draw`` in budget order (see ``data/budgets.py``)."""
        try:
            return ordered_budget(self.sessions, fraction, self.budget_seed(seed), draw=draw)
        except BudgetError as exc:
            raise WindowsError(f"window cache {self.path}: {exc}") from None

    def budget_indices(self, fraction: float, seed: int | None = None, draw: int = 0) -> np.ndarray:
        """(n,) int64 window indices of the train sessions in the ``fraction`` label budget of ``draw``."""
        return self.session_indices(self.budget_sessions(fraction, seed, draw))
