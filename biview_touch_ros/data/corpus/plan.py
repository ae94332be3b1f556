"""Corpus plan: participants, the list of sessions (task x role x participant) and their splits.

Sessions are dealt round-robin over (task, role configuration) so that the first
``2 * len(tasks)`` sessions cover every task in both roles; participants are dealt from a
shuffled cycle. The number of sessions is enough to reach ``corpus.hours`` of target duration.

Splits (by session, never by window):

- ``heldout_task``: every session of ``splits.heldout_task`` (excluded from pretraining and
  probing, like the seed's T17),
- ``test``: the other sessions of the held-out participants (the last
  ``splits.test_participants`` participant ids),
- ``val``: a ``splits.val_fraction`` share of the remaining sessions, taken preferably from
  (task, role) groups that keep at least one training session,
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

from biview_touch_ros.data.corpus.program import Participant
from biview_touch_ros.data.corpus.schema import CorpusConfigError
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


def sample_participants(cfg: dict[str, Any], n: int, seed: int) -> list[Participant]:
    """``n`` participants ``P01..`` with behaviour drawn from the ``participant`` section."""
    pc = cfg["participant"]
    width = max(2, len(str(n)))
    out = []
    for i in range(n):
        rng = stream(seed, PARTICIPANT, i)
        out.append(Participant(
            pid=f"P{i + 1:0{width}d}",
            **{k: float(rng.uniform(*pc[k])) for k in
               ("gain", "force_scale", "speed", "tremor_pos_m", "tremor_rot_rad", "force_tremor")},
        ))
    return out


def plan_corpus(cfg: dict[str, Any], tasks: list[TaskSpec]) -> tuple[list[SessionPlan], list[Participant]]:
    """Sessions and participants of the corpus described by a validated config."""
    c, sp = cfg["corpus"], cfg["splits"]
    seed = c["seed"]
    names = [t.name for t in tasks]
    if sp["heldout_task"] not in names:
        raise CorpusConfigError(
            f"splits.heldout_task: {sp['heldout_task']!r} is not a task (tasks: {', '.join(names)})")
    participants = sample_participants(cfg, c["participants"], seed)
    test_ids = {p.pid for p in participants[-sp["test_participants"]:]}
    rng = stream(seed, PLAN)
    lo, hi = c["session_duration_s"]
    n_sessions = max(2 * len(tasks), math.ceil(c["hours"] * 3600.0 / ((lo + hi) / 2)))
    groups = [(t, side) for t in tasks for side in ("right", "left")]
    deal: list[Participant] = []
    plans: list[SessionPlan] = []
    start_ns = int(c["start_epoch_s"]) * 10**9
    for i in range(n_sessions):
        task, active = groups[i % len(groups)]
        if not deal:
            deal = [participants[j] for j in rng.permutation(len(participants))]
        who = deal.pop()
        dur = float(rng.uniform(lo, hi))
        split = "heldout_task" if task.name == sp["heldout_task"] else ("test" if who.pid in test_ids else "train")
        plans.append(SessionPlan(index=i, session_id=f"S{i:04d}", task=task, participant=who, active=active,
                                 split=split, duration_s=dur, start_ns=start_ns))
        start_ns += int(round((dur + rng.uniform(*c["session_gap_s"])) * 1e9))
    _assign_val(plans, sp["val_fraction"], rng)
    return plans, participants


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
    first = [p for p in order if left[(p.task.name, p.active)] >= 2]
    chosen: list[SessionPlan] = []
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
