"""Session-level label budgets (the seed's 5 / 10 / 25 % label-efficiency protocol).

Labels are budgeted per *session*, never per window, and only TRAIN sessions are eligible. One
seeded ordering of the eligible sessions is drawn per *draw*; a budget of fraction f takes its
first ``max(1, round(f * n))`` sessions, so budgets of one draw are nested by construction
(5 % ⊂ 10 % ⊂ 25 %) and do not depend on which other fractions are asked for. Draws are
independent orderings (draw 0 uses the seed itself, draw d > 0 the seed sequence ``(seed, d)``),
so repeated draws measure how much a result depends on *which* sessions were labelled.

The ordering is stratified by task x role (the stratum of a session is its task and which hand is
active, ``roles.active``; records without roles stratify by task only): first one session of one
stratum of every task (so every prefix of at least as many sessions as tasks holds every task),
then one session of each task's remaining strata (so every prefix at least as long as the number
of strata holds every task x role); then the remaining sessions of each stratum spread evenly over
the rest of the ordering, so longer prefixes hold the strata in (close to) their corpus proportions.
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


def stratum_of(rec: Any, k: int = 0) -> str:
    """``"<task>|<active side>"`` of a session record (``"<task>"`` when it carries no roles)."""
    task = _field(rec, "task", k)
    roles = rec.get("roles") if isinstance(rec, Mapping) else getattr(rec, "roles", None)
    active = roles.get("active") if isinstance(roles, Mapping) else None
    return f"{task}|{active}" if active else task


def draw_rng(seed: int, draw: int = 0) -> np.random.Generator:
    """RNG of budget draw ``draw`` (draw 0 = ``default_rng(seed)``, the single-draw ordering)."""
    if draw < 0:
        raise BudgetError(f"budget draw must be >= 0, got {draw}")
    return np.random.default_rng(seed if draw == 0 else np.random.SeedSequence([int(seed), int(draw)]))


def budget_order(sessions: Iterable[Any], seed: int, split: str = TRAIN_SPLIT, draw: int = 0) -> list[str]:
    """The seeded, task x role-stratified order of the eligible sessions' ids (budgets are its prefixes).

    Args:
        sessions: records (mappings or objects) with ``session_id``, ``split``, ``task`` and
            optionally ``roles`` ({"active": side}).
        seed: RNG seed.
        split: the eligible split.
        draw: independent draw number (0, 1, ...).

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
            by_task.setdefault(stratum_of(rec, k), []).append(sid)
    if not by_task:
        raise BudgetError(f"no session is in the {split!r} split (of {n_all} sessions): nothing to budget")
    rng = draw_rng(seed, draw)
    # cover round: the first session of every stratum, one stratum per task first (so a prefix of
    # len(tasks) holds every task), then the tasks' other roles
    by_parent: dict[str, list[str]] = {}
    for stratum in sorted(by_task):
        by_parent.setdefault(stratum.split("|")[0], []).append(stratum)
    cover_round = {}
    for strata in by_parent.values():
        for pos, j in enumerate(rng.permutation(len(strata))):
            cover_round[strata[int(j)]] = pos
    keyed: list[tuple[int, float, float, str]] = []
    for stratum in sorted(by_task):
        ids = sorted(by_task[stratum])
        perm = rng.permutation(len(ids))
        offset = rng.random()
        for rank, j in enumerate(perm):
            # then evenly spread over [0, 1): rank r of n sits at (r + offset) / n; ties broken at random
            head = cover_round[stratum] if rank == 0 else len(by_parent) + 1
            keyed.append((head, (rank + offset) / len(ids), float(rng.random()), ids[int(j)]))
    keyed.sort()
    return [sid for _, _, _, sid in keyed]


def num_strata(sessions: Iterable[Any], split: str = TRAIN_SPLIT) -> int:
    """Number of task x role strata among the ``split`` sessions."""
    return len({stratum_of(r, k) for k, r in enumerate(sessions) if _field(r, "split", k) == split})


def session_budget(
    sessions: Iterable[Any], fractions: Sequence[float], seed: int = 0, split: str = TRAIN_SPLIT, draw: int = 0
) -> dict[float, set[str]]:
    """Nested session-level label budgets from the train split.

    Args:
        sessions: records with ``session_id``, ``split`` and ``task`` (mappings or objects).
        fractions: budget fractions in (0, 1], e.g. ``(0.05, 0.10, 0.25)``.
        seed: RNG seed (same sessions + seed -> same budgets).
        split: the eligible split (default ``"train"``).
        draw: independent draw number (budgets are nested within a draw, not across draws).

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
    order = budget_order(list(sessions), seed, split, draw)
    return {f: set(order[: budget_size(f, len(order))]) for f in fracs}


def ordered_budget(sessions: Iterable[Any], fraction: float, seed: int = 0, split: str = TRAIN_SPLIT,
                   draw: int = 0) -> list[str]:
    """The ``fraction`` budget's session ids in budget order (the prefix of :func:`budget_order`)."""
    f = float(fraction)
    if not (0.0 < f <= 1.0) or math.isnan(f):
        raise BudgetError(f"budget fraction {f!r} is outside (0, 1] (e.g. 0.05 for a 5 % label budget)")
    order = budget_order(list(sessions), seed, split, draw)
    return order[: budget_size(f, len(order))]


def carve_validation(ordered: Sequence[str], fraction: float) -> tuple[list[str], list[str]]:
    """Split a budget's labelled sessions into (fit, validation) for early stopping / lr choice.

    The validation sessions are the last ``max(1, round(fraction * n))`` of the budget order
    (when the budget has two or more sessions; never all of them), so the fit part is itself a
    prefix of the stratified order and keeps its strata coverage. Both parts come from the
    labelled sessions only: no test or held-out window is ever read to stop or to choose.

    Raises:
        BudgetError: ``fraction`` outside [0, 1).
    """
    if not (0.0 <= fraction < 1.0):
        raise BudgetError(f"validation fraction {fraction!r} must be in [0, 1)")
    ids = list(ordered)
    if fraction == 0.0 or len(ids) < 2:
        return ids, []
    n_val = min(len(ids) - 1, max(1, math.floor(fraction * len(ids) + 0.5)))
    return ids[: len(ids) - n_val], ids[len(ids) - n_val:]
