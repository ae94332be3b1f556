"""The simulated gloves' content: synthetic-corpus sessions as ready-to-publish, re-stamped message streams.

No ROS import: :class:`SimulatedGloves` uses the corpus generator's in-memory session simulation
(:class:`~biview_touch_ros.data.corpus.session.SessionSimulator`) and its vectorized CDR
serializers, so the live simulator publishes exactly the signals a corpus bag records: glove
readings (jitter, drops, sensor realism included), calibrated force and wrist poses, each on its
own device clock. A session's stamps are shifted so that its first sample lands on a chosen live
time; publication follows each message's log (transport) time, like a recorded rig.

Ground truth per glove frame i (once i >= T - 1): the force-derived phase and contact of the T
frames ending at i, from :mod:`biview_touch_ros.data.labels` (the labels the model is trained on).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.data import labels
from biview_touch_ros.data.corpus.cdr import ImageCdr, PoseStampedCdr
from biview_touch_ros.data.corpus.config import load_corpus_config
from biview_touch_ros.data.corpus.plan import SessionPlan, plan_corpus
from biview_touch_ros.data.corpus.session import SessionSimulator
from biview_touch_ros.data.corpus.tasks import parse_tasks

SIDES = ("left", "right")
KINDS = ("taxels", "force", "pose")


@dataclass
class SimSession:
    """One session, re-stamped, as message streams.

    Attributes:
        plan: the corpus plan entry (task, participant, roles, split).
        start_ns: live stamp of the session's first sample.
        end_ns: live log time of its last message.
        events_ns: (E,) live log times of all messages, ascending.
        events_stream: (E,) index into :attr:`streams` of each event.
        events_row: (E,) row of the event within its stream.
        streams: ``[(side, kind), ...]`` with kind in :data:`KINDS`.
        payloads: per stream (N, L) uint8 raw CDR messages (Image / PoseStamped).
        stamps_ns: per stream (N,) live header stamps.
        taxels: per side (N, C) float32 raw readings (for the MultiArray wire types).
        gt_phase, gt_contact: per side (N,) int phase index / 0-1 contact, -1 before frame T - 1.
        gt_force: per side (N,) total hand force (N) per frame.
    """

    plan: SessionPlan
    start_ns: int
    end_ns: int
    events_ns: np.ndarray
    events_stream: np.ndarray
    events_row: np.ndarray
    streams: list[tuple[str, str]]
    payloads: list[np.ndarray]
    stamps_ns: list[np.ndarray]
    taxels: dict[str, np.ndarray]
    gt_phase: dict[str, np.ndarray]
    gt_contact: dict[str, np.ndarray]
    gt_force: dict[str, np.ndarray]

    def describe(self) -> dict[str, Any]:
        """JSON-able summary (what ``~/session`` announces)."""
        p = self.plan
        return {"session_id": p.session_id, "index": p.index, "task": p.task.name, "task_family": p.task.family,
                "participant": p.participant.pid, "roles": {"active": p.active, "support": p.support},
                "coupled": bool(p.task.coupled), "duration_s": round((self.end_ns - self.start_ns) / 1e9, 3),
                "start_ns": self.start_ns}


def window_ground_truth(force: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame i: phase, contact of the ``window`` frames ending at i (-1 before), total force (N).

    Args:
        force: (N, C) calibrated force per taxel, newtons.
        window: T.

    Returns:
        phase (N,) int64, contact (N,) int64, total force (N,) float64.
    """
    total = labels.hand_force(force)
    n = total.shape[0]
    phase = np.full(n, -1, dtype=np.int64)
    contact = np.full(n, -1, dtype=np.int64)
    if n >= window:
        wins = np.lib.stride_tricks.sliding_window_view(total, window)  # (n - T + 1, T)
        E, L = labels.edge_means(wins)
        phase[window - 1:] = labels.phase_from_force(E, L)
        contact[window - 1:] = (np.asarray(L) >= labels.default_config().c).astype(np.int64)
    return phase, contact, total


class SimulatedGloves:
    """Sessions of a corpus config, in plan order (cycling), ready to publish live.

    Args:
        corpus_config: config file name under ``config/`` or a path.
        rate_hz: glove rate override (0 = the config's).
        seed: corpus seed override (-1 = the config's).
        tasks: keep only these task names (empty = all).
        window: T for the ground-truth labels.
    """

    def __init__(self, corpus_config: str | os.PathLike, rate_hz: float = 0.0, seed: int = -1,
                 tasks: tuple[str, ...] = (), window: int = 60) -> None:
        p = Path(corpus_config)
        path = p if p.exists() else config_path(str(corpus_config))
        overrides: dict[str, Any] = {}
        if rate_hz > 0:
            overrides["rate_hz"] = float(rate_hz)
        if seed >= 0:
            overrides["seed"] = int(seed)
        self.cfg = load_corpus_config(path, overrides or None)
        lay = Path(self.cfg.corpus.layout)
        self.layout = HandLayout.from_file(lay if lay.exists() else config_path(str(lay)))
        specs = parse_tasks(self.cfg.tasks, self.layout)
        plans, _ = plan_corpus(self.cfg, specs)
        if tasks:
            known = {t.name for t in specs}
            unknown = sorted(set(tasks) - known)
            if unknown:
                raise ValueError(f"unknown task(s) {unknown}; the corpus config has: {', '.join(sorted(known))}")
            plans = [q for q in plans if q.task.name in tasks]
        self.plans = plans
        self.window = int(window)
        self.rate_hz = float(self.cfg.glove.rate_hz)
        self._sim = SessionSimulator(self.cfg, self.layout)
        self._images = {s: ImageCdr(getattr(self.cfg.glove.frame_ids, s), self.layout.num_taxels) for s in SIDES}
        self._pose = PoseStampedCdr(self.cfg.tracker.frame_id)

    def session(self, k: int, start_ns: int, kinds: tuple[str, ...] = KINDS) -> SimSession:
        """The k-th session of the cycle, its first sample stamped ``start_ns``; only streams of ``kinds``."""
        plan = self.plans[k % len(self.plans)]
        rec = self._sim.simulate(plan)
        first = min(int(rec.glove[s].stamp_ns[0]) for s in SIDES)
        shift = int(start_ns) - first
        streams: list[tuple[str, str]] = []
        payloads: list[np.ndarray] = []
        stamps: list[np.ndarray] = []
        logs: list[np.ndarray] = []
        for side in SIDES:
            g, w = rec.glove[side], rec.wrist[side]
            for kind in kinds:
                if kind == "pose":
                    st, lg = w.stamp_ns + shift, w.log_ns + shift
                    payload = self._pose.serialize(st, w.poses)
                else:
                    st, lg = g.stamp_ns + shift, g.log_ns + shift
                    payload = self._images[side].serialize(st, g.taxels if kind == "taxels" else g.force)
                streams.append((side, kind))
                payloads.append(payload)
                stamps.append(st)
                logs.append(lg)
        events_ns = np.concatenate(logs)
        events_stream = np.concatenate([np.full(len(lg), i, dtype=np.int64) for i, lg in enumerate(logs)])
        events_row = np.concatenate([np.arange(len(lg), dtype=np.int64) for lg in logs])
        order = np.argsort(events_ns, kind="stable")
        gt = {s: window_ground_truth(rec.glove[s].force, self.window) for s in SIDES}
        return SimSession(
            plan=plan,
            start_ns=int(start_ns),
            end_ns=int(events_ns.max()),
            events_ns=events_ns[order],
            events_stream=events_stream[order],
            events_row=events_row[order],
            streams=streams,
            payloads=payloads,
            stamps_ns=stamps,
            taxels={s: rec.glove[s].taxels for s in SIDES},
            gt_phase={s: gt[s][0] for s in SIDES},
            gt_contact={s: gt[s][1] for s in SIDES},
            gt_force={s: gt[s][2] for s in SIDES},
        )
