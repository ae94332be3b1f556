"""Corpus statistics (``corpus_stats.json``): how much touch couples the hands, per task.

Computed from what was written: the taxel *readings* (what a model sees) reduced to region sums
per frame, the wrist *poses*, and, only to tell holding from empty hands, the ground-truth
*force* topic. :func:`signals_from_recording` takes an in-memory
:class:`~.session.SessionRecording` (the arrays that go into the bag) and
:func:`read_session_signals` reads a written bag; both give the same :class:`SessionSignals`.

Per session, both hands are interpolated onto one glove-rate grid over the time both gloves
record; each region signal is the region sum of the readings minus its per-session
``baseline_quantile`` (dead / stuck taxels and offsets drop out), smoothed by a ``smooth_s``
moving average. Roles (active / support) replace sides. Per task:

- ``xcorr``: the Pearson correlation of the first differences of the two hands' total signals
  (sum over regions, z-scored per session, pooled), support at ``t + lag`` against active at
  ``t``, at the lag of largest magnitude within ``+-xcorr_max_lag_s`` (positive lag: the support
  hand follows).
- ``completion``: masked-region completion by ridge regression (closed form, numpy). For every
  target (role, region), predict the target region's signal from (own) the same hand's other
  regions, or (own+other) those plus every region of the other hand, each feature at the lags
  ``ridge_lag_s`` in steps of ``ridge_lag_step_s`` (both feature sets get the same lags).
  Features are standardized on the fit half; penalty ``ridge_alpha`` per standardized feature
  (minimizing mean squared error + alpha |w|^2). Sessions of each (task, active side) group are
  alternately put in the fit and the score half (index order, groups one after the other); every
  ``frame_step``-th frame is a sample. R^2 is scored on the score half (1 - SSE / SST around the
  score half's mean); targets whose score-half std is below ``min_target_std`` are skipped. Two
  maskings: ``all`` masks one region at a time (every region of both roles, averaged);
  ``targets`` (coupled tasks only) masks the regions the task's coupling matrices load into that
  role *together* (like a functional group: the own hand keeps only its other regions) and
  averages over them. ``gain`` = R^2(own+other) - R^2(own).
- ``wrist_trace``: from the poses, the held-object load per unit mass the wrist motion implies,
  ``s = a . n + g (n_z - n0_z)`` (acceleration by double differentiation of the position, smoothed
  twice by ``smooth_s``; grasp normal ``n`` rotated with the wrist from the home pose), against
  the hand's total signal; both detrended by a ``highpass_s`` moving average. Pearson
  correlation pooled over frames where the hand holds (force topic total > ``contact_n``) and
  over frames where it is empty (force total == 0), counting a frame only if its whole detrend
  window is holding / empty.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import thaw
from biview_touch_ros.data.corpus.config import CorpusSettings, corpus_layout
from biview_touch_ros.data.corpus.motion import quat_from_rpy, quat_mul, to_tracker

SIDES = ("left", "right")
ROLES = ("active", "support")
STATS_FILE = "corpus_stats.json"
DIRECTION_INTO = {"support": "support<-active", "active": "active<-support"}


@dataclass
class HandSignals:
    """One hand of one session: glove stamps (N,) ns, region sums of the readings (N, K), force
    totals (N,) N, tracker stamps (M,) ns and poses (M, 7)."""

    stamp_ns: np.ndarray
    region: np.ndarray
    force_total: np.ndarray
    pose_stamp_ns: np.ndarray
    poses: np.ndarray


@dataclass
class SessionSignals:
    """What the statistics need of one session (``hands`` keyed by side)."""

    session_id: str
    index: int
    task: str
    active: str
    hands: dict[str, HandSignals]

    def side(self, role: str) -> str:
        """Side playing ``role``."""
        other = "right" if self.active == "left" else "left"
        return self.active if role == "active" else other


def _region_matrix(layout: HandLayout) -> np.ndarray:
    onehot = np.zeros((layout.num_taxels, layout.num_regions), dtype=np.float64)
    onehot[np.arange(layout.num_taxels), layout.region_of_taxel] = 1.0
    return onehot


def signals_from_recording(rec: Any, layout: HandLayout) -> SessionSignals:
    """:class:`SessionSignals` of an in-memory :class:`~.session.SessionRecording`."""
    onehot = _region_matrix(layout)
    hands = {}
    for side in SIDES:
        g, w = rec.glove[side], rec.wrist[side]
        hands[side] = HandSignals(stamp_ns=g.stamp_ns, region=g.taxels.astype(np.float64) @ onehot,
                                  force_total=g.force.astype(np.float64).sum(axis=1),
                                  pose_stamp_ns=w.stamp_ns, poses=w.poses)
    p = rec.plan
    return SessionSignals(session_id=p.session_id, index=p.index, task=p.task.name, active=p.active, hands=hands)


def read_session_signals(bag: str | Path, meta: dict[str, Any], layout: HandLayout) -> SessionSignals:
    """:class:`SessionSignals` read back from a written bag (``meta``: its session metadata)."""
    from rosbags.rosbag2 import Reader

    C = layout.num_taxels
    topics = meta["topics"]
    want = {topics[s][k]: (s, k) for s in SIDES for k in ("taxels", "force", "pose")}
    raw: dict[tuple[str, str], list[bytes]] = {v: [] for v in want.values()}
    with Reader(Path(bag)) as r:
        conns = [c for c in r.connections if c.topic in want]
        for conn, _ts, data in r.messages(connections=conns):
            raw[want[conn.topic]].append(bytes(data))

    def stamps(msgs: list[bytes]) -> np.ndarray:
        buf = np.frombuffer(b"".join(m[4:12] for m in msgs), dtype=np.dtype([("s", "<i4"), ("n", "<u4")]))
        return buf["s"].astype(np.int64) * 1_000_000_000 + buf["n"].astype(np.int64)

    def payload(msgs: list[bytes], n: int, itemsize: int, dtype: str) -> np.ndarray:
        return np.stack([np.frombuffer(m, dtype, n, len(m) - itemsize * n) for m in msgs])

    onehot = _region_matrix(layout)
    hands = {}
    for side in SIDES:
        tax, frc, pose = raw[(side, "taxels")], raw[(side, "force")], raw[(side, "pose")]
        hands[side] = HandSignals(
            stamp_ns=stamps(tax), region=payload(tax, C, 4, "<f4").astype(np.float64) @ onehot,
            force_total=payload(frc, C, 4, "<f4").astype(np.float64).sum(axis=1),
            pose_stamp_ns=stamps(pose), poses=payload(pose, 7, 8, "<f8"))
    return SessionSignals(session_id=meta["session_id"], index=meta["session_index"], task=meta["task"],
                          active=meta["roles"]["active"], hands=hands)


def load_corpus_signals(out_dir: str | Path) -> tuple[dict[str, Any], list[SessionSignals]]:
    """The manifest (the parsed ``corpus.json``) and every session's signals of a written corpus directory."""
    out = Path(out_dir)
    man = json.loads((out / "corpus.json").read_text())
    layout = layout_of(man)
    return man, [read_session_signals(out / s["bag"], s, layout) for s in man["sessions"]]


def written_config(man: dict[str, Any], source: str = "corpus.json") -> CorpusSettings:
    """The validated corpus config a corpus was written with (its manifest's ``config``)."""
    return CorpusSettings.from_dict(man["config"], f"{source}: config")


def layout_of(man: dict[str, Any]) -> HandLayout:
    """The hand layout a written corpus (its parsed manifest) was generated with."""
    return corpus_layout(written_config(man).corpus.layout)


# ---------------------------------------------------------------------------------- signal prep
def _movavg(x: np.ndarray, n: int) -> np.ndarray:
    """Centered moving average over ``n`` frames along axis 0 (edges: shrinking window)."""
    if n <= 1:
        return x
    x2 = x if x.ndim == 2 else x[:, None]
    c = np.cumsum(np.vstack([np.zeros((1, x2.shape[1])), x2]), axis=0)
    i = np.arange(len(x2))
    lo = np.clip(i - n // 2, 0, len(x2))
    hi = np.clip(i - n // 2 + n, 0, len(x2))
    out = (c[hi] - c[lo]) / (hi - lo)[:, None]
    return out if x.ndim == 2 else out[:, 0]


@dataclass
class PreparedSession:
    """One session on its common grid, by role: region signals (T, K), force totals (T,), wrist s (T,)."""

    task: str
    active: str
    index: int
    region: dict[str, np.ndarray]
    force: dict[str, np.ndarray]
    wrist_s: dict[str, np.ndarray]


def _wrist_signal(h: HandSignals, grid: np.ndarray, side: str, rate: float, smooth: int, home_rpy: np.ndarray,
                  normal_home: np.ndarray, gravity: float) -> np.ndarray:
    """Per-unit-mass held-object load implied by the wrist poses on ``grid`` (module docstring)."""
    ts = (h.pose_stamp_ns - grid[0]) / 1e9
    tg = (grid - grid[0]) / 1e9
    pos = np.stack([np.interp(tg, ts, h.poses[:, k]) for k in range(3)], axis=1)
    q = np.stack([np.interp(tg, ts, h.poses[:, k]) for k in range(3, 7)], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = _movavg(_movavg(pos, smooth), smooth)
    acc = np.gradient(np.gradient(pos, axis=0), axis=0) * rate * rate
    qh = quat_from_rpy(home_rpy)
    q_rel = quat_mul(q, np.array([-qh[0], -qh[1], -qh[2], qh[3]])[None, :])
    n0 = to_tracker(side, normal_home, rotation=False)
    x, y, z, w = q_rel.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)  # (T, 3, 3)
    n = _movavg(R @ n0, smooth)
    return (acc * n).sum(axis=1) + gravity * (n[:, 2] - n0[2])


def prepare_session(sig: SessionSignals, sc: Any, rate: float, home: Any, normal_home: np.ndarray,
                    gravity: float) -> PreparedSession | None:
    """``sc``: the config's ``stats`` section; ``home``: ``tracker.home`` (``home.left.rpy_rad``)."""
    h = sig.hands
    t0 = max(h[s].stamp_ns[0] for s in SIDES)
    t1 = min(h[s].stamp_ns[-1] for s in SIDES)
    step = int(round(1e9 / rate))
    if t1 - t0 < 4 * step:
        return None
    grid = np.arange(t0, t1, step, dtype=np.int64)
    smooth = max(1, int(round(sc.smooth_s * rate)))
    region, force, wrist = {}, {}, {}
    for role in ROLES:
        side = sig.side(role)
        hs = h[side]
        ts = (hs.stamp_ns - t0) / 1e9
        tg = (grid - t0) / 1e9
        r = np.stack([np.interp(tg, ts, hs.region[:, k]) for k in range(hs.region.shape[1])], axis=1)
        r = r - np.quantile(r, sc.baseline_quantile, axis=0)[None, :]
        region[role] = _movavg(r, smooth)
        force[role] = np.interp(tg, ts, hs.force_total)
        wrist[role] = _wrist_signal(hs, grid, side, rate, smooth, np.asarray(getattr(home, side).rpy_rad), normal_home,
                                    gravity)
    return PreparedSession(task=sig.task, active=sig.active, index=sig.index, region=region, force=force, wrist_s=wrist)


def prepare_by_task(signals: list[SessionSignals], cfg: CorpusSettings) -> dict[str, list[PreparedSession]]:
    """Every session long enough to score on its common grid (:func:`prepare_session`), grouped by task."""
    sc, rate, wl = cfg.stats, float(cfg.glove.rate_hz), cfg.wrist_load
    normal_home = np.asarray(wl.normal, dtype=np.float64)
    prepared: dict[str, list[PreparedSession]] = {}
    for sig in signals:
        p = prepare_session(sig, sc, rate, cfg.tracker.home, normal_home, wl.gravity_m_s2)
        if p is not None:
            prepared.setdefault(sig.task, []).append(p)
    return prepared


# ---------------------------------------------------------------------------------- statistics
def _xcorr(sessions: list[PreparedSession], max_lag: int) -> tuple[float, int]:
    """Best-|r| pooled correlation of d(active total)(t) vs d(support total)(t + lag); (r, lag frames)."""
    pairs = []
    for p in sessions:
        a = np.diff(p.region["active"].sum(axis=1))
        s = np.diff(p.region["support"].sum(axis=1))
        if len(a) > 2 * max_lag + 2 and a.std() > 0 and s.std() > 0:
            pairs.append(((a - a.mean()) / a.std(), (s - s.mean()) / s.std()))
    if not pairs:
        return float("nan"), 0
    best, best_lag = 0.0, 0
    for lag in range(-max_lag, max_lag + 1):
        num = den_a = den_s = 0.0
        for a, s in pairs:
            x, y = (a[: len(a) - lag], s[lag:]) if lag >= 0 else (a[-lag:], s[: len(s) + lag])
            num += float(x @ y)
            den_a += float(x @ x)
            den_s += float(y @ y)
        r = num / math.sqrt(den_a * den_s) if den_a > 0 and den_s > 0 else 0.0
        if abs(r) > abs(best):
            best, best_lag = r, lag
    return best, best_lag


def _lagged(x: np.ndarray, lags: list[int], rows: np.ndarray) -> np.ndarray:
    """(len(rows), K * len(lags)) features x[row - lag] (lag > 0: the past), lag-major."""
    return np.concatenate([x[rows - lag] for lag in lags], axis=1)


def ridge_lags(sc: Any, rate: float) -> list[int]:
    """Feature lags in frames: ``ridge_lag_s`` in steps of ``ridge_lag_step_s`` (0 included by config)."""
    lo, hi = sc.ridge_lag_s
    st = sc.ridge_lag_step_s
    return sorted({int(round(k * st * rate)) for k in range(math.ceil(lo / st - 1e-9), math.floor(hi / st + 1e-9) + 1)})


def session_halves(sessions: list[PreparedSession]) -> dict[str, list[PreparedSession]]:
    """Fit / score halves: sessions of each (task, active side) group alternately, groups one after the other."""
    groups: dict[str, list[PreparedSession]] = {}
    for p in sorted(sessions, key=lambda q: q.index):
        groups.setdefault(p.active, []).append(p)
    ordered = [p for key in sorted(groups) for p in groups[key]]
    return {"fit": ordered[0::2], "score": ordered[1::2]}


@dataclass
class RoleDesign:
    """Lagged ridge features of one target role: raw ``x_fit`` / ``x_score`` (n, 2 L K) [own lags; other
    lags], their fit-standardized ``z_fit`` / ``z_score`` and the fit Gram matrix ``gram`` (2 L K, 2 L K)."""

    x_fit: np.ndarray
    x_score: np.ndarray
    z_fit: np.ndarray
    z_score: np.ndarray
    gram: np.ndarray


def role_design(halves: dict[str, list[PreparedSession]], role: str, lags: list[int],
                frame_step: int) -> RoleDesign | None:
    """Own-hand then other-hand region signals at ``lags``, every ``frame_step``-th frame; None if a half is empty."""
    other = "support" if role == "active" else "active"
    m = max(abs(v) for v in lags)
    mats = {}
    for half, ps in halves.items():
        blocks = []
        for p in ps:
            rows = np.arange(m, len(p.region[role]) - m, frame_step)
            if len(rows):
                blocks.append(np.concatenate([_lagged(p.region[role], lags, rows),
                                              _lagged(p.region[other], lags, rows)], axis=1))
        if not blocks:
            return None
        mats[half] = np.concatenate(blocks)
    xf, xs = mats["fit"], mats["score"]
    mu, sd = xf.mean(axis=0), xf.std(axis=0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    zf, zs = (xf - mu) / sd, (xs - mu) / sd
    return RoleDesign(xf, xs, zf, zs, zf.T @ zf / len(zf))


def ridge_r2(d: RoleDesign, cols: np.ndarray, y_fit: np.ndarray, y_score: np.ndarray, alpha: float) -> float:
    """Score-half R^2 of a ridge fit of ``y_fit`` on the standardized feature columns ``cols``."""
    A = d.gram[np.ix_(cols, cols)] + alpha * np.eye(len(cols))
    w = np.linalg.solve(A, d.z_fit[:, cols].T @ (y_fit - y_fit.mean()) / len(d.z_fit))
    pred = y_fit.mean() + d.z_score[:, cols] @ w
    return 1.0 - float(((y_score - pred) ** 2).sum() / ((y_score - y_score.mean()) ** 2).sum())


def _completion(sessions: list[PreparedSession], sc: Any, rate: float, targets: dict[str, set[int]],
                K: int) -> dict[str, Any]:
    """Ridge masked-region completion R^2, own vs own+other (module docstring)."""
    lags = ridge_lags(sc, rate)
    halves = session_halves(sessions)
    if not halves["fit"] or not halves["score"]:
        return {"scored_targets": 0}
    L = len(lags)
    per: list[dict[str, Any]] = []
    for role in ROLES:
        d = role_design(halves, role, lags, sc.frame_step)
        if d is None:
            return {"scored_targets": 0}
        Xf, Xs = d.x_fit, d.x_score
        own_cols = np.arange(L * K).reshape(L, K)  # [lag, region]
        other_cols = L * K + np.arange(L * K)
        y_col = own_cols[lags.index(0)]  # the lag-0 own columns are the targets (0 is a lag, see config)
        tset = sorted(targets.get(role, set()))
        for mask_name, regions in [("single", [k]) for k in range(K)] + [("group", tset)] * bool(tset):
            for k in (regions if mask_name == "group" else regions[:1]):
                yk, ys = Xf[:, y_col[k]], Xs[:, y_col[k]]
                if ys.std() < sc.min_target_std:
                    continue
                own = own_cols[:, [j for j in range(K) if j not in regions]].ravel()  # masked at every lag
                r2 = {name: ridge_r2(d, cols, yk, ys, sc.ridge_alpha)
                      for name, cols in (("own", own), ("own_other", np.concatenate([own, other_cols])))}
                per.append({"role": role, "region": k, "mask": mask_name, **r2})
    out: dict[str, Any] = {"scored_targets": len(per), "fit_sessions": len(halves["fit"]),
                           "score_sessions": len(halves["score"])}
    for key, sel in (("all", [q for q in per if q["mask"] == "single"]),
                     ("targets", [q for q in per if q["mask"] == "group"])):
        if sel:
            own = float(np.mean([q["own"] for q in sel]))
            both = float(np.mean([q["own_other"] for q in sel]))
            out[key] = {"r2_own": round(own, 4), "r2_own_other": round(both, 4), "gain": round(both - own, 4),
                        "n": len(sel)}
        else:
            out[key] = None
    out["per_target"] = [{**q, "own": round(q["own"], 4), "own_other": round(q["own_other"], 4)} for q in per]
    return out


def _wrist_trace(sessions: list[PreparedSession], sc: Any, rate: float) -> dict[str, Any]:
    """Correlation of the detrended hand signal with the pose-implied held load, holding vs empty."""
    hp = max(2, int(round(sc.highpass_s * rate)))
    # a frame counts only if its whole detrend window (and smoothing) is holding / empty, so that the
    # detrend filter does not smear grasp onsets into empty frames
    span = hp + 2 * max(1, int(round(sc.smooth_s * rate)))
    acc: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"holding": [], "empty": []}
    for p in sessions:
        for role in ROLES:
            x = p.region[role].sum(axis=1)
            x = x - _movavg(x, hp)
            s = p.wrist_s[role] - _movavg(p.wrist_s[role], hp)
            f = p.force[role]
            for key, inside in (("holding", f > sc.contact_n), ("empty", f == 0)):
                mask = _movavg(inside.astype(np.float64), span) > 1.0 - 1e-9
                if mask.any():
                    acc[key].append((x[mask], s[mask]))
    out: dict[str, Any] = {}
    for key, pairs in acc.items():
        if not pairs:
            out[key] = {"corr": None, "frames": 0}
            continue
        x = np.concatenate([a for a, _ in pairs])
        s = np.concatenate([b for _, b in pairs])
        ok = x.std() > 0 and s.std() > 0 and len(x) > 2
        out[key] = {"corr": round(float(np.corrcoef(x, s)[0, 1]), 4) if ok else None, "frames": int(len(x))}
    return out


def corpus_stats(signals: list[SessionSignals], tasks: dict[str, Any], cfg: CorpusSettings, num_regions: int
                 ) -> dict[str, Any]:
    """Per-task statistics (module docstring) of sessions' signals.

    Args:
        signals: the sessions (any subset of a corpus).
        tasks: ``corpus.json``'s ``tasks`` (coupling matrices as lists, ``coupled``, ``family``).
        cfg: the validated corpus config (``stats``, ``glove.rate_hz``, ``tracker.home``, ``wrist_load``);
            of a written corpus: :func:`written_config`.
        num_regions: K.
    """
    sc = cfg.stats
    rate = float(cfg.glove.rate_hz)
    per_task: dict[str, Any] = {}
    for name, ps in prepare_by_task(signals, cfg).items():
        info = tasks.get(name, {})
        targets = {role: set(np.flatnonzero(np.asarray(info["coupling"][DIRECTION_INTO[role]]).any(axis=1)).tolist())
                   for role in ROLES} if "coupling" in info else {}
        r, lag = _xcorr(ps, int(round(sc.xcorr_max_lag_s * rate)))
        per_task[name] = {
            "coupled": bool(info.get("coupled", False)),
            "family": info.get("family"),
            "sessions": len(ps),
            "xcorr": {"r": None if math.isnan(r) else round(r, 4), "lag_s": round(lag / rate, 4)},
            "completion": _completion(ps, sc, rate, targets, num_regions),
            "wrist_trace": _wrist_trace(ps, sc, rate),
        }
    return {
        "format": "biview_touch_corpus_stats",
        "measured": {
            "signal": "taxel readings (sensor_msgs/Image 32FC1 as written), region sums per frame, minus the "
                      "per-session baseline_quantile, smoothed by a smooth_s moving average, on a common "
                      "glove-rate grid per session; roles replace sides",
            "holding_mask": "force topic: hand total force > contact_n (holding) or == 0 (empty)",
            "xcorr": "Pearson r of first differences of the two hands' total signals (z-scored per session, "
                     "pooled), support at t + lag vs active at t, best |r| within +-xcorr_max_lag_s",
            "completion": "ridge regression (closed form, standardized features, penalty ridge_alpha per feature "
                          "on mean squared error) of a masked target region from own hand's other regions vs "
                          "those + all other-hand regions, each at lags ridge_lag_s by ridge_lag_step_s; fit on "
                          "alternate sessions of each (task, active side) group, R^2 on the others (around their "
                          "mean); 'all' = every scored (role, region), 'targets' = regions loaded by the "
                          "task's coupling matrices; gain = R^2(own+other) - R^2(own)",
            "wrist_trace": "Pearson r of the hand's total signal vs s = a.n + g (n_z - n0_z) from the wrist poses "
                           "(a: double-differentiated smoothed position; n: grasp normal rotated from home), both "
                           "detrended by a highpass_s moving average, pooled over holding / empty frames",
            "settings": thaw(sc),
        },
        "tasks": per_task,
    }


def summary_lines(stats: dict[str, Any]) -> list[str]:
    """One line per task: coupled, xcorr r @ lag, R^2 own -> own+other (gain), wrist-trace r holding / empty."""
    def f(v: Any, fmt: str = "+.3f") -> str:
        return "  n/a" if v is None else format(v, fmt)

    lines = []
    for name, t in stats["tasks"].items():
        c = t["completion"]
        al, tg = c.get("all"), c.get("targets")
        wt = t["wrist_trace"]
        lines.append(
            f"{name:18s} coupled={'y' if t['coupled'] else 'n'} xcorr={f(t['xcorr']['r'])}@{t['xcorr']['lag_s']:+.2f}s"
            f" R2 all {f(al and al['r2_own'], '.3f')}->{f(al and al['r2_own_other'], '.3f')}"
            f" (gain {f(al and al['gain'])})"
            f" targets {f(tg and tg['r2_own'], '.3f')}->{f(tg and tg['r2_own_other'], '.3f')}"
            f" (gain {f(tg and tg['gain'])})"
            f" wrist r hold={f(wt['holding']['corr'])} empty={f(wt['empty']['corr'])}")
    return lines


def write_stats(out_dir: str | Path, stats: dict[str, Any]) -> Path:
    """Write ``corpus_stats.json`` into ``out_dir`` (atomically); returns its path."""
    path = Path(out_dir) / STATS_FILE
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(json.dumps(stats, indent=1, sort_keys=True))
    tmp.replace(path)
    return path
