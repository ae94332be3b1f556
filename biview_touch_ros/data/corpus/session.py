"""Simulate one session: task program -> ground-truth force, glove readings and wrist poses.

Everything of a session is computed at once as arrays (no per-frame Python): the program's
contacts are evaluated at each glove's own sample times, loaded with the held object's inertial
and tilt load from the noise-free wrist moves (the wrist trace, :mod:`.physics`), coupled across
hands with the task's ground-truth matrices and lags, passed through the sensor model, and the
wrist moves are evaluated at the tracker's sample times.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.corpus.config import CorpusSettings
from biview_touch_ros.data.corpus.motion import WristModel, quat_from_rpy, rotate
from biview_touch_ros.data.corpus.physics import (
    HandForceModel,
    PatternSampler,
    apply_holding_load,
    couple,
    holding_load,
)
from biview_touch_ros.data.corpus.plan import SESSION, SIDES, SessionPlan, stream
from biview_touch_ros.data.corpus.program import ProgramBuilder
from biview_touch_ros.data.corpus.sensor import GloveSensor, crosstalk_weights, sample_clock, transport_delay
from biview_touch_ros.data.corpus.tasks import build_session_program


@dataclass
class GloveStream:
    """One glove's recording: stamps/log times (N,) int64 ns, readings and force (N, C) float32."""

    stamp_ns: np.ndarray
    log_ns: np.ndarray
    taxels: np.ndarray
    force: np.ndarray


@dataclass
class PoseStream:
    """One wrist's recording: stamps/log times (M,) int64 ns, poses (M, 7) float64 (xyz, qxyzw)."""

    stamp_ns: np.ndarray
    log_ns: np.ndarray
    poses: np.ndarray


@dataclass
class SessionRecording:
    """A simulated session ready to be written (keyed by side ``"left"``/``"right"``)."""

    plan: SessionPlan
    duration_s: float
    glove: dict[str, GloveStream]
    wrist: dict[str, PoseStream]
    coupling: dict[str, np.ndarray]
    lag_s: dict[str, float]
    sensor: dict[str, dict[str, Any]] = field(default_factory=dict)
    contacts: dict[str, int] = field(default_factory=dict)
    coupling_free: dict[str, np.ndarray] = field(default_factory=dict)
    object_mass_kg: dict[str, float] = field(default_factory=dict)


def side_of(plan: SessionPlan, role: str) -> str:
    """Side playing ``role`` in this session."""
    return plan.active if role == "active" else plan.support


def role_of(plan: SessionPlan, side: str) -> str:
    """Role of ``side`` in this session."""
    return "active" if side == plan.active else "support"


def direction_key(plan: SessionPlan, target_side: str) -> str:
    """Role-level coupling key (``support<-active`` / ``active<-support``) of a target side."""
    return "support<-active" if role_of(plan, target_side) == "support" else "active<-support"


def side_key(target_side: str) -> str:
    """Side-level coupling key of a target side: ``L<-R`` or ``R<-L``."""
    return "L<-R" if target_side == "left" else "R<-L"


@dataclass
class _SessionModels:
    """What one session draws before sampling clocks: program, per-side force / wrist models, masses, lags."""

    plan: SessionPlan
    builder: ProgramBuilder
    duration: float
    hands: dict[str, HandForceModel]
    lags: dict[str, float]
    wrists: dict[str, WristModel]
    mass: dict[str, float]
    normal_home: np.ndarray
    free_pattern: dict[str, np.ndarray]


class SessionSimulator:
    """Simulates sessions of one validated config on one layout (shared precomputations)."""

    def __init__(self, cfg: CorpusSettings, layout: HandLayout) -> None:
        self.cfg = cfg
        self.layout = layout
        cc = cfg.contact
        self.patterns = PatternSampler(layout, tuple(cc.blob_sigma_m), cc.blob_floor, cc.blob_jitter_m)
        s = cfg.sensor
        self.crosstalk = crosstalk_weights(layout, s.crosstalk_radius_m, s.crosstalk_sigma_m)

    def simulate(self, plan: SessionPlan) -> SessionRecording:
        """Simulate ``plan``; deterministic in ``(corpus seed, plan.index)``."""
        rng = stream(self.cfg.corpus.seed, SESSION, plan.index)
        m = self._models(plan, rng)
        glove: dict[str, GloveStream] = {}
        sensor_info: dict[str, dict[str, Any]] = {}
        for side in SIDES:
            glove[side], sensor_info[side] = self._glove(m, side, rng)
        wrist = self._poses(m, rng)
        task = plan.task
        keys = {side: (side_key(side), direction_key(plan, side)) for side in SIDES}
        return SessionRecording(plan=plan, duration_s=m.duration, glove=glove, wrist=wrist,
                                coupling={k: task.coupling[d] for k, d in keys.values()},
                                lag_s={k: m.lags[d] for k, d in keys.values()}, sensor=sensor_info,
                                contacts={side: len(m.builder.contacts[role_of(plan, side)]) for side in SIDES},
                                coupling_free={k: task.coupling_free[d] for k, d in keys.values()},
                                object_mass_kg=m.mass)

    def _models(self, plan: SessionPlan, rng: np.random.Generator) -> _SessionModels:
        """Draw the session's program, force and wrist models, lags and contact-free patterns (in this order)."""
        cfg = self.cfg
        c = cfg.corpus
        task = plan.task
        b = ProgramBuilder(rng, self.patterns, cfg.contact, plan.participant, np.asarray(cfg.motion.reach_direction),
                           carry_roles=task.carry_roles,
                           jitter_s={"support": cfg.choreography.support_jitter_s})
        t_start = float(rng.uniform(*c.idle_start_s))
        idle_end = float(rng.uniform(*c.idle_end_s))
        end = build_session_program(task, b, t_start, plan.duration_s - idle_end, c.cycle_gap_s)
        hands = self._hand_models(plan, b, rng)
        lags = {d: float(rng.uniform(*task.lag_s[d])) for d in task.lag_s}
        wrists, mass = self._wrist_models(plan, b, rng)
        normal_home = np.asarray(cfg.wrist_load.normal, dtype=np.float64)
        normal_home /= np.linalg.norm(normal_home)
        return _SessionModels(plan=plan, builder=b, duration=max(plan.duration_s, end + idle_end), hands=hands,
                              lags=lags, wrists=wrists, mass=mass, normal_home=normal_home,
                              free_pattern=self._free_patterns(plan, rng))

    def _hand_models(self, plan: SessionPlan, b: ProgramBuilder, rng: np.random.Generator
                     ) -> dict[str, HandForceModel]:
        """Each side's contacts (of its role) with its own force tremor."""
        cc = self.cfg.contact
        n_trem = cc.tremor_components
        return {side: HandForceModel(
            contacts=b.contacts[role_of(plan, side)], tremor_amp=plan.participant.force_tremor,
            tremor_freqs=rng.uniform(*cc.tremor_hz, size=n_trem),
            tremor_phases=rng.uniform(0, 2 * np.pi, size=n_trem), num_regions=self.layout.num_regions)
            for side in SIDES}

    def _wrist_models(self, plan: SessionPlan, b: ProgramBuilder, rng: np.random.Generator
                      ) -> tuple[dict[str, WristModel], dict[str, float]]:
        """Each side's wrist model (moves of its role, tremor) and held-object mass (0 for a role that carries none)."""
        cfg, task, who = self.cfg, plan.task, plan.participant
        mc = cfg.motion
        mass_range = task.mass_kg if task.mass_kg is not None else cfg.wrist_load.mass_kg
        wrists: dict[str, WristModel] = {}
        mass: dict[str, float] = {}
        for side in SIDES:
            home = getattr(cfg.tracker.home, side)
            wrists[side] = WristModel(
                side=side, home_pos=np.asarray(home.position_m),
                home_quat=quat_from_rpy(np.asarray(home.rpy_rad)),
                moves=b.moves[role_of(plan, side)], tremor_pos_m=who.tremor_pos_m, tremor_rot_rad=who.tremor_rot_rad,
                tremor_freqs=rng.uniform(*mc.tremor_hz, size=(2, 3, mc.tremor_components)),
                tremor_phases=rng.uniform(0, 2 * np.pi, size=(2, 3, mc.tremor_components)))
            carrying = role_of(plan, side) in task.carry_roles
            mass[side] = float(rng.uniform(*mass_range)) if carrying else 0.0
        return wrists, mass

    def _free_patterns(self, plan: SessionPlan, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Per direction, (K, C) contact blobs of the regions a contact-free coupling loads."""
        K, C = self.layout.num_regions, self.layout.num_taxels
        free_pattern: dict[str, np.ndarray] = {}
        for d in plan.task.lag_s:
            Mf = plan.task.coupling_free[d]
            P = np.zeros((K, C))
            for k in np.flatnonzero(Mf.any(axis=1)):
                P[k] = self.patterns.sample(np.eye(K)[k], rng)[0]
            free_pattern[d] = P
        return free_pattern

    def _own_force(self, m: _SessionModels, side: str, t: np.ndarray,
                   with_taxels: bool) -> tuple[np.ndarray | None, np.ndarray]:
        """The hand's own (T, C) taxel (or None) and (T, K) region force: contacts + held-object load."""
        hand = m.hands[side]
        wl = self.cfg.wrist_load
        R = hand.region_force(t)
        F = hand.taxel_force(t, self.layout.num_taxels) if with_taxels else None
        if m.mass[side] > 0:
            acc, rot = m.wrists[side].kinematics(t)
            load = holding_load(acc, rotate(m.normal_home, rot), m.normal_home, m.mass[side], wl.gravity_m_s2)
            carry = hand.region_force(t, carrying_only=True)
            F, R = apply_holding_load(F, R, carry, load, wl.gate_n, self.layout.region_of_taxel)
        return F, R

    def _glove(self, m: _SessionModels, side: str, rng: np.random.Generator
               ) -> tuple[GloveStream, dict[str, Any]]:
        """One glove's clock, coupled ground-truth force and sensor readings; and its sensor's description."""
        g, plan, task = self.cfg.glove, m.plan, m.plan.task
        other = "right" if side == "left" else "left"
        t = sample_clock(m.duration, g.rate_hz, float(rng.uniform(*g.clock_offset_s)), g.stamp_jitter_s,
                         g.stamp_jitter_max_s, g.drop_rate, g.burst_rate_hz, tuple(g.burst_frames), rng)
        d = direction_key(plan, side)
        M = task.coupling[d]
        own_F, own_R = self._own_force(m, side, t, with_taxels=True)
        src_R = self._own_force(m, other, t - m.lags[d], with_taxels=False)[1] if M.any() else np.zeros_like(own_R)
        force, _ = couple(own_F, own_R, src_R, M, self.cfg.contact.coupling_gate_n, self.layout.region_of_taxel,
                          M_free=task.coupling_free[d], free_pattern=m.free_pattern[d])
        force = force.astype(np.float32)
        sensor = GloveSensor.sample(self.cfg.sensor, self.layout, plan.participant.gain, rng, weights=self.crosstalk)
        taxels = sensor.read(force, t, rng)
        stamp = plan.start_ns + np.round(t * 1e9).astype(np.int64)
        log = stamp + np.round(transport_delay(len(t), g.transport_delay_s, rng) * 1e9).astype(np.int64)
        info = {"dead_taxels": np.flatnonzero(sensor.dead).tolist(),
                "saturated_taxels": np.flatnonzero(sensor.saturated).tolist(),
                "gain": round(sensor.gain, 6)}
        return GloveStream(stamp_ns=stamp, log_ns=log, taxels=taxels, force=force), info

    def _poses(self, m: _SessionModels, rng: np.random.Generator) -> dict[str, PoseStream]:
        """Both wrists' tracker streams (one tracker clock offset)."""
        tr = self.cfg.tracker
        wrist: dict[str, PoseStream] = {}
        tracker_offset = float(rng.uniform(*tr.clock_offset_s))
        for side in SIDES:
            t = sample_clock(m.duration, tr.rate_hz, tracker_offset, tr.stamp_jitter_s, tr.stamp_jitter_max_s,
                             tr.drop_rate, 0.0, (1, 1), rng)
            poses = m.wrists[side].poses(t, tr.position_noise_m, tr.rotation_noise_rad, rng)
            stamp = m.plan.start_ns + np.round(t * 1e9).astype(np.int64)
            log = stamp + np.round(transport_delay(len(t), tr.transport_delay_s, rng) * 1e9).astype(np.int64)
            wrist[side] = PoseStream(stamp_ns=stamp, log_ns=log, poses=poses)
        return wrist
