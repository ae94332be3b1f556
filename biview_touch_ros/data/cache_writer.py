"""Bags -> a memory-mappable window cache with labels: :func:`build_cache` (``biview-touch windows``).

Per bag (= one session):

1. :func:`~biview_touch_ros.data.bagio.read_glove_streams` decodes the taxel, force and wrist topics.
2. The frames run through :class:`~biview_touch_ros.stream.StreamPipeline`, the same frame ->
   pair -> window code as the live node and the replay, configured by the same
   :class:`~biview_touch_ros.stream_settings.StreamSettings` (``config/node.yaml``'s synchronizer
   slop / regression tolerance and restart gap; the cache's T and stride S), fed in its offline
   ``"epochs"`` order (:func:`~biview_touch_ros.stream.stream_recording`: each stream's clock
   restarts are epoch boundaries at which everything that can still pair is paired, with an
   unbounded synchronizer queue). Each window carries the indices of its pairs, exact across
   resets and gaps.
3. Labels (:func:`~biview_touch_ros.data.label_alignment.session_label_inputs`, then
   :func:`~biview_touch_ros.data.label_alignment.window_labels`) come from
   :mod:`biview_touch_ros.data.labels` on the calibrated force topic (matched to each taxel frame
   by stamp) and on the wrist poses resampled at the window's pair stamps. The replay computes its
   labels with the same two functions.

The files written (T frames, C taxels, H horizons, N windows): :mod:`biview_touch_ros.data.cache_format`.
Arrays are streamed to disk in chunks of ``write_chunk_windows`` windows (the .npy header is
written last, once N is known), so a corpus larger than RAM works; only one bag's frames are held
at a time. The cache is built in a temporary sibling directory and renamed into place at the end.
Same bags + config -> byte-identical arrays.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import DEFAULT_TOPICS, read_glove_streams
from biview_touch_ros.data.cache_format import (
    CACHE_FORMAT,
    CACHE_VERSION,
    HANDS,
    LABEL_ARRAYS,
    META_FILE,
    MISSING,
    SESSION_FIELDS,
    UNASSIGNED_SPLIT,
    UNKNOWN_FIELD,
    WindowsError,
    array_specs,
)
from biview_touch_ros.data.label_alignment import session_label_inputs, window_labels
from biview_touch_ros.data.windows_config import WindowsConfig
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.stream import StreamPipeline, WindowJob, stream_recording

__all__ = ["NpyStreamWriter", "build_cache", "find_bags", "format_label_stats", "measured_rate_hz", "session_fields",
           "session_pipeline"]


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


def _open_writers(tmp: Path, T: int, C: int, H: int) -> _Writers:
    return _Writers({k: NpyStreamWriter(tmp / f"{k}.npy", dt, shp) for k, (dt, shp) in array_specs(T, C, H).items()})


def session_pipeline(cfg: WindowsConfig, num_taxels: int, frames: int) -> StreamPipeline:
    """The :class:`~biview_touch_ros.stream.StreamPipeline` that windows one session.

    Args:
        cfg: windows config; its :attr:`~WindowsConfig.stream` (T, stride S, the node's synchronizer
            slop / regression tolerance and restart gap) configures the pipeline.
        num_taxels: C.
        frames: N_L + N_R frames of the session, used as the synchronizer's queue bound, i.e. no
            bound (offline the whole recording is at hand; the live bound only guards the node's memory).
    """
    return StreamPipeline.from_settings(cfg.stream, num_taxels, queue_size=max(1, int(frames)), keep_pairs=True)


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
        bag, t.left or DEFAULT_TOPICS["left"], t.right or DEFAULT_TOPICS["right"],
        left_force_topic=t.left_force, right_force_topic=t.right_force,
        left_pose_topic=t.left_pose, right_pose_topic=t.right_pose, num_taxels=layout.num_taxels,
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
    cfg = config or WindowsConfig.load()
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
            "config": cfg.meta_record(),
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
