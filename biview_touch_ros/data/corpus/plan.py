"""Corpus plan: participants, the list of sessions (task x role x participant) and their splits.

Sessions are dealt round-robin over (task, role configuration) so that the first
``2 * len(tasks)`` sessions cover every task in both roles. Participants: first, per
``splits.test_coverage``, one random session of every non-held-out (task, role) group
(``task_role``) or of every non-held-out task (``task``, role drawn at random) goes to a held-out
(test) participant, the test participants taken in turn; then every other session goes to a
participant with the fewest sessions so far (ties broken at random), so that participants carry
equal shares. The number of sessions is enough to reach ``corpus.hours`` of target duration.

Splits (by session, never by window):

- ``heldout_task``: every session of ``splits.heldout_task`` (excluded from pretraining and
  probing, like the seed's T17),
- ``test``: the other sessions of the held-out participants (the last
  ``splits.test_participants`` participant ids),
- ``val``: a ``splits.val_fraction`` share of the remaining sessions: first one session of each
  task (while the share allows), then any, taken preferably from (task, role) groups that keep
  at least one training session,
- ``train``: the rest.

Session ``i + 1`` starts ``session_gap_s`` after the planned end of session ``i`` on the recording
clock (a session may run a few seconds past its planned duration to finish its first cycle).

Random streams are derived from the corpus seed with :func:`stream` so that every session's
content depends only on ``(seed, session index)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data.corpus.config import CorpusSettings
from biview_touch_ros.data.corpus.program import Participant
from biview_touch_ros.data.corpus.tasks import TaskSpec

SIDES = ("left", "right")
SPLITS = ("train", "val", "test", "heldout_task")

#: stream domains for :func:`stream`
PLAN, PARTICIPANT, SESSION = 1, 2, 3


def stream(seed: int, domain: int, index: int = 0) -> np.random.Generator:
    """Independent random generator for ``(seed, domain, index)``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(domain, index)))


@dataclass
class SessionPlan:
    """One planned session (times in s; ``start_ns`` on the recording clock)."""

    index: int
    session_id: str
    task: TaskSpec
    participant: Participant
    active: str
    split: str
    duration_s: float
    start_ns: int

    @property
    def support(self) -> str:
        """Side of the support hand."""
        return "right" if self.active == "left" else "left"

    @property
    def bag_name(self) -> str:
        """Directory name of the session's bag."""
        return f"{self.session_id}_{self.task.name}_{self.participant.pid}_{self.active}-active"


def sample_participants(cfg: CorpusSettings, n: int, seed: int) -> list[Participant]:
    """``n`` participants ``P01..`` with behaviour drawn from the ``participant`` section."""
    pc = cfg.participant
    width = max(2, len(str(n)))
    out = []
    for i in range(n):
        rng = stream(seed, PARTICIPANT, i)
        out.append(Participant(
            pid=f"P{i + 1:0{width}d}",
            **{k: float(rng.uniform(*getattr(pc, k))) for k in
               ("gain", "force_scale", "speed", "tremor_pos_m", "tremor_rot_rad", "force_tremor")},
        ))
    return out


def plan_corpus(cfg: CorpusSettings, tasks: list[TaskSpec]) -> tuple[list[SessionPlan], list[Participant]]:
    """Sessions and participants of the corpus described by a validated config."""
    c, sp = cfg.corpus, cfg.splits
    seed = c.seed
    names = [t.name for t in tasks]
    if sp.heldout_task not in names:
        raise ConfigError(
            f"splits.heldout_task: {sp.heldout_task!r} is not a task (tasks: {', '.join(names)})")
    participants = sample_participants(cfg, c.participants, seed)
    test_ids = {p.pid for p in participants[-sp.test_participants:]}
    rng = stream(seed, PLAN)
    lo, hi = c.session_duration_s
    n_sessions = max(2 * len(tasks), math.ceil(c.hours * 3600.0 / ((lo + hi) / 2)))
    groups = [(t, side) for t in tasks for side in ("right", "left")]
    who = _deal_participants(n_sessions, groups, participants, sp, rng)
    plans: list[SessionPlan] = []
    start_ns = int(c.start_epoch_s) * 10**9
    for i in range(n_sessions):
        task, active = groups[i % len(groups)]
        dur = float(rng.uniform(lo, hi))
        p = who[i]
        split = "heldout_task" if task.name == sp.heldout_task else ("test" if p.pid in test_ids else "train")
        plans.append(SessionPlan(index=i, session_id=f"S{i:04d}", task=task, participant=p, active=active,
                                 split=split, duration_s=dur, start_ns=start_ns))
        start_ns += int(round((dur + rng.uniform(*c.session_gap_s)) * 1e9))
    _assign_val(plans, sp.val_fraction, rng)
    return plans, participants


def _deal_participants(n: int, groups: list[tuple[TaskSpec, str]], participants: list[Participant],
                       sp: Any, rng: np.random.Generator) -> list[Participant]:
    """Participant of each of the ``n`` sessions (module docstring: test coverage, then balance); ``sp``:
    the config's ``splits`` section."""
    G = len(groups)
    test = participants[-sp.test_participants:]
    slots: dict[tuple[str, str], list[int]] = {}
    for i in range(n):
        t, side = groups[i % G]
        slots.setdefault((t.name, side), []).append(i)
    need: list[tuple[str, str]] = []
    names = list(dict.fromkeys(t.name for t, _ in groups if t.name != sp.heldout_task))
    if sp.test_coverage == "task_role":
        need = [(name, side) for name in names for side in ("right", "left")]
    elif sp.test_coverage == "task":
        need = [(name, ("right", "left")[int(rng.integers(2))]) for name in names]
    who: list[Participant | None] = [None] * n
    count = {p.pid: 0 for p in participants}
    order = [test[j] for j in rng.permutation(len(test))]
    for k, g in enumerate(need):
        i = int(rng.choice(slots[g]))
        who[i] = order[k % len(order)]
        count[who[i].pid] += 1
    for i in range(n):
        if who[i] is None:
            tie = rng.permutation(len(participants))
            j = min(range(len(participants)), key=lambda q: (count[participants[q].pid], tie[q]))
            who[i] = participants[j]
            count[who[i].pid] += 1
    return who  # type: ignore[return-value]


def _assign_val(plans: list[SessionPlan], fraction: float, rng: np.random.Generator) -> None:
    """Move ``fraction`` of the train sessions to val, keeping >= 1 train session per group if possible."""
    train = [p for p in plans if p.split == "train"]
    n_val = int(round(fraction * len(train)))
    if fraction > 0 and len(train) >= 2:
        n_val = max(1, n_val)
    left: dict[tuple[str, str], int] = {}
    for p in train:
        left[(p.task.name, p.active)] = left.get((p.task.name, p.active), 0) + 1
    order = [train[j] for j in rng.permutation(len(train))]
    chosen: list[SessionPlan] = []
    seen: set[str] = set()
    for p in order:  # one session per task first (from a group that keeps a training session)
        g = (p.task.name, p.active)
        if len(chosen) == n_val:
            break
        if p.task.name not in seen and left[g] >= 2:
            left[g] -= 1
            seen.add(p.task.name)
            chosen.append(p)
    first = [p for p in order if left[(p.task.name, p.active)] >= 2 and p not in chosen]
    for p in first:
        if len(chosen) == n_val:
            break
        g = (p.task.name, p.active)
        if left[g] >= 2:
            left[g] -= 1
            chosen.append(p)
    for p in order:
        if len(chosen) == n_val:
            break
        if p not in chosen:
            chosen.append(p)
    for p in chosen:
        p.split = "val"
