"""The vocabulary task programs are written in: grasps, load changes, wrist moves, per role.

A :class:`ProgramBuilder` collects :class:`~.physics.Contact` and :class:`~.motion.Move` events for
the two roles (``"active"``, ``"support"``) of one session. Durations given as ``[lo, hi]`` ranges
are sampled and divided by the participant's speed; forces are sampled and multiplied by their
force scale. Contacts may be left *open* (hold until a later :meth:`ProgramBuilder.release`);
:meth:`ProgramBuilder.checkpoint`/:meth:`ProgramBuilder.rollback` let a program try a cycle and
drop it if it overruns the session.

Carrying: a contact made by a role listed in ``carry_roles`` holds the task's object (it feels the
object's inertial and tilt load, see :mod:`.physics`); a load change inherits its grasp's flag and a
program may override it (brushes never carry). Timing jitter: every event of a role listed in
``jitter_s`` (contact start, release time, move start) is shifted by its own uniform offset from that
range, so the two hands' choreography is only loosely co-timed while the physical cross-hand
coupling (applied later, at a fixed lag) stays locked to the other hand.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from biview_touch_ros.data.corpus.motion import Move
from biview_touch_ros.data.corpus.physics import Contact, PatternSampler

ROLES = ("active", "support")


@dataclass
class Participant:
    """Per-participant behaviour and sensor fit (sampled from the ``participant`` section)."""

    pid: str
    gain: float
    force_scale: float
    speed: float
    tremor_pos_m: float
    tremor_rot_rad: float
    force_tremor: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready view."""
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


class ProgramBuilder:
    """Collects one session's contacts and moves per role (times in s from session start)."""

    def __init__(self, rng: np.random.Generator, patterns: PatternSampler, contact_cfg: Any,
                 participant: Participant, reach_direction: np.ndarray, carry_roles: tuple[str, ...] = (),
                 jitter_s: Mapping[str, tuple[float, float]] | None = None) -> None:
        """``contact_cfg``: the config's ``contact`` section (``touch_s``, ``touch_fraction``,
        ``release_s`` ranges); ``reach_direction``: (3,) hand-canonical direction of :meth:`reach` (normalized here);
        ``carry_roles``: roles whose contacts carry the object; ``jitter_s``: role -> [lo, hi] s
        offset range of each of its events (module docstring)."""
        norm = float(np.linalg.norm(reach_direction))
        if norm == 0:
            raise ValueError("reach_direction must not be the zero vector")
        self.reach_dir = np.asarray(reach_direction, dtype=np.float64) / norm
        self.rng = rng
        self.patterns = patterns
        self.cfg = contact_cfg
        self.who = participant
        self.contacts: dict[str, list[Contact]] = {r: [] for r in ROLES}
        self.moves: dict[str, list[Move]] = {r: [] for r in ROLES}
        self._open: set[int] = set()
        self._role: dict[int, str] = {}
        self.carry_roles = frozenset(carry_roles)
        self.jitter_s = dict(jitter_s or {})

    # ------------------------------------------------------------------ sampling helpers
    def u(self, rng_range: list[float] | tuple[float, float]) -> float:
        """Uniform sample of ``[lo, hi]``."""
        return float(self.rng.uniform(rng_range[0], rng_range[1]))

    def ri(self, rng_range: list[int] | tuple[int, int]) -> int:
        """Uniform integer of ``[lo, hi]`` (inclusive)."""
        return int(self.rng.integers(rng_range[0], rng_range[1] + 1))

    def dur(self, rng_range: list[float] | tuple[float, float]) -> float:
        """A duration (s) from ``[lo, hi]`` at this participant's speed."""
        return self.u(rng_range) / self.who.speed

    def force(self, rng_range: list[float] | tuple[float, float]) -> float:
        """A force (N) from ``[lo, hi]`` at this participant's force scale."""
        return self.u(rng_range) * self.who.force_scale

    def sign(self) -> float:
        """-1 or +1 with equal probability."""
        return float(self.rng.choice((-1.0, 1.0)))

    def _jit(self, role: str, t: float) -> float:
        """``t`` shifted by this role's per-event timing jitter (unchanged for an unjittered role)."""
        span = self.jitter_s.get(role)
        if span is None or span[0] == span[1] == 0.0:
            return t
        return max(0.0, t + self.u(span))

    # ------------------------------------------------------------------ contacts
    def grasp(self, role: str, shares: np.ndarray | None, peak_n: float, t0: float, load_s: float,
              hold_s: float | None = None, unload_s: float = 0.0, *, touch: bool = True,
              like: Contact | None = None, mod_amp: float = 0.0, mod_hz: float = 0.0,
              carries: bool | None = None) -> Contact:
        """Add a contact of ``role``.

        Args:
            shares: (K,) region shares of the grasp (a fresh spatial pattern is sampled), or None
                with ``like`` to reuse another contact's pattern (a load change on the same grasp).
            peak_n: force at the top of the envelope (N).
            hold_s: hold duration; ``None`` leaves the contact open until :meth:`release`.
            touch: False for a pure load change (no touch/release steps, starts from zero).
            mod_amp, mod_hz: relative sinusoidal modulation during the contact (sway).
            carries: whether the contact holds the object (None: as ``like``, else by role).
        """
        if like is not None:
            pattern, region = like.pattern, like.shares
        else:
            assert shares is not None, "grasp needs region shares or like="
            pattern, region = self.patterns.sample(shares, self.rng)
        if carries is None:
            carries = like.carries if like is not None else role in self.carry_roles
        c = Contact(
            t0=self._jit(role, t0),
            touch_s=self.dur(self.cfg.touch_s) if touch else 0.0,
            touch_fraction=self.u(self.cfg.touch_fraction) if touch else 0.0,
            load_s=load_s, hold_s=0.0 if hold_s is None else hold_s, unload_s=unload_s,
            release_s=self.dur(self.cfg.release_s) if touch else 0.0,
            peak_n=peak_n, pattern=pattern, shares=region,
            mod_amp=mod_amp, mod_hz=mod_hz, mod_phase=float(self.rng.uniform(0, 2 * np.pi)), carries=carries,
        )
        self.contacts[role].append(c)
        self._role[id(c)] = role
        if hold_s is None:
            self._open.add(id(c))
        return c

    def load(self, role: str, like: Contact, peak_n: float, t0: float, load_s: float,
             hold_s: float | None = None, unload_s: float = 0.0, **kw: Any) -> Contact:
        """A load change on an existing grasp's pattern (no touch/release steps)."""
        return self.grasp(role, None, peak_n, t0, load_s, hold_s, unload_s, touch=False, like=like, **kw)

    def release(self, c: Contact, at: float, unload_s: float) -> Contact:
        """End an open contact: unloading starts at ``at`` (or when loading ends, if later)."""
        at = self._jit(self._role.get(id(c), ""), at)
        c.hold_s = max(0.0, at - c.hold_start)
        c.unload_s = unload_s
        self._open.discard(id(c))
        return c

    # ------------------------------------------------------------------ wrist moves
    def move(self, role: str, t0: float, duration_s: float, dpos: tuple[float, float, float] | np.ndarray = (0, 0, 0),
             drot: tuple[float, float, float] | np.ndarray = (0, 0, 0)) -> Move:
        """Add a wrist move (hand-canonical frame: +x medial, +y forward, +z up)."""
        m = Move(t0=self._jit(role, t0), duration_s=duration_s, dpos=np.asarray(dpos, dtype=np.float64),
                 drot=np.asarray(drot, dtype=np.float64))
        self.moves[role].append(m)
        return m

    def reach(self, role: str, t0: float, reach_m: tuple[float, float], reach_s: tuple[float, float]) -> Move:
        """Reach towards the work space in front of the midline."""
        return self.move(role, t0, self.dur(reach_s), dpos=self.reach_dir * self.u(reach_m))

    def home(self, role: str, t0: float, duration_s: float) -> Move:
        """Move back to the home pose (undo every displacement and rotation so far)."""
        pos = sum((m.dpos for m in self.moves[role]), np.zeros(3))
        rot = sum((m.drot for m in self.moves[role]), np.zeros(3))
        return self.move(role, t0, duration_s, dpos=-pos, drot=-rot)

    # ------------------------------------------------------------------ bookkeeping
    @property
    def end(self) -> float:
        """Latest end time of any event so far (0 if empty)."""
        ends = [c.end for r in ROLES for c in self.contacts[r]] + [m.end for r in ROLES for m in self.moves[r]]
        return max(ends, default=0.0)

    def checkpoint(self) -> tuple[dict[str, int], dict[str, int], frozenset[int]]:
        """Mark the current state for :meth:`rollback`."""
        return ({r: len(self.contacts[r]) for r in ROLES}, {r: len(self.moves[r]) for r in ROLES},
                frozenset(self._open))

    def rollback(self, mark: tuple[dict[str, int], dict[str, int], frozenset[int]]) -> None:
        """Drop every event added after ``mark``."""
        nc, nm, open_ = mark
        for r in ROLES:
            del self.contacts[r][nc[r]:]
            del self.moves[r][nm[r]:]
        self._open = set(open_)

    def check_closed(self, task: str) -> None:
        """Every contact must have been released by the end of a cycle."""
        if self._open:
            raise AssertionError(f"task program {task!r} left {len(self._open)} contact(s) open")
