"""Bags -> a memory-mappable window cache with labels (``biview-touch windows``), and its reader.

Per bag (= one session):

1. :func:`~biview_touch_ros.data.bagio.read_glove_streams` decodes the taxel, force and wrist topics.
2. The frames run through :class:`~biview_touch_ros.stream.StreamPipeline`, the same frame ->
   pair -> window code as the live node and the replay (synchronizer slop / regression tolerance,
   T, stride S and restart gap from the config), fed in its offline ``"epochs"`` order
   (:func:`~biview_touch_ros.stream.stream_recording`: each stream's clock restarts are epoch
   boundaries at which everything that can still pair is paired, with an unbounded synchronizer
   queue). Each window carries the indices of its pairs, exact across resets and gaps.
3. Labels (:func:`session_label_inputs`, then :func:`window_labels`) come from
   :mod:`biview_touch_ros.data.labels` on the calibrated force topic (matched to each taxel frame
   by stamp) and on the wrist poses resampled at the window's pair stamps (linear position,
   normalized-lerp rotation). Anything not measurable is -1, never invented. The replay computes
   its labels with the same two functions.

The cache directory (T frames, C taxels, H horizons, N windows in all):

=====================  ===========  ==========================================================
file                   dtype/shape  meaning
=====================  ===========  ==========================================================
left.npy, right.npy    f4 (N,T,C)   raw taxel windows, oldest frame first
end_stamp_ns.npy       i8 (N,)      stamp of each window's last paired frame (ns)
frame_end.npy          i8 (N,)      index of that frame among the session's paired frames
session.npy            i4 (N,)      row of ``meta.json`` ``sessions``
task.npy ...split.npy  i4 (N,)      rows of ``meta.json`` ``tables`` (task, participant, split)
phase_{left,right}     i1 (N,)      phase class (labels.PHASE_CLASSES) or -1
contact_{left,right}   i1 (N,)      contact 0/1 or -1
transition_{l,r}       i1 (N,H)     future contact transition per horizon: 0/1, -1 unknown
wrist.npy              i1 (N,)      wrist motion class (labels.WRIST_CLASSES) or -1
force_{left,right}     f4 (N,)      force target (N) or -1.0
meta.json                           config, layout fingerprint, sessions, label stats, sources
=====================  ===========  ==========================================================

Arrays are streamed to disk in chunks of ``write_chunk_windows`` windows (the .npy header is
written last, once N is known), so a corpus larger than RAM works; only one bag's frames are held
at a time. The cache is built in a temporary sibling directory and renamed into place at the end.
Same bags + config -> byte-identical arrays.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import DEFAULT_TOPICS, BagError, GloveStreams, TopicStream, read_glove_streams
from biview_touch_ros.data.budgets import BudgetError, ordered_budget, session_budget
from biview_touch_ros.layout import HandLayout, LayoutError
from biview_touch_ros.resources import config_path, load_settings
from biview_touch_ros.stream import StreamPipeline, WindowJob, stream_recording

CACHE_FORMAT = "biview_touch_window_cache"
CACHE_VERSION = 1
META_FILE = "meta.json"
MISSING = -1
HANDS = ("left", "right")
UNKNOWN_FIELD = "unknown"
UNASSIGNED_SPLIT = "unassigned"
SESSION_FIELDS = ("task", "participant", "split")


class WindowsError(ValueError):
    """Bad windows config, bag set or cache (the message says what, where and what was expected)."""


# ============================================================================= config


@dataclass(frozen=True)
class WindowsConfig:
    """Resolved ``config/windows.yaml`` (see the file for the meaning of each key)."""

    window: int
    stride: int
    rate_hz: float
    rate_tolerance: float
    topics: dict[str, str | None]
    slop_ms: float
    regression_tolerance_ms: float
    window_gap_ms: float
    force_match_ms: float
    pose_max_gap_ms: float
    budget_fractions: tuple[float, ...]
    budget_seed: int
    write_chunk_windows: int
    model_config: str
    source: str = "<dict>"

    def as_dict(self) -> dict[str, Any]:
        """JSON-able copy (stored in ``meta.json``)."""
        d = asdict(self)
        d["budget_fractions"] = list(self.budget_fractions)
        return d


_TOP_KEYS = {
    "model_config", "window", "stride", "rate_hz", "rate_tolerance", "topics", "sync", "window_gap_ms",
    "force_match_ms", "pose_max_gap_ms", "budgets", "write_chunk_windows",
}


def _num(doc: dict[str, Any], key: str, where: str, *, integer: bool = False, minimum: float = 0.0,
         strict: bool = True) -> Any:
    if key not in doc:
        raise WindowsError(f"{where}: missing key '{key}'")
    v = doc[key]
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or not math.isfinite(v) or (v <= minimum if strict else v < minimum):
        kind = "an integer" if integer else "a number"
        cmp = ">" if strict else ">="
        raise WindowsError(f"{where}: '{key}' must be {kind} {cmp} {minimum:g}, got {v!r}")
    return int(v) if integer else float(v)


def load_windows_config(path: str | os.PathLike | None = None, *, stride: int | None = None,
                        window: int | None = None, topics: dict[str, str | None] | None = None) -> WindowsConfig:
    """Load and validate a windows config (default: the shipped ``config/windows.yaml``).

    Args:
        path: explicit YAML path (``None``: shipped file).
        stride, window: overrides of S and T (e.g. from the CLI).
        topics: per-role topic overrides (``None`` values are ignored).

    Raises:
        WindowsError: unknown/missing keys or bad values, naming the key and the file.
    """
    p = config_path("windows.yaml", path)
    where = str(p)
    doc = load_settings(p, WindowsError)
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise WindowsError(f"{where}: unknown key(s) {unknown} (expected some of {sorted(_TOP_KEYS)})")
    model_cfg = str(doc.get("model_config") or "model_small.yaml")
    if window is None:
        window = doc.get("window")
    if window is None:
        from biview_touch_ros.model.config import ConfigError, ModelConfig

        mpath = Path(model_cfg) if Path(model_cfg).is_absolute() else config_path(model_cfg)
        try:  # the model config's own loader owns its `window`
            window = ModelConfig.load(mpath).window
        except ConfigError as exc:
            raise WindowsError(f"{where}: window is null and model config {mpath} gives none: {exc}") from None
    resolved = dict(doc, window=window)
    if stride is not None:
        resolved["stride"] = stride
    topic_doc = doc.get("topics") or {}
    if not isinstance(topic_doc, dict):
        raise WindowsError(f"{where}: 'topics' must be a mapping of role -> topic name")
    bad_roles = sorted(set(topic_doc) - set(DEFAULT_TOPICS))
    if bad_roles:
        raise WindowsError(f"{where}: topics: unknown role(s) {bad_roles} (expected {list(DEFAULT_TOPICS)})")
    tmap: dict[str, str | None] = {r: topic_doc.get(r, DEFAULT_TOPICS[r]) for r in DEFAULT_TOPICS}
    for r, t in (topics or {}).items():
        if t is not None:
            tmap[r] = t
    for r in ("left", "right"):
        if not tmap[r]:
            raise WindowsError(f"{where}: topics.{r} (the {r} glove taxel topic) is required")
    sync = doc.get("sync")
    if not isinstance(sync, dict):
        raise WindowsError(f"{where}: missing 'sync' mapping (slop_ms, regression_tolerance_ms)")
    budgets = doc.get("budgets")
    if not isinstance(budgets, dict) or not isinstance(budgets.get("fractions"), list) or not budgets["fractions"]:
        raise WindowsError(f"{where}: 'budgets' must map 'fractions' to a non-empty list and 'seed' to an int")
    fracs = []
    for f in budgets["fractions"]:
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
            raise WindowsError(f"{where}: budgets.fractions entries must lie in (0, 1], got {f!r}")
        fracs.append(float(f))
    cfg = WindowsConfig(
        window=_num(resolved, "window", where, integer=True, minimum=1, strict=False),
        stride=_num(resolved, "stride", where, integer=True, minimum=1, strict=False),
        rate_hz=_num(resolved, "rate_hz", where),
        rate_tolerance=_num(resolved, "rate_tolerance", where),
        topics=tmap,
        slop_ms=_num(sync, "slop_ms", f"{where}: sync", strict=False),
        regression_tolerance_ms=_num(sync, "regression_tolerance_ms", f"{where}: sync", strict=False),
        window_gap_ms=_num(resolved, "window_gap_ms", where),
        force_match_ms=_num(resolved, "force_match_ms", where, strict=False),
        pose_max_gap_ms=_num(resolved, "pose_max_gap_ms", where),
        budget_fractions=tuple(sorted(set(fracs))),
        budget_seed=_num(budgets, "seed", f"{where}: budgets", integer=True, strict=False),
        write_chunk_windows=_num(resolved, "write_chunk_windows", where, integer=True, minimum=1, strict=False),
        model_config=model_cfg,
        source=where,
    )
    gap_frames = cfg.window_gap_ms * cfg.rate_hz / 1000.0
    if gap_frames <= 1.0:
        raise WindowsError(
            f"{where}: window_gap_ms {cfg.window_gap_ms:g} is not longer than one frame at {cfg.rate_hz:g} Hz "
            "(every frame would restart the windows)"
        )
    return cfg


# ============================================================================= streaming .npy writer

_NPY_HEADER_BYTES = 256  # fixed, so the final shape can be written in place after streaming the data


class NpyStreamWriter:
    """Append rows to a ``.npy`` file without knowing the row count up front.

    The data is written after a fixed-size header placeholder; :meth:`close` writes the real
    version-1.0 header (shape ``(n,) + row_shape``), so the result opens with ``np.load`` /
    ``np.lib.format.open_memmap``.
    """

    def __init__(self, path: Path, dtype: np.dtype | type, row_shape: tuple[int, ...]) -> None:
        self.path = path
        self.dtype = np.dtype(dtype)
        self.row_shape = tuple(int(d) for d in row_shape)
        self.rows = 0
        self._f = path.open("wb")
        self._f.write(b"\x00" * _NPY_HEADER_BYTES)

    def append(self, block: np.ndarray) -> None:
        """Append (n, *row_shape) rows (cast to the writer's dtype)."""
        a = np.asarray(block)
        if a.shape[1:] != self.row_shape:
            raise ValueError(f"{self.path.name}: rows of shape {a.shape[1:]} appended, expected {self.row_shape}")
        self._f.write(np.ascontiguousarray(a, dtype=self.dtype).tobytes())
        self.rows += a.shape[0]

    def close(self) -> None:
        """Write the header for the final shape and close the file."""
        shape = (self.rows, *self.row_shape)
        descr = np.lib.format.dtype_to_descr(self.dtype)
        text = "{'descr': %r, 'fortran_order': False, 'shape': %r, }" % (descr, shape)  # noqa: UP031 - npy syntax
        room = _NPY_HEADER_BYTES - 10 - 1
        if len(text) > room:
            raise ValueError(f"{self.path.name}: npy header for shape {shape} exceeds {room} bytes")
        header = b"\x93NUMPY\x01\x00" + (room + 1).to_bytes(2, "little") + text.ljust(room).encode("latin1") + b"\n"
        self._f.seek(0)
        self._f.write(header)
        self._f.close()

    def abort(self) -> None:
        """Close without finishing the header (the file is then unusable and should be deleted)."""
        if not self._f.closed:
            self._f.close()


# ============================================================================= per-session helpers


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


RATE_SPAN_FRAMES = 8  # frame intervals averaged per rate sample (cancels stamp jitter)


def measured_rate_hz(stamps: np.ndarray) -> float | None:
    """Frame rate of a stamp sequence (Hz): median over ``(t[i + k] - t[i]) / k``, k = 8 intervals.

    Spans over gaps, drops or resets are a minority and fall out of the median; spans of k
    intervals average out per-frame stamp jitter. ``None`` for fewer than two stamps.
    """
    n = stamps.size
    if n < 2:
        return None
    k = min(RATE_SPAN_FRAMES, n - 1)
    spans = (stamps[k:] - stamps[:-k]) / k
    spans = spans[spans > 0]
    return 1e9 / float(np.median(spans)) if spans.size else None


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


def hand_label_inputs(force: TopicStream | None, pose: TopicStream | None, frame_stamps: np.ndarray,
                      pair_stamps: np.ndarray, cfg: WindowsConfig, hand: str, bag: Path) -> HandLabelInputs:
    """Match one hand's force samples and resample its wrist poses onto the session's pairs.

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
        fidx, fok = match_stamps(fst, frame_stamps, int(round(cfg.force_match_ms * 1e6)))
        if P and not fok.all():
            notes.append(f"{int((~fok).sum())} of {P} {hand} frames have no force sample within "
                         f"{cfg.force_match_ms:g} ms: windows holding them get -1 force labels")
    if pose is None or len(pose) == 0:
        notes.append(f"no {hand} wrist poses: wrist labels are -1")
        poses, pok = np.zeros((P, 7)), np.zeros(P, bool)
    else:
        poses, pok = resample_poses(pose.stamps_ns, pose.values, pair_stamps, int(round(cfg.pose_max_gap_ms * 1e6)))
        if P and not pok.all():
            notes.append(f"{int((~pok).sum())} of {P} frames lie outside the {hand} wrist pose track (or in gaps "
                         f"> {cfg.pose_max_gap_ms:g} ms): windows holding them get wrist label -1")
    return HandLabelInputs(total, fidx, fok, poses, pok, notes)


def session_label_inputs(streams: GloveStreams, pairs: np.ndarray, cfg: WindowsConfig,
                         bag: Path) -> dict[str, HandLabelInputs]:
    """Both hands' :class:`HandLabelInputs` of one session.

    Args:
        streams: the session's decoded topics (force / pose streams may be None).
        pairs: (P, 3) int64 ``[left_stamp, right_stamp, pair_stamp]`` of every pair, in pair-index
            order (:meth:`~biview_touch_ros.stream.StreamPipeline.pair_stamps`).
        cfg: windows config.
        bag: the bag (for messages).

    Returns:
        ``{"left": ..., "right": ...}``.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 3)
    return {
        "left": hand_label_inputs(streams.left_force, streams.left_pose, pairs[:, 0], pairs[:, 2], cfg, "left", bag),
        "right": hand_label_inputs(streams.right_force, streams.right_pose, pairs[:, 1], pairs[:, 2], cfg, "right",
                                   bag),
    }


def session_fields(session: dict[str, Any] | None, bag: Path) -> dict[str, Any]:
    """Session id / task / participant / split (+ roles, coupling) from a bag's session JSON.

    Absent fields are ``"unknown"`` (split ``"unassigned"``, so the session never enters a train
    budget); an absent session id is the bag's name.
    """
    s = session or {}
    sid = s.get("session_id")
    rec: dict[str, Any] = {
        "session_id": str(sid) if sid not in (None, "") else (bag.stem if bag.is_file() else bag.name),
        "task": str(s.get("task") or UNKNOWN_FIELD),
        "participant": str(s.get("participant") or UNKNOWN_FIELD),
        "split": str(s.get("split") or UNASSIGNED_SPLIT),
        "session_metadata": session is not None,
    }
    for key in ("roles", "coupling"):
        if key in s:
            rec[key] = s[key]
    return rec


# ============================================================================= building


@dataclass
class _Writers:
    arrays: dict[str, NpyStreamWriter]

    def close(self) -> None:
        for w in self.arrays.values():
            w.close()

    def abort(self) -> None:
        for w in self.arrays.values():
            w.abort()


LABEL_ARRAYS = ("phase_left", "phase_right", "contact_left", "contact_right", "transition_left",
                "transition_right", "wrist", "force_left", "force_right")
ID_ARRAYS = ("session", "task", "participant", "split")


def _open_writers(tmp: Path, T: int, C: int, H: int) -> _Writers:
    spec: dict[str, tuple[Any, tuple[int, ...]]] = {
        "left": (np.float32, (T, C)), "right": (np.float32, (T, C)),
        "end_stamp_ns": (np.int64, ()), "frame_end": (np.int64, ()),
        **{k: (np.int32, ()) for k in ID_ARRAYS},
        "phase_left": (np.int8, ()), "phase_right": (np.int8, ()),
        "contact_left": (np.int8, ()), "contact_right": (np.int8, ()),
        "transition_left": (np.int8, (H,)), "transition_right": (np.int8, (H,)),
        "wrist": (np.int8, ()), "force_left": (np.float32, ()), "force_right": (np.float32, ()),
    }
    return _Writers({k: NpyStreamWriter(tmp / f"{k}.npy", dt, shp) for k, (dt, shp) in spec.items()})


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
        name -> array, names as :data:`LABEL_ARRAYS`: ``phase_*``, ``contact_*``, ``wrist`` (M,) int8,
        ``transition_*`` (M, H) int8, ``force_*`` (M,) float32 newtons; -1 where unknown.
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


def session_pipeline(cfg: WindowsConfig, num_taxels: int, frames: int) -> StreamPipeline:
    """The :class:`~biview_touch_ros.stream.StreamPipeline` that windows one session.

    Args:
        cfg: windows config (T, stride S, ``sync.slop_ms``, ``sync.regression_tolerance_ms``, ``window_gap_ms``).
        num_taxels: C.
        frames: N_L + N_R frames of the session, used as the synchronizer's queue bound, i.e. no
            bound (offline the whole recording is at hand; the live bound only guards the node's memory).
    """
    return StreamPipeline(
        num_taxels, cfg.window, cfg.stride, slop_ns=int(round(cfg.slop_ms * 1e6)), queue_size=max(1, int(frames)),
        regression_tolerance_ns=int(round(cfg.regression_tolerance_ms * 1e6)),
        stale_gap_ns=int(round(cfg.window_gap_ms * 1e6)), keep_pairs=True,
    )


def _write_windows(jobs: Iterator[WindowJob], T: int, C: int, chunk: int, writers: _Writers) -> np.ndarray:
    """Stream the windows' (T, C) frames to disk, ``chunk`` windows per write; returns their (M, T) pair indices."""
    buf_l = np.empty((chunk, T, C), np.float32)
    buf_r = np.empty((chunk, T, C), np.float32)
    k = 0
    rows: list[np.ndarray] = []
    for job in jobs:
        buf_l[k] = job.left
        buf_r[k] = job.right
        rows.append(job.pair_index)
        k += 1
        if k == chunk:
            writers.arrays["left"].append(buf_l)
            writers.arrays["right"].append(buf_r)
            k = 0
    if k:
        writers.arrays["left"].append(buf_l[:k])
        writers.arrays["right"].append(buf_r[:k])
    return np.stack(rows) if rows else np.zeros((0, T), np.int64)


def _process_bag(bag: Path, cfg: WindowsConfig, layout: HandLayout, lcfg: L.LabelConfig,
                 horizons: tuple[int, ...], writers: _Writers, session_row: int,
                 tables: dict[str, list[str]], seen: dict[str, str]) -> dict[str, Any]:
    """Append one bag's windows and labels to the writers; returns its sessions-table record.

    ``tables`` (task / participant / split name lists) and ``seen`` (session id -> bag) are updated.
    """
    t = cfg.topics
    g = read_glove_streams(
        bag, t["left"] or DEFAULT_TOPICS["left"], t["right"] or DEFAULT_TOPICS["right"],
        left_force_topic=t["left_force"], right_force_topic=t["right_force"],
        left_pose_topic=t["left_pose"], right_pose_topic=t["right_pose"], num_taxels=layout.num_taxels,
    )
    rec = session_fields(g.info.session, bag)
    sid = rec["session_id"]
    if sid in seen:
        raise WindowsError(
            f"session id {sid!r} of bag {bag} was already used by bag {seen[sid]} (each bag must be one "
            "session with a unique biview_touch/session session_id)"
        )
    seen[sid] = str(bag)
    ids = {}
    for key in SESSION_FIELDS:
        if rec[key] not in tables[key]:
            tables[key].append(rec[key])
        ids[key] = tables[key].index(rec[key])
    pipe = session_pipeline(cfg, layout.num_taxels, len(g.left) + len(g.right))
    jobs = stream_recording(pipe, g.left.stamps_ns, g.left.values, g.right.stamps_ns, g.right.values, order="epochs")
    win_idx = _write_windows(jobs, cfg.window, layout.num_taxels, cfg.write_chunk_windows, writers)
    pairs = pipe.pair_stamps()
    pst = pairs[:, 2]
    P = int(pst.size)
    measured = measured_rate_hz(pst)
    if measured is not None and abs(measured / cfg.rate_hz - 1.0) > cfg.rate_tolerance:
        raise WindowsError(
            f"bag {bag}: paired frames arrive at {measured:.3f} Hz but the config expects rate_hz "
            f"{cfg.rate_hz:g} (tolerance {cfg.rate_tolerance:.0%}); horizons and wrist windows would be "
            f"wrong -- set rate_hz in {cfg.source} (or --config) to the glove's frame rate"
        )
    hands = session_label_inputs(g, pairs, cfg, bag)
    M = win_idx.shape[0]
    ends = win_idx[:, -1] if M else np.zeros(0, np.int64)
    writers.arrays["end_stamp_ns"].append(pst[ends])
    writers.arrays["frame_end"].append(ends)
    writers.arrays["session"].append(np.full(M, session_row, np.int32))
    for key in SESSION_FIELDS:
        writers.arrays[key].append(np.full(M, ids[key], np.int32))
    labels = window_labels(win_idx, hands, cfg, horizons, lcfg)
    for name in LABEL_ARRAYS:
        writers.arrays[name].append(labels[name])
    rec.update({
        "bag": str(bag.resolve()),
        "paired_frames": P,
        "windows": M,
        "measured_rate_hz": None if measured is None else round(measured, 4),
        "window_resets": pipe.window_restarts,
        "sync": pipe.sync.stats.as_dict(),
        "streams": g.stats(),
        "label_notes": hands["left"].notes + hands["right"].notes,
        "files": [{"path": str(f.resolve()), "size": f.stat().st_size, "mtime_ns": f.stat().st_mtime_ns}
                  for f in g.info.files],
    })
    return rec


def find_bags(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Expand the given paths into bags: a bag directory, a ``.mcap`` / ``.db3`` file, or a directory
    searched recursively for bag directories (sorted). Duplicates are dropped, order is kept.

    Raises:
        WindowsError: a path that does not exist, or a directory without any bag.
    """
    out: list[Path] = []
    for given in paths:
        p = Path(given)
        if not p.exists():
            raise WindowsError(f"bag path not found: {p} (expected a bag directory, a .mcap/.db3 file or a folder "
                               "of bag directories)")
        if p.is_file() or (p / "metadata.yaml").is_file():
            found = [p]
        else:
            found = sorted(m.parent for m in p.rglob("metadata.yaml"))
            if not found:
                loose = sorted(str(f) for f in p.rglob("*") if f.suffix in (".mcap", ".db3"))[:5]
                hint = f"; it holds storage files {loose}: pass them one by one" if loose else ""
                raise WindowsError(f"{p}: no bags found (no bag directory with a metadata.yaml in it or below){hint}")
        for f in found:
            if f.resolve() not in {o.resolve() for o in out}:
                out.append(f)
    if not out:
        raise WindowsError("no bags given")
    return out


def _label_stats(arrays: dict[str, np.ndarray], horizons_ms: Sequence[float]) -> dict[str, Any]:
    """Class balance, contact rate, transition prevalence and missing counts of a finished cache."""
    stats: dict[str, Any] = {"windows": int(arrays["wrist"].shape[0])}
    for hand in HANDS:
        ph = np.asarray(arrays[f"phase_{hand}"])
        known = ph >= 0
        counts = np.bincount(ph[known].astype(np.int64), minlength=len(L.PHASE_CLASSES))
        ct = np.asarray(arrays[f"contact_{hand}"])
        tr = np.asarray(arrays[f"transition_{hand}"])
        fo = np.asarray(arrays[f"force_{hand}"])
        stats[hand] = {
            "phase_counts": {n: int(c) for n, c in zip(L.PHASE_CLASSES, counts, strict=True)},
            "phase_missing": int((~known).sum()),
            "contact_rate": float(ct[ct >= 0].mean()) if (ct >= 0).any() else None,
            "contact_missing": int((ct < 0).sum()),
            "transition_prevalence": {
                f"{h:g}ms": (float(tr[tr[:, j] >= 0, j].mean()) if (tr[:, j] >= 0).any() else None)
                for j, h in enumerate(horizons_ms)
            },
            "transition_unknown": {f"{h:g}ms": int((tr[:, j] < 0).sum()) for j, h in enumerate(horizons_ms)},
            "force_target_mean_n": float(fo[fo >= 0].mean()) if (fo >= 0).any() else None,
        }
    wr = np.asarray(arrays["wrist"])
    wk = wr >= 0
    wc = np.bincount(wr[wk].astype(np.int64), minlength=len(L.WRIST_CLASSES))
    stats["wrist_counts"] = {n: int(c) for n, c in zip(L.WRIST_CLASSES, wc, strict=True)}
    stats["wrist_missing"] = int((~wk).sum())
    return stats


def format_label_stats(stats: dict[str, Any]) -> str:
    """Human-readable label statistics (what ``biview-touch windows`` prints at the end)."""
    n = stats["windows"]
    lines = [f"label statistics over {n} windows:"]

    def pct(c: float | None) -> str:
        return "n/a" if c is None else f"{100 * c:.1f}%"

    for hand in HANDS:
        s = stats[hand]
        known = n - s["phase_missing"]
        bal = ", ".join(f"{k} {pct(v / known) if known else 'n/a'}" for k, v in s["phase_counts"].items())
        lines.append(f"  {hand:5s} phase: {bal} (missing {s['phase_missing']})")
        lines.append(f"  {hand:5s} contact rate {pct(s['contact_rate'])} (missing {s['contact_missing']})")
        tr = ", ".join(f"{h} {pct(v)}" for h, v in s["transition_prevalence"].items())
        lines.append(f"  {hand:5s} transition prevalence: {tr}")
    wk = n - stats["wrist_missing"]
    wb = ", ".join(f"{k} {pct(v / wk) if wk else 'n/a'}" for k, v in stats["wrist_counts"].items())
    lines.append(f"  wrist motion: {wb} (missing {stats['wrist_missing']})")
    return "\n".join(lines)


def build_cache(bags: Sequence[str | os.PathLike], out: str | os.PathLike, config: WindowsConfig | None = None, *,
                layout: HandLayout | None = None, label_config: L.LabelConfig | None = None, overwrite: bool = False,
                log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Build a window cache from bags; returns its ``meta.json`` content.

    Args:
        bags: bag directories / files / folders of bags (see :func:`find_bags`); one session each.
        out: cache directory to create.
        config: windows config (default: the shipped ``config/windows.yaml``).
        layout: hand layout (default: shipped); fixes C and the fingerprint.
        label_config: label rules (default: shipped ``config/labels.yaml``).
        overwrite: replace an existing cache at ``out`` (never a directory that is not a cache).
        log: progress sink (e.g. ``print``); ``None`` is silent.

    Raises:
        WindowsError, BagError, LabelError: bad inputs, with what / where / expected.
    """
    cfg = config or load_windows_config()
    layout = layout or HandLayout.default()
    lcfg = label_config or L.default_config()
    say = log or (lambda _msg: None)
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise WindowsError(f"output {out} exists (pass --overwrite to replace a window cache)")
        if not (out / META_FILE).is_file():
            raise WindowsError(f"output {out} exists and is not a window cache (no {META_FILE}); refusing to replace")
    bag_paths = find_bags(bags)
    horizons = L.horizon_frames(lcfg.horizons_ms, cfg.rate_hz)
    T, C, H = cfg.window, layout.num_taxels, len(horizons)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    tables: dict[str, list[str]] = {k: [] for k in SESSION_FIELDS}
    sessions: list[dict[str, Any]] = []
    writers = _open_writers(tmp, T, C, H)
    try:
        seen: dict[str, str] = {}
        start = 0
        t0 = time.perf_counter()
        for row, bag in enumerate(bag_paths):
            rec = _process_bag(bag, cfg, layout, lcfg, horizons, writers, row, tables, seen)
            rec["window_start"], rec["window_stop"] = start, start + rec["windows"]
            start += rec["windows"]
            sessions.append(rec)
            notes = rec["label_notes"]
            say(f"[{row + 1}/{len(bag_paths)}] {bag}: session {rec['session_id']} ({rec['task']}, {rec['split']}): "
                f"{rec['paired_frames']} paired frames -> {rec['windows']} windows"
                + (f"; label notes: {'; '.join(notes)}" if notes else ""))
        writers.close()
        arrays = {k: np.load(tmp / f"{k}.npy", mmap_mode="r") for k in writers.arrays}
        meta = {
            "format": CACHE_FORMAT,
            "version": CACHE_VERSION,
            "num_windows": start,
            "window": T,
            "stride": cfg.stride,
            "rate_hz": cfg.rate_hz,
            "num_taxels": C,
            "horizons_ms": list(lcfg.horizons_ms),
            "horizons_frames": list(horizons),
            "layout": {"name": layout.name, "fingerprint": layout.fingerprint(), "num_regions": layout.num_regions},
            "phase_classes": list(L.PHASE_CLASSES),
            "wrist_classes": list(L.WRIST_CLASSES),
            "missing_value": MISSING,
            "arrays": {k: {"file": f"{k}.npy", "dtype": str(a.dtype), "shape": list(a.shape)}
                       for k, a in arrays.items()},
            "label_arrays": list(LABEL_ARRAYS),
            "tables": tables,
            "sessions": sessions,
            "label_stats": _label_stats(arrays, lcfg.horizons_ms),
            "config": cfg.as_dict(),
            "label_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(lcfg).items()},
            "sources": [{"bag": r["bag"], "files": r["files"]} for r in sessions],
        }
        del arrays
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
        say(f"wrote {start} windows from {len(bag_paths)} bag(s) to {out} in {time.perf_counter() - t0:.1f} s")
        return meta
    except BaseException:
        writers.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ============================================================================= reading


class WindowCache:
    """A finished window cache, memory-mapped read-only.

    Attributes:
        path: the cache directory.
        meta: the parsed ``meta.json``.
        left, right: (N, T, C) float32 memmaps.
        labels: name -> memmap (see :data:`LABEL_ARRAYS`).
        end_stamp_ns, frame_end: (N,) int64.
        session_of: (N,) int32 row into :attr:`sessions`.
        sessions: per-session records (session_id, task, participant, split, window_start, window_stop, ...).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        meta_path = self.path / META_FILE
        if not meta_path.is_file():
            raise WindowsError(f"{self.path} is not a window cache: no {META_FILE} (build one with "
                               "`biview-touch windows BAGS --out DIR`; an interrupted build leaves none)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise WindowsError(f"{meta_path} is not valid JSON ({exc})") from None
        if meta.get("format") != CACHE_FORMAT or meta.get("version") != CACHE_VERSION:
            raise WindowsError(f"{meta_path}: format {meta.get('format')!r} v{meta.get('version')!r}, expected "
                               f"{CACHE_FORMAT!r} v{CACHE_VERSION}")
        self.meta = meta
        self._arrays: dict[str, np.ndarray] = {}
        for name, spec in meta["arrays"].items():
            f = self.path / spec["file"]
            if not f.is_file():
                raise WindowsError(f"window cache {self.path}: array file {f.name} is missing")
            a = np.lib.format.open_memmap(f, mode="r")
            if list(a.shape) != spec["shape"] or str(a.dtype) != spec["dtype"]:
                raise WindowsError(f"window cache {self.path}: {f.name} is {a.dtype}{list(a.shape)}, meta.json says "
                                   f"{spec['dtype']}{spec['shape']} (the cache was modified)")
            self._arrays[name] = a
        self.left = self._arrays["left"]
        self.right = self._arrays["right"]
        self.end_stamp_ns = self._arrays["end_stamp_ns"]
        self.frame_end = self._arrays["frame_end"]
        self.session_of = self._arrays["session"]
        self.labels = {k: self._arrays[k] for k in meta["label_arrays"]}
        self.sessions: list[dict[str, Any]] = meta["sessions"]

    def __len__(self) -> int:
        return int(self.meta["num_windows"])

    @property
    def window(self) -> int:
        """T, frames per window."""
        return int(self.meta["window"])

    @property
    def layout_fingerprint(self) -> str:
        """Fingerprint of the hand layout the cache was built with."""
        return str(self.meta["layout"]["fingerprint"])

    def check_layout(self, layout: HandLayout) -> None:
        """Raise :class:`WindowsError` if ``layout`` is not the one the cache was built with."""
        if layout.fingerprint() != self.layout_fingerprint or layout.num_taxels != self.meta["num_taxels"]:
            raise WindowsError(
                f"window cache {self.path} was built for layout {self.meta['layout']['name']!r} "
                f"({self.layout_fingerprint}, C={self.meta['num_taxels']}), got {layout.name!r} "
                f"({layout.fingerprint()}, C={layout.num_taxels})"
            )

    def ids(self, key: str) -> np.ndarray:
        """(N,) int32 row into ``meta['tables'][key]`` for ``key`` in task / participant / split."""
        if key not in SESSION_FIELDS:
            raise KeyError(f"unknown id array {key!r} (expected one of {SESSION_FIELDS})")
        return self._arrays[key]

    def split_indices(self, split: str) -> np.ndarray:
        """(n,) int64 indices of the windows of sessions in ``split`` (e.g. ``"train"``), ascending."""
        table = self.meta["tables"]["split"]
        if split not in table:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.asarray(self._arrays["split"]) == table.index(split)).astype(np.int64)

    def session_indices(self, session_ids: Sequence[str] | set[str]) -> np.ndarray:
        """(n,) int64 indices of the windows of the given sessions, ascending."""
        wanted = set(session_ids)
        unknown = wanted - {s["session_id"] for s in self.sessions}
        if unknown:
            raise WindowsError(f"window cache {self.path}: unknown session id(s) {sorted(unknown)}")
        parts = [np.arange(s["window_start"], s["window_stop"], dtype=np.int64)
                 for s in self.sessions if s["session_id"] in wanted]
        return np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    def budget_seed(self, seed: int | None = None) -> int:
        """``seed``, or the cache's budget seed (``config/windows.yaml`` budgets.seed) when None."""
        return int(self.meta["config"]["budget_seed"]) if seed is None else int(seed)

    def budget_sessions(self, fraction: float, seed: int | None = None, draw: int = 0) -> set[str]:
        """Session ids of the ``fraction`` label budget of ``draw`` (train split, nested across fractions)."""
        try:
            return session_budget(self.sessions, [fraction], self.budget_seed(seed), draw=draw)[float(fraction)]
        except BudgetError as exc:
            raise WindowsError(f"window cache {self.path}: {exc}") from None

    def ordered_budget(self, fraction: float, seed: int | None = None, draw: int = 0) -> list[str]:
        """The ``fraction`` budget's session ids of ``draw`` in budget order (see ``data/budgets.py``)."""
        try:
            return ordered_budget(self.sessions, fraction, self.budget_seed(seed), draw=draw)
        except BudgetError as exc:
            raise WindowsError(f"window cache {self.path}: {exc}") from None

    def budget_indices(self, fraction: float, seed: int | None = None, draw: int = 0) -> np.ndarray:
        """(n,) int64 window indices of the train sessions in the ``fraction`` label budget of ``draw``."""
        return self.session_indices(self.budget_sessions(fraction, seed, draw))


# ============================================================================= CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``biview-touch windows`` arguments."""
    parser.add_argument("bags", nargs="+", metavar="BAG",
                        help="bag directories, .mcap / .db3 files, or folders of bag directories (one session each)")
    parser.add_argument("--out", required=True, help="cache directory to create")
    parser.add_argument("--config", default=None, help="windows config YAML (default: shipped config/windows.yaml)")
    parser.add_argument("--stride", type=int, default=None, help="frames between windows (default: from config)")
    parser.add_argument("--window", type=int, default=None, help="frames per window T (default: model config)")
    parser.add_argument("--layout", default=None, help="hand layout YAML (default: shipped config/hand_layout.yaml)")
    parser.add_argument("--labels-config", default=None, help="label rules YAML (default: config/labels.yaml)")
    for role in DEFAULT_TOPICS:
        parser.add_argument(f"--{role.replace('_', '-')}-topic", dest=f"topic_{role}", default=None,
                            help=f"{role.replace('_', ' ')} topic (default: from config)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing window cache at --out")
    parser.add_argument("--quiet", action="store_true", help="print only the final label statistics")


def main(args: argparse.Namespace) -> int:
    """Run ``biview-touch windows``; errors are printed as one clear line, exit code 1."""
    try:
        cfg = load_windows_config(
            args.config, stride=args.stride, window=args.window,
            topics={r: getattr(args, f"topic_{r}") for r in DEFAULT_TOPICS},
        )
        layout = HandLayout.from_file(config_path("hand_layout.yaml", args.layout))
        lcfg = L.LabelConfig.from_file(args.labels_config)
        meta = build_cache(args.bags, args.out, cfg, layout=layout, label_config=lcfg, overwrite=args.overwrite,
                           log=None if args.quiet else print)
    except (BagError, WindowsError, L.LabelError, LayoutError, OSError) as exc:
        print(f"biview-touch windows: error: {exc}", file=sys.stderr)
        return 1
    print(format_label_stats(meta["label_stats"]))
    return 0
