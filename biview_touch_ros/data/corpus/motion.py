"""Wrist motion: minimum-jerk moves, tremor and tracker noise -> PoseStamped arrays.

Task programs describe moves in a *hand-canonical* frame: +x medial (towards the body midline),
+y forward, +z up, rotations as rotation vectors in the same frame. :func:`to_tracker` mirrors
them for the right hand (the tracker frame has the left hand at negative x). A wrist's position
is ``home + sum of move displacements x minimum-jerk profile + tremor + noise``; its orientation
is ``exp(sum of rotation vectors x profile + tremor + noise) * q_home`` (rotations about the
tracker axes).

Pose arrays are (N, 7): x, y, z (m), qx, qy, qz, qw.

:meth:`WristModel.kinematics` gives the noise-free (moves only, no tremor) acceleration and
rotation vector analytically (second derivative of the minimum-jerk profile); the held object's
load of :mod:`.physics` is computed from it at the glove's sample times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: mirror applied to (position, rotation vector) of the right hand: reflection x -> -x.
_MIRROR_POS = np.array([-1.0, 1.0, 1.0])
_MIRROR_ROT = np.array([1.0, -1.0, -1.0])


@dataclass
class Move:
    """A wrist move: displacement (m) and rotation vector (rad) in the hand-canonical frame."""

    t0: float
    duration_s: float
    dpos: np.ndarray
    drot: np.ndarray

    @property
    def end(self) -> float:
        """Time the move finishes."""
        return self.t0 + self.duration_s


def min_jerk(x: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 0 -> 1 on [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def min_jerk_acc(x: np.ndarray) -> np.ndarray:
    """Second derivative of :func:`min_jerk` with respect to ``x`` (0 outside [0, 1])."""
    inside = (x >= 0.0) & (x <= 1.0)
    return np.where(inside, 60.0 * x - 180.0 * x * x + 120.0 * x**3, 0.0)


def rotate(vec: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """(T, 3) vector ``vec`` (3,) rotated by rotation vectors ``rotvec`` (T, 3) (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=1)
    safe = np.where(angle > 1e-12, angle, 1.0)
    k = rotvec / safe[:, None]
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    v = np.broadcast_to(vec, rotvec.shape)
    return v * c + np.cross(k, v) * s + k * (k @ vec)[:, None] * (1.0 - c)


def to_tracker(side: str, vec: np.ndarray, rotation: bool) -> np.ndarray:
    """Map hand-canonical vectors (..., 3) of hand ``side`` into the tracker frame."""
    if side == "left":
        return vec
    return vec * (_MIRROR_ROT if rotation else _MIRROR_POS)


def quat_from_rpy(rpy: np.ndarray) -> np.ndarray:
    """(4,) quaternion (x, y, z, w) from roll, pitch, yaw (rad, extrinsic x-y-z)."""
    r, p, y = (float(v) / 2 for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w) of rotation vectors (N, 3)."""
    angle = np.linalg.norm(rotvec, axis=1)
    half = 0.5 * angle
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([rotvec * k[:, None], np.cos(half)[:, None]], axis=1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (x, y, z, w); broadcasts over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def _sines(t: np.ndarray, amp: float, freqs: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """(T, 3) smooth tremor: sum of sines per axis, amplitude ``amp`` per axis (RMS-normalized)."""
    if amp == 0.0:
        return np.zeros((len(t), 3))
    # freqs, phases: (3, n)
    s = np.sin(2 * np.pi * freqs[None] * t[:, None, None] + phases[None]).sum(axis=2)
    return amp * s / np.sqrt(freqs.shape[1])


@dataclass
class WristModel:
    """One wrist: home pose, task moves and tremor (sines with per-axis frequencies/phases)."""

    side: str
    home_pos: np.ndarray
    home_quat: np.ndarray
    moves: list[Move]
    tremor_pos_m: float
    tremor_rot_rad: float
    tremor_freqs: np.ndarray
    tremor_phases: np.ndarray

    def displacement(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) position offset and (T, 3) rotation vector, hand-canonical, from the moves."""
        pos = np.zeros((len(t), 3))
        rot = np.zeros((len(t), 3))
        for m in self.moves:
            prof = min_jerk((t - m.t0) / m.duration_s)[:, None]
            pos += prof * m.dpos[None, :]
            rot += prof * m.drot[None, :]
        return pos, rot

    def kinematics(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) acceleration (m/s^2) and (T, 3) rotation vector, hand-canonical, from the moves only."""
        acc = np.zeros((len(t), 3))
        rot = np.zeros((len(t), 3))
        for m in self.moves:
            x = (t - m.t0) / m.duration_s
            acc += (min_jerk_acc(x) / m.duration_s**2)[:, None] * m.dpos[None, :]
            if m.drot.any():
                rot += min_jerk(x)[:, None] * m.drot[None, :]
        return acc, rot

    def poses(self, t: np.ndarray, pos_noise_m: float, rot_noise_rad: float,
              rng: np.random.Generator) -> np.ndarray:
        """(T, 7) tracker poses at times ``t`` (s) with white tracker noise."""
        pos, rot = self.displacement(t)
        f, ph = self.tremor_freqs, self.tremor_phases
        pos = pos + _sines(t, self.tremor_pos_m, f[0], ph[0])
        rot = rot + _sines(t, self.tremor_rot_rad, f[1], ph[1])
        pos = to_tracker(self.side, pos, rotation=False) + self.home_pos[None, :]
        rot = to_tracker(self.side, rot, rotation=True)
        pos = pos + rng.normal(0.0, pos_noise_m, size=pos.shape) if pos_noise_m else pos
        rot = rot + rng.normal(0.0, rot_noise_rad, size=rot.shape) if rot_noise_rad else rot
        q = quat_mul(quat_exp(rot), self.home_quat[None, :])
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return np.concatenate([pos, q], axis=1)
