"""Session-level label budgets (the seed's 5 / 10 / 25 % label-efficiency protocol).

Labels are budgeted per *session*, never per window, and only TRAIN sessions are eligible. One
seeded ordering of the eligible sessions is drawn; a budget of fraction f takes its first
``max(1, round(f * n))`` sessions, so budgets are nested by construction (5 % ⊂ 10 % ⊂ 25 %) and
do not depend on which other fractions are asked for. The ordering is stratified by task: each
task's sessions are shuffled and spread evenly over the ordering, so every prefix holds the tasks
in (close to) their corpus proportions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

TRAIN_SPLIT = "train"


class BudgetError(ValueError):
    """Bad budget request (fraction out of range, no eligible sessions, malformed session records)."""


def _field(rec: Any, name: str, k: int) -> str:
    value = rec.get(name) if isinstance(rec, Mapping) else getattr(rec, name, None)
    if value is None:
        raise BudgetError(f"session record #{k} has no {name!r} (expected fields session_id, split, task)")
    return str(value)


def budget_size(fraction: float, n_sessions: int) -> int:
    """Sessions in a budget: ``max(1, round(fraction * n_sessions))`` (half rounds up), at most n."""
    return min(n_sessions, max(1, math.floor(fraction * n_sessions + 0.5)))


def budget_order(sessions: Iterable[Any], seed: int, split: str = TRAIN_SPLIT) -> list[str]:
    """The seeded, task-stratified order of the eligible sessions' ids (budgets are its prefixes).

    Args:
        sessions: records (mappings or objects) with ``session_id``, ``split`` and ``task``.
        seed: RNG seed.
        split: the eligible split.

    Raises:
        BudgetError: a record lacks a field, a session id repeats, or no session is in ``split``.
    """
    by_task: dict[str, list[str]] = {}
    seen: set[str] = set()
    n_all = 0
    for k, rec in enumerate(sessions):
        n_all += 1
        sid = _field(rec, "session_id", k)
        if sid in seen:
            raise BudgetError(f"session id {sid!r} appears more than once")
        seen.add(sid)
        if _field(rec, "split", k) == split:
            by_task.setdefault(_field(rec, "task", k), []).append(sid)
    if not by_task:
        raise BudgetError(f"no session is in the {split!r} split (of {n_all} sessions): nothing to budget")
    rng = np.random.default_rng(seed)
    keyed: list[tuple[float, float, str]] = []
    for task in sorted(by_task):
        ids = sorted(by_task[task])
        perm = rng.permutation(len(ids))
        offset = rng.random()
        for rank, j in enumerate(perm):
            # evenly spread over [0, 1): rank r of n sits at (r + offset) / n; ties broken at random
            keyed.append(((rank + offset) / len(ids), float(rng.random()), ids[int(j)]))
    keyed.sort()
    return [sid for _, _, sid in keyed]


def session_budget(
    sessions: Iterable[Any], fractions: Sequence[float], seed: int = 0, split: str = TRAIN_SPLIT
) -> dict[float, set[str]]:
    """Nested session-level label budgets from the train split.

    Args:
        sessions: records with ``session_id``, ``split`` and ``task`` (mappings or objects).
        fractions: budget fractions in (0, 1], e.g. ``(0.05, 0.10, 0.25)``.
        seed: RNG seed (same sessions + seed -> same budgets).
        split: the eligible split (default ``"train"``).

    Returns:
        fraction -> set of session ids; each holds at least one session, and a smaller fraction's
        set is a subset of every larger one's.

    Raises:
        BudgetError: a fraction outside (0, 1], or see :func:`budget_order`.
    """
    fracs = [float(f) for f in fractions]
    for f in fracs:
        if not (0.0 < f <= 1.0) or math.isnan(f):
            raise BudgetError(f"budget fraction {f!r} is outside (0, 1] (e.g. 0.05 for a 5 % label budget)")
    order = budget_order(list(sessions), seed, split)
    return {f: set(order[: budget_size(f, len(order))]) for f in fracs}
