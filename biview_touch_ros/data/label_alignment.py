"""Labels of recorded windows: force / pose streams aligned to a session's pairs, then per-window labels.

The one implementation of the label rules on recorded sessions, used by the window cache
(:func:`biview_touch_ros.data.cache_writer.build_cache`) and the replay
(:func:`biview_touch_ros.train.replay.replay_bag`), so cache labels and replay metrics agree:

1. :func:`session_label_inputs` matches each hand's calibrated force samples to its frames by
   stamp (within ``force_match_ms``; frames resampled to the model's rate get the force
   interpolated at their stamps instead) and resamples the wrist poses at the pair stamps (linear
   position, normalized-lerp rotation, only between samples at most ``pose_max_gap_ms`` apart).
2. :func:`window_labels` applies :mod:`biview_touch_ros.data.labels` to every window. Anything not
   measurable is -1 (:data:`~biview_touch_ros.data.cache_format.MISSING`), never invented.

Shapes: P pairs of a session, M windows, T frames per window, H horizons.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import GloveStreams, TopicStream
from biview_touch_ros.data.cache_format import MISSING, WindowsError
from biview_touch_ros.data.windows_config import WindowsConfig
from biview_touch_ros.stream.settings import ms_to_ns


def match_stamps(ref_stamps: np.ndarray, query: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``ref_stamps`` entry for each query stamp.

    Args:
        ref_stamps: (R,) int64 sorted stamps.
        query: (Q,) int64 stamps.
        tol_ns: largest accepted |difference| (inclusive).

    Returns:
        ``(index (Q,) int64, valid (Q,) bool)``; index is 0 where invalid.
    """
    if ref_stamps.size == 0:
        return np.zeros(query.shape, np.int64), np.zeros(query.shape, bool)
    hi = np.clip(np.searchsorted(ref_stamps, query, side="left"), 0, ref_stamps.size - 1)
    lo = np.clip(hi - 1, 0, ref_stamps.size - 1)
    pick = np.where(np.abs(ref_stamps[lo] - query) <= np.abs(ref_stamps[hi] - query), lo, hi)
    valid = np.abs(ref_stamps[pick] - query) <= tol_ns
    return np.where(valid, pick, 0).astype(np.int64), valid


def resample_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray,
                   max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Wrist poses at the query stamps: linear position, normalized-lerp (shortest arc) rotation.

    Args:
        stamps: (M,) int64 pose stamps (any order; sorted here).
        poses: (M, 7) float64 ``[x, y, z, qx, qy, qz, qw]``.
        query: (Q,) int64 stamps to sample at.
        max_gap_ns: a query is valid on a sample, or between two samples at most this far apart.

    Returns:
        ``(poses (Q, 7) float64 with unit quaternions, valid (Q,) bool)``; invalid rows are 0.
    """
    out = np.zeros((query.size, 7), np.float64)
    n = stamps.size
    if n == 0:
        return out, np.zeros(query.shape, bool)
    order = np.argsort(stamps, kind="stable")
    st, ps = stamps[order], poses[order]
    hi = np.searchsorted(st, query, side="right")  # first sample after the query
    lo = hi - 1  # last sample at or before it
    lo_c, hi_c = np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1)
    exact = (lo >= 0) & (st[lo_c] == query)
    inside = (lo >= 0) & (hi < n)
    gap = st[hi_c] - st[lo_c]
    valid = exact | (inside & (gap <= max_gap_ns))
    w = np.where(exact | ~inside, 0.0, (query - st[lo_c]) / np.where(gap > 0, gap, 1))[:, None]
    a, b = ps[lo_c], ps[hi_c]
    pos = a[:, :3] + w * (b[:, :3] - a[:, :3])
    sign = np.where((a[:, 3:] * b[:, 3:]).sum(axis=1, keepdims=True) < 0, -1.0, 1.0)
    q = (1.0 - w) * a[:, 3:] + w * sign * b[:, 3:]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    valid &= norm[:, 0] > 1e-9
    out[valid, :3] = pos[valid]
    out[valid, 3:] = q[valid] / norm[valid]
    return out, valid


@dataclass
class HandLabelInputs:
    """What the labels of one hand need, per pair of one session (P pairs, Nf force samples).

    Attributes:
        total_force: (Nf,) float64 total hand force (N) of the stamp-sorted force stream, or None
            when the bag has no force messages for this hand.
        force_idx: (P,) int64 row of ``total_force`` matched to this hand's frame of each pair (0 where invalid).
        force_ok: (P,) bool whether a force sample lies within ``force_match_ms`` of that frame.
        poses: (P, 7) float64 wrist pose ``[x, y, z, qx, qy, qz, qw]`` at each pair stamp (0 where invalid).
        pose_ok: (P,) bool whether the pose could be resampled there (inside the track, no long gap).
        notes: why labels will be -1, human-readable (kept in the cache's session record).
    """

    total_force: np.ndarray | None
    force_idx: np.ndarray
    force_ok: np.ndarray
    poses: np.ndarray
    pose_ok: np.ndarray
    notes: list[str] = field(default_factory=list)


def interpolate_track(stamps: np.ndarray, values: np.ndarray, query: np.ndarray, max_gap_ns: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of a scalar track at query stamps, only between samples at most ``max_gap_ns`` apart.

    Args:
        stamps: (N,) int64 sorted sample stamps (ns).
        values: (N,) float64 samples.
        query: (P,) int64 stamps to evaluate at.
        max_gap_ns: largest bracketing interval interpolated across (ns).

    Returns:
        ((P,) float64 values (0 where invalid), (P,) bool valid: inside the track and the bracket <= max gap).
        A query equal to a sample stamp takes that sample.
    """
    q = np.asarray(query, dtype=np.int64)
    out, ok = np.zeros(q.size), np.zeros(q.size, bool)
    if stamps.size == 0 or q.size == 0:
        return out, ok
    hi = np.searchsorted(stamps, q, side="left")
    exact = (hi < stamps.size) & (stamps[np.minimum(hi, stamps.size - 1)] == q)
    out[exact], ok[exact] = values[hi[exact]], True
    inner = ~exact & (hi > 0) & (hi < stamps.size)
    lo_i, hi_i = hi[inner] - 1, hi[inner]
    span = stamps[hi_i] - stamps[lo_i]
    good = span <= max_gap_ns
    w = (q[inner] - stamps[lo_i]) / np.maximum(span, 1)
    vals = values[lo_i] + w * (values[hi_i] - values[lo_i])
    idx = np.flatnonzero(inner)
    out[idx[good]], ok[idx[good]] = vals[good], True
    return out, ok


def hand_label_inputs(force: TopicStream | None, pose: TopicStream | None, frame_stamps: np.ndarray,
                      pair_stamps: np.ndarray, cfg: WindowsConfig, hand: str, bag: Path,
                      resampled: bool = False) -> HandLabelInputs:
    """Match one hand's force samples and resample its wrist poses onto the session's pairs.

    Frames at their recorded stamps take the force sample stamped within ``force_match_ms``. Frames
    the stream path resampled onto the model's grid (``resampled``) lie between force samples: the
    total hand force is then interpolated linearly at each frame stamp (between samples at most
    ``pose_max_gap_ms`` apart, the windows config's interpolation bound), and the force track of
    the labels is that per-frame series (so transition horizons count model frames).

    Args:
        force: the hand's calibrated force stream ((Nf, C') newtons), or None.
        pose: the hand's wrist pose stream ((Np, 7)), or None.
        frame_stamps: (P,) int64 stamp of this hand's frame in each pair (force is matched to it).
        pair_stamps: (P,) int64 pair stamps (poses are resampled there: the same instants for both hands).
        cfg: windows config (``force_match_ms``, ``pose_max_gap_ms``).
        hand: ``"left"`` / ``"right"`` (for the notes).
        bag: the bag (for error messages).

    Raises:
        WindowsError: the force topic holds negative / non-finite values (not a calibrated force).
    """
    P = frame_stamps.size
    notes: list[str] = []
    total = None
    if force is None or len(force) == 0:
        notes.append(f"no {hand} force messages: phase/contact/transition/force labels are -1")
        fidx, fok = np.zeros(P, np.int64), np.zeros(P, bool)
    else:
        order = np.argsort(force.stamps_ns, kind="stable")
        fst = force.stamps_ns[order]
        try:
            total = L.hand_force(force.values[order])
        except L.LabelError as exc:
            raise WindowsError(
                f"bag {bag}: force topic {force.topic} is not a calibrated force (newtons >= 0): {exc}"
            ) from None
        if resampled:
            total, fok = interpolate_track(fst, total, frame_stamps, ms_to_ns(cfg.pose_max_gap_ms))
            fidx = np.arange(P, dtype=np.int64)
            if P and not fok.all():
                notes.append(f"{int((~fok).sum())} of {P} resampled {hand} frames lie outside the force track (or "
                             f"in gaps > {cfg.pose_max_gap_ms:g} ms): windows holding them get -1 force labels")
        else:
            fidx, fok = match_stamps(fst, frame_stamps, ms_to_ns(cfg.force_match_ms))
            if P and not fok.all():
                notes.append(f"{int((~fok).sum())} of {P} {hand} frames have no force sample within "
                             f"{cfg.force_match_ms:g} ms: windows holding them get -1 force labels")
    if pose is None or len(pose) == 0:
        notes.append(f"no {hand} wrist poses: wrist labels are -1")
        poses, pok = np.zeros((P, 7)), np.zeros(P, bool)
    else:
        poses, pok = resample_poses(pose.stamps_ns, pose.values, pair_stamps, ms_to_ns(cfg.pose_max_gap_ms))
        if P and not pok.all():
            notes.append(f"{int((~pok).sum())} of {P} frames lie outside the {hand} wrist pose track (or in gaps "
                         f"> {cfg.pose_max_gap_ms:g} ms): windows holding them get wrist label -1")
    return HandLabelInputs(total, fidx, fok, poses, pok, notes)


def session_label_inputs(streams: GloveStreams, pairs: np.ndarray, cfg: WindowsConfig,
                         bag: Path, resampled: bool = False) -> dict[str, HandLabelInputs]:
    """Both hands' :class:`HandLabelInputs` of one session.

    Args:
        streams: the session's decoded topics (force / pose streams may be None).
        pairs: (P, 3) int64 ``[left_stamp, right_stamp, pair_stamp]`` of every pair, in pair-index
            order (:meth:`~biview_touch_ros.stream.pipeline.StreamPipeline.pair_stamps`).
        cfg: windows config.
        bag: the bag (for messages).
        resampled: the frames were resampled onto the model's grid (force is interpolated, not matched).

    Returns:
        ``{"left": ..., "right": ...}``.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 3)
    return {
        "left": hand_label_inputs(streams.left_force, streams.left_pose, pairs[:, 0], pairs[:, 2], cfg, "left", bag,
                                  resampled),
        "right": hand_label_inputs(streams.right_force, streams.right_pose, pairs[:, 1], pairs[:, 2], cfg, "right",
                                   bag, resampled),
    }


def window_labels(win_idx: np.ndarray, hands: dict[str, HandLabelInputs], cfg: WindowsConfig,
                  horizons: Sequence[int], lcfg: L.LabelConfig) -> dict[str, np.ndarray]:
    """Labels of M windows (the one implementation of the label rules on recorded sessions).

    A window gets a hand's phase / contact / force label only when each of its T frames has a
    matched force sample, a transition label per horizon when its last frame has one (the future
    force track decides), and a wrist label when both wrists resample at all T pair stamps;
    otherwise -1.

    Args:
        win_idx: (M, T) int64 pair index of each window's frames (:attr:`WindowJob.pair_index` rows).
        hands: ``"left"`` / ``"right"`` -> :class:`HandLabelInputs` (:func:`session_label_inputs`).
        cfg: windows config (``rate_hz`` for the wrist motion).
        horizons: (H,) transition horizons in frames (:func:`~biview_touch_ros.data.labels.horizon_frames`).
        lcfg: label rules.

    Returns:
        name -> array, names as :data:`~biview_touch_ros.data.cache_format.LABEL_ARRAYS`: ``phase_*``,
        ``contact_*``, ``wrist`` (M,) int8, ``transition_*`` (M, H) int8, ``force_*`` (M,) float32
        newtons; -1 where unknown.
    """
    M = win_idx.shape[0]
    out: dict[str, np.ndarray] = {}
    for hand, h in hands.items():
        phase = np.full(M, MISSING, np.int8)
        contact = np.full(M, MISSING, np.int8)
        force = np.full(M, float(MISSING), np.float32)
        trans = np.full((M, len(horizons)), MISSING, np.int8)
        if h.total_force is not None and M:
            ok = h.force_ok[win_idx].all(axis=1)
            for m in np.flatnonzero(ok):
                fw = h.total_force[h.force_idx[win_idx[m]]]
                phase[m] = L.window_phase(fw, config=lcfg)
                contact[m] = int(L.window_contact(fw, config=lcfg))
                force[m] = L.force_target(fw, config=lcfg)
            end_ok = h.force_ok[win_idx[:, -1]]
            if end_ok.any():
                ends = h.force_idx[win_idx[end_ok, -1]]
                trans[end_ok] = L.future_transitions(h.total_force, ends, horizons, config=lcfg)
        out[f"phase_{hand}"], out[f"contact_{hand}"] = phase, contact
        out[f"force_{hand}"], out[f"transition_{hand}"] = force, trans
    wrist = np.full(M, MISSING, np.int8)
    if M:
        lh, rh = hands["left"], hands["right"]
        ok = (lh.pose_ok[win_idx] & rh.pose_ok[win_idx]).all(axis=1)
        for m in np.flatnonzero(ok):
            wrist[m] = L.wrist_motion(lh.poses[win_idx[m]], rh.poses[win_idx[m]], cfg.rate_hz, config=lcfg)
    out["wrist"] = wrist
    return out


def stack_hands(labels: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-hand label arrays (:func:`window_labels` names: ``phase_left`` ...) stacked on a hand axis (0 = left).

    The label shapes of :func:`biview_touch_ros.train.scoring.score`: ``phase`` (M, 2) int64,
    ``contact`` (M, 2) int64, ``transition`` (M, 2, H) int64, ``wrist`` (M,) int64, ``force`` (M, 2)
    float32 newtons; -1 = missing.
    """
    def pair(name: str) -> np.ndarray:
        return np.stack([np.asarray(labels[f"{name}_left"]), np.asarray(labels[f"{name}_right"])], axis=1)

    return {
        "phase": pair("phase").astype(np.int64),
        "contact": pair("contact").astype(np.int64),
        "transition": pair("transition").astype(np.int64),
        "wrist": np.asarray(labels["wrist"], dtype=np.int64),
        "force": pair("force").astype(np.float32),
    }
