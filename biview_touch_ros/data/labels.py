"""Labels derived from calibrated force and wrist poses (seed "Datasets and Protocol", phase table).

The one implementation used by the window builder, the trainer and the evaluation tools; the
constants come from ``config/labels.yaml`` (:class:`LabelConfig`).

Definitions (units: force in newtons, stamps / horizons in frames unless stated):

- hand force: a hand's total force per frame = the **sum** of its calibrated per-taxel forces,
  (T, C) -> (T,) newtons (:func:`hand_force`).
- E, L: mean ``log(1 + force)`` of the hand force over the first / last ``edge_frames`` (15) frames
  of a window (:func:`edge_means`); ``c = log(1 + contact_threshold_newtons)`` = log(1.1).
- phase (:func:`phase_from_force`), exactly the seed's table with ``delta`` = 0.1:
  no_contact E<c, L<c; stable_contact E>=c, L>=c, |L-E|<=delta; onset E<c, L>=c;
  loading E>=c, L>=c, L-E>delta; unloading E>=c, L>=c, L-E<-delta; release E>=c, L<c.
- contact (:func:`window_contact`): L >= c.
- per-frame contact state (:func:`contact_states`): the mean log(1 + F) over the trailing
  ``smoothing_frames`` frames (fewer at the start of a stream) >= c. With smoothing_frames ==
  edge_frames (the shipped config) the state at frame k equals window_contact of the window ending
  at k, so transitions and contact use one definition.
- future transition (:func:`future_transition`): the contact state changes at some frame in
  (t, t + h], t = the window's last frame; unknown when t + h is past the stream's end.
- force target (:func:`force_target`): mean hand force over the last ``edge_frames`` frames (N).
- wrist motion (:func:`wrist_motion`): over the final ``window_ms`` (500 ms) of pose samples,
  displacement = ||p_end - p_start|| and rotation = the angle of q_start^-1 q_end; a wrist is active
  if displacement > 0.02 m or rotation > 0.15 rad (strictly: "exceeds").
"""

from __future__ import annotations

import functools
import math
import numbers
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from biview_touch_ros.core.schema import Field, Settings
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES

NO_CONTACT, STABLE_CONTACT, ONSET, LOADING, UNLOADING, RELEASE = range(len(PHASE_CLASSES))
STATIONARY, LEFT_ONLY, RIGHT_ONLY, BILATERAL = range(len(WRIST_CLASSES))

#: value of :func:`future_transitions` where the horizon runs past the end of the stream
UNKNOWN = -1


class LabelError(ValueError):
    """Invalid input to a label function (a malformed ``config/labels.yaml`` is a
    :class:`~biview_touch_ros.core.schema.ConfigError`)."""


# ---------------------------------------------------------------------------------------- config
def _positive(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, doc=doc)


@dataclass(frozen=True)
class LabelConfig(Settings):
    """Label constants (``config/labels.yaml``): the file's sections ``phase``, ``wrist``, ``transition``
    as flat attributes (:attr:`SECTIONS`; units and meanings in :attr:`TABLE`).

    Attributes:
        contact_threshold_newtons: contact threshold on the hand force, N (c = log(1 + this)).
        delta: stable-contact band on L - E, log(1 + N) units.
        edge_frames: frames averaged for E and L.
        wrist_window_ms: span over which wrist motion is measured, ms.
        wrist_displacement_m: displacement threshold, m.
        wrist_rotation_rad: rotation threshold, rad.
        horizons_ms: future-transition horizons, ms.
        smoothing_frames: trailing frames averaged for the per-frame contact state.
        source: the file the constants were read from (not a settings key; not compared).
    """

    TABLE: ClassVar = {
        "phase": Field("map", doc="phase-table constants", spec={
            "contact_threshold_newtons": _positive("contact threshold on the hand force, N (c = log(1 + this))"),
            "delta": _positive("stable-contact band on L - E, log(1 + N) units"),
            "edge_frames": Field("int", lo=1, doc="frames averaged for E and L"),
        }),
        "wrist": Field("map", doc="wrist-motion thresholds", spec={
            "window_ms": _positive("span over which wrist motion is measured, ms"),
            "displacement_m": _positive("displacement threshold, m"),
            "rotation_rad": _positive("rotation threshold, rad"),
        }),
        "transition": Field("map", doc="future contact transitions", spec={
            "horizons_ms": Field("list", item=_positive("horizon, ms"), min_len=1,
                                 doc="future-transition horizons, ms"),
            "smoothing_frames": Field("int", lo=1, doc="trailing frames averaged for the per-frame contact state"),
        }),
    }
    SECTIONS: ClassVar = {
        "phase": {"contact_threshold_newtons": "contact_threshold_newtons", "delta": "delta",
                  "edge_frames": "edge_frames"},
        "wrist": {"window_ms": "wrist_window_ms", "displacement_m": "wrist_displacement_m",
                  "rotation_rad": "wrist_rotation_rad"},
        "transition": {"horizons_ms": "horizons_ms", "smoothing_frames": "smoothing_frames"},
    }
    FILE: ClassVar[str] = "labels.yaml"
    WHAT: ClassVar[str] = "label config"

    contact_threshold_newtons: float
    delta: float
    edge_frames: int
    wrist_window_ms: float
    wrist_displacement_m: float
    wrist_rotation_rad: float
    horizons_ms: tuple[float, ...]
    smoothing_frames: int
    source: str = field(default="<dict>", compare=False)

    @property
    def c(self) -> float:
        """Contact threshold in log(1 + N) units: log(1 + contact_threshold_newtons)."""
        return math.log1p(self.contact_threshold_newtons)

    @classmethod
    def from_file(cls, path: str | os.PathLike | None = None) -> LabelConfig:
        """Load ``path`` (default: the shipped ``config/labels.yaml``; a missing path: FileNotFoundError)."""
        return cls.load(path)

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<dict>") -> LabelConfig:
        """Validate the parsed YAML structure ``{phase: {...}, wrist: {...}, transition: {...}}``."""
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        return obj


@functools.lru_cache(maxsize=1)
def default_config() -> LabelConfig:
    """The shipped ``config/labels.yaml`` (loaded once)."""
    return LabelConfig.from_file()


def _cfg(config: LabelConfig | None) -> LabelConfig:
    return default_config() if config is None else config


# ---------------------------------------------------------------------------------------- force
def _force_array(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
        raise LabelError(f"{what}: expected a real numeric array of forces (N), got dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if a.ndim == 0:
        raise LabelError(f"{what}: expected an array of per-frame forces, got a scalar")
    if a.size and not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0].tolist()
        raise LabelError(f"{what}: force contains NaN or inf (first at index {bad})")
    if a.size and a.min() < 0:
        bad = np.argwhere(a < 0)[0].tolist()
        raise LabelError(
            f"{what}: force must be >= 0 newtons (calibrated), got {a.min():.6g} N at index {bad}"
        )
    return a


def hand_force(force_frames: np.ndarray) -> np.ndarray:
    """Hand total force per frame: sum over taxels.

    Args:
        force_frames: (..., C) calibrated per-taxel force, newtons, >= 0.

    Returns:
        (...,) float64 total force, newtons.
    """
    a = _force_array(force_frames, "hand_force")
    return a.sum(axis=-1)


def _total(force_window: Any, what: str) -> np.ndarray:
    """(T,) hand force from a (T,) total or a (T, C) per-taxel window."""
    a = np.asarray(force_window)
    if a.ndim == 1:
        return _force_array(a, what)
    if a.ndim == 2:
        return hand_force(a)
    raise LabelError(f"{what}: expected (T,) total force or (T, C) per-taxel force, got shape {a.shape}")


def edge_means(total_force: np.ndarray, edge: int | None = None, config: LabelConfig | None = None) -> tuple[Any, Any]:
    """E and L: mean log(1 + F) over the first / last ``edge`` frames.

    Args:
        total_force: (..., T) hand force, newtons (leading dims are a batch).
        edge: frames per edge (default ``config.edge_frames``); T must be >= edge.

    Returns:
        (E, L): floats for a 1-D input, else (...,) float64 arrays.
    """
    edge = _cfg(config).edge_frames if edge is None else edge
    if isinstance(edge, bool) or not isinstance(edge, numbers.Integral) or edge < 1:
        raise LabelError(f"edge_means: edge must be a positive integer, got {edge!r}")
    a = _force_array(total_force, "edge_means")
    if a.shape[-1] < edge:
        raise LabelError(f"edge_means: window has {a.shape[-1]} frames, needs at least edge={edge}")
    logf = np.log1p(a)
    E = logf[..., :edge].mean(axis=-1)
    L = logf[..., -edge:].mean(axis=-1)
    if a.ndim == 1:
        return float(E), float(L)
    return E, L


def phase_from_force(
    E: Any, L: Any, c: float | None = None, delta: float | None = None, config: LabelConfig | None = None
) -> Any:
    """Interaction phase index (into :data:`PHASE_CLASSES`) from E and L, per the seed's table.

    Args:
        E, L: scalars or broadcastable arrays of mean log(1 + N).
        c: contact threshold in log units (default ``log(1 + config.contact_threshold_newtons)``).
        delta: stable band (default ``config.delta``).

    Returns:
        int for scalar inputs, else an int64 array of the broadcast shape.
    """
    cfg = None if (c is not None and delta is not None) else _cfg(config)
    c = cfg.c if c is None else float(c)
    delta = cfg.delta if delta is None else float(delta)
    e = np.asarray(E, dtype=np.float64)
    lv = np.asarray(L, dtype=np.float64)
    if not (np.isfinite(e).all() and np.isfinite(lv).all()):
        raise LabelError("phase_from_force: E and L must be finite (mean log(1 + force) values)")
    e, lv = np.broadcast_arrays(e, lv)
    e_on = e >= c
    l_on = lv >= c
    d = lv - e
    both = e_on & l_on
    out = np.select(
        [~e_on & ~l_on, ~e_on & l_on, e_on & ~l_on, both & (d > delta), both & (d < -delta)],
        [NO_CONTACT, ONSET, RELEASE, LOADING, UNLOADING],
        default=STABLE_CONTACT,
    ).astype(np.int64)
    return int(out) if out.ndim == 0 else out


def window_phase(force_window: np.ndarray, config: LabelConfig | None = None) -> int:
    """Phase index of one window from its (T,) hand force or (T, C) per-taxel force (newtons)."""
    cfg = _cfg(config)
    E, L = edge_means(_total(force_window, "window_phase"), config=cfg)
    return phase_from_force(E, L, config=cfg)


def window_contact(force_window: np.ndarray, config: LabelConfig | None = None) -> bool:
    """Contact of one window: L >= c, from (T,) hand force or (T, C) per-taxel force (newtons)."""
    cfg = _cfg(config)
    _, L = edge_means(_total(force_window, "window_contact"), config=cfg)
    return bool(L >= cfg.c)


def force_target(force_window: np.ndarray, config: LabelConfig | None = None) -> float:
    """Regression target: mean hand force over the last ``edge_frames`` frames, newtons.

    Args:
        force_window: (T,) hand force or (T, C) per-taxel force, newtons.
    """
    cfg = _cfg(config)
    total = _total(force_window, "force_target")
    if total.shape[0] < cfg.edge_frames:
        raise LabelError(f"force_target: window has {total.shape[0]} frames, needs at least {cfg.edge_frames}")
    return float(total[-cfg.edge_frames :].mean())


# ---------------------------------------------------------------------------------------- transitions
def horizon_frames(horizons_ms: Sequence[float] | None, rate_hz: float) -> tuple[int, ...]:
    """Horizons in frames: round(ms * rate_hz / 1000), halves up; each must be >= 1 frame.

    Args:
        horizons_ms: horizons in ms (None: ``config/labels.yaml``'s transition.horizons_ms).
        rate_hz: frame rate, Hz.
    """
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, numbers.Real) or not math.isfinite(rate_hz) or rate_hz <= 0:
        raise LabelError(f"horizon_frames: rate_hz must be a positive finite number, got {rate_hz!r}")
    hs = default_config().horizons_ms if horizons_ms is None else horizons_ms
    out = []
    for h in hs:
        if isinstance(h, bool) or not isinstance(h, numbers.Real) or not math.isfinite(h) or h <= 0:
            raise LabelError(f"horizon_frames: horizons must be positive ms, got {h!r}")
        n = math.floor(float(h) * float(rate_hz) / 1000.0 + 0.5)
        if n < 1:
            raise LabelError(f"horizon_frames: horizon {h} ms is shorter than one frame at {rate_hz} Hz")
        out.append(int(n))
    return tuple(out)


def contact_states(
    force_stream: np.ndarray, config: LabelConfig | None = None, smoothing_frames: int | None = None
) -> np.ndarray:
    """(N,) bool per-frame contact state: trailing mean of log(1 + F) over ``smoothing_frames`` >= c.

    Args:
        force_stream: (N,) hand force or (N, C) per-taxel force, newtons.
        smoothing_frames: trailing frames averaged (default ``config.smoothing_frames``); the first
            frames of the stream average what is available.
    """
    cfg = _cfg(config)
    s = cfg.smoothing_frames if smoothing_frames is None else smoothing_frames
    if isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 1:
        raise LabelError(f"contact_states: smoothing_frames must be a positive integer, got {s!r}")
    logf = np.log1p(_total(force_stream, "contact_states"))
    n = logf.shape[0]
    mean = np.empty(n, dtype=np.float64)
    head = min(s - 1, n)
    for k in range(head):  # partial windows at the stream start
        mean[k] = logf[: k + 1].mean()
    if n >= s:
        # same reduction as edge_means over a contiguous run of s values -> bit-identical means
        mean[s - 1 :] = np.lib.stride_tricks.sliding_window_view(logf, s).mean(axis=-1)
    return mean >= cfg.c


def future_transitions(
    force_stream: np.ndarray,
    ends: Sequence[int] | np.ndarray,
    horizons_frames: Sequence[int],
    config: LabelConfig | None = None,
    smoothing_frames: int | None = None,
) -> np.ndarray:
    """Future contact transitions for many windows at once.

    Args:
        force_stream: (N,) hand force or (N, C) per-taxel force of one continuous session, newtons.
        ends: (M,) frame index t of each window's last frame, 0 <= t < N.
        horizons_frames: (H,) horizons h >= 1, frames.

    Returns:
        (M, H) int8: 1 if the contact state changes at a frame in (t, t + h], 0 if not, -1
        (:data:`UNKNOWN`) if t + h > N - 1.
    """
    states = contact_states(force_stream, config, smoothing_frames)
    n = states.shape[0]
    t = np.asarray(ends)
    if t.ndim != 1 or not (t.size == 0 or np.issubdtype(t.dtype, np.integer)):
        raise LabelError(f"future_transitions: ends must be a 1-D integer array, got shape {t.shape} {t.dtype}")
    if t.size and (t.min() < 0 or t.max() >= n):
        raise LabelError(f"future_transitions: window ends must lie in [0, {n - 1}], got {t.min()}..{t.max()}")
    hs = np.asarray(list(horizons_frames))
    if hs.ndim != 1 or hs.size == 0 or not np.issubdtype(hs.dtype, np.integer) or hs.min() < 1:
        raise LabelError(f"future_transitions: horizons_frames must be positive integers, got {list(horizons_frames)}")
    changes = np.zeros(n, dtype=np.int64)
    changes[1:] = states[1:] != states[:-1]
    cum = np.cumsum(changes)  # cum[k] = changes at frames 1..k
    stop = t[:, None].astype(np.int64) + hs[None, :]
    known = stop <= n - 1
    out = np.full(stop.shape, UNKNOWN, dtype=np.int8)
    tt = np.broadcast_to(t[:, None], stop.shape)
    out[known] = (cum[stop[known]] - cum[tt[known]] > 0).astype(np.int8)
    return out


def future_transition(
    force_stream: np.ndarray,
    t: int,
    horizon_frames: int,
    config: LabelConfig | None = None,
    smoothing_frames: int | None = None,
) -> bool | None:
    """Whether the contact state changes at any frame in (t, t + h]; None if t + h is past the end.

    Args:
        force_stream: (N,) hand force or (N, C) per-taxel force, newtons.
        t: frame index of the window's last frame.
        horizon_frames: h >= 1, frames.
    """
    for name, v in (("t", t), ("horizon_frames", horizon_frames)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise LabelError(f"future_transition: {name} must be an integer, got {v!r}")
    v = future_transitions(force_stream, np.array([int(t)]), [int(horizon_frames)], config, smoothing_frames)[0, 0]
    return None if v == UNKNOWN else bool(v)


# ---------------------------------------------------------------------------------------- wrist
def _pose_array(pose_window: Any, what: str) -> np.ndarray:
    a = np.asarray(pose_window, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7:
        raise LabelError(f"{what}: expected poses of shape (N, 7) [x, y, z, qx, qy, qz, qw], got {a.shape}")
    if not np.isfinite(a).all():
        raise LabelError(f"{what}: poses contain NaN or inf (row {int(np.argwhere(~np.isfinite(a))[0, 0])})")
    return a


def quat_angle(q_start: np.ndarray, q_end: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) of q_start^-1 q_end; quaternions [qx, qy, qz, qw], any norm > 0."""
    qa = np.asarray(q_start, dtype=np.float64)
    qb = np.asarray(q_end, dtype=np.float64)
    na, nb = np.linalg.norm(qa), np.linalg.norm(qb)
    if qa.shape != (4,) or qb.shape != (4,):
        raise LabelError(f"quat_angle: quaternions must have shape (4,), got {qa.shape} and {qb.shape}")
    if na < 1e-12 or nb < 1e-12:
        raise LabelError("quat_angle: zero-norm quaternion (expected a rotation [qx, qy, qz, qw])")
    qa, qb = qa / na, qb / nb
    # relative rotation q_rel = conj(qa) * qb (Hamilton product), w-last
    ax, ay, az, aw = -qa[0], -qa[1], -qa[2], qa[3]
    bx, by, bz, bw = qb
    w = aw * bw - ax * bx - ay * by - az * bz
    v = np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )
    # atan2 form is accurate for small angles; |w| folds the double cover (q and -q)
    return float(2.0 * math.atan2(float(np.linalg.norm(v)), abs(float(w))))


def wrist_displacement_rotation(
    pose_window: np.ndarray, rate_hz: float, config: LabelConfig | None = None
) -> tuple[float, float]:
    """(displacement m, rotation rad) of one wrist over the final ``wrist_window_ms``.

    Args:
        pose_window: (N, 7) [x, y, z, qx, qy, qz, qw] sampled at ``rate_hz`` (the caller resamples
            the tracker onto the window's frame times), oldest first.
        rate_hz: sample rate, Hz. The final span covers n = round(window_ms * rate_hz / 1000) sample
            intervals, i.e. rows N - 1 - n and N - 1; N must be >= n + 1.
    """
    cfg = _cfg(config)
    a = _pose_array(pose_window, "wrist_motion")
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, numbers.Real) or not math.isfinite(rate_hz) or rate_hz <= 0:
        raise LabelError(f"wrist_motion: rate_hz must be a positive finite number, got {rate_hz!r}")
    n = math.floor(cfg.wrist_window_ms * float(rate_hz) / 1000.0 + 0.5)
    if n < 1:
        raise LabelError(f"wrist_motion: {cfg.wrist_window_ms} ms is shorter than one sample at {rate_hz} Hz")
    if a.shape[0] < n + 1:
        raise LabelError(
            f"wrist_motion: {a.shape[0]} pose samples cover less than {cfg.wrist_window_ms:g} ms at {rate_hz} Hz"
            f" (need at least {n + 1})"
        )
    start, end = a[-1 - n], a[-1]
    disp = float(np.linalg.norm(end[:3] - start[:3]))
    return disp, quat_angle(start[3:], end[3:])


def wrist_active(pose_window: np.ndarray, rate_hz: float, config: LabelConfig | None = None) -> bool:
    """True if displacement > ``wrist_displacement_m`` or rotation > ``wrist_rotation_rad``."""
    cfg = _cfg(config)
    disp, rot = wrist_displacement_rotation(pose_window, rate_hz, cfg)
    return disp > cfg.wrist_displacement_m or rot > cfg.wrist_rotation_rad


def wrist_motion(
    left_pose_window: np.ndarray, right_pose_window: np.ndarray, rate_hz: float, config: LabelConfig | None = None
) -> int:
    """Bilateral wrist-motion class index into :data:`WRIST_CLASSES`.

    Args:
        left_pose_window, right_pose_window: (N, 7) [x, y, z, qx, qy, qz, qw] poses at ``rate_hz``.
        rate_hz: pose sample rate, Hz.

    Returns:
        0 stationary, 1 left_only, 2 right_only, 3 bilateral.
    """
    left = wrist_active(left_pose_window, rate_hz, config)
    right = wrist_active(right_pose_window, rate_hz, config)
    return int(left) + 2 * int(right)
