"""Bags -> a memory-mappable window cache with labels: :func:`build_cache` (``biview-touch windows``).

Per bag (= one session):

1. :func:`~biview_touch_ros.data.bagio.read_glove_streams` decodes the taxel, force and wrist topics.
2. The frames run through :class:`~biview_touch_ros.stream.pipeline.StreamPipeline`, the same frame ->
   pair -> window code as the live node and the replay, configured by the same
   :class:`~biview_touch_ros.stream.settings.StreamSettings` (``config/node.yaml``'s synchronizer
   slop / regression tolerance and restart gap; the cache's T and stride S), fed in its offline
   ``"epochs"`` order (:func:`~biview_touch_ros.stream.pipeline.stream_recording`: each stream's clock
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
at a time. Same bags + config -> byte-identical arrays.

Faults (skip-and-count; ``strict=True`` restores abort-on-first-error):

* a malformed frame is dropped and counted per topic and reason
  (:attr:`~biview_touch_ros.data.bagio.GloveStreams.drops`), the pipeline's own drops
  (``duplicate`` / ``bad_stamp``) per side; ``meta.json`` holds both (``frame_drops``,
  ``pipeline_drops``, per session and in all);
* a bag that fails as a whole (unreadable, wrong topics, every frame unusable, a duplicate session
  id, a rate mismatch) is rolled back out of the writers, listed in ``failed_bags`` with its
  reason, and the other bags are kept (:class:`WindowsError` only when no bag is left);
* the paired frame rate is checked with the one rate rule
  (:func:`~biview_touch_ros.stream.pipeline.rate_mismatch`, node.yaml's ``frame_rate_tolerance``) against
  ``rate_hz``: a mismatch fails the bag unless ``accept_rate`` (then it is recorded in ``rate_warnings``);
* ``salvage=True`` reads a truncated MCAP up to its intact part (``salvaged`` says what was lost).
* ``calibration`` converts a raw glove's integer taxel topics (the node's conversion,
  :mod:`biview_touch_ros.stream.glove_input`); a raw topic without one fails its bag (``CalibrationError``).

* frames no pair used (the synchronizer's ``unmatched`` / ``late`` / ... per side) are summed in
  ``unpaired_frames`` (per session: ``sync.dropped``); a glove topic's channel that is not read
  (another type, an MCAP channel ``metadata.yaml`` does not list) is a frame drop ``ignored_channel``.

Staging: the cache is built in the hidden sibling ``.<out name>.partial-<pid>`` (with an ``OWNER``
file naming the process) and put in place by :func:`~biview_touch_ros.data.cache_swap.publish`,
crash-safe at every file-system operation (an ``--overwrite`` swaps under a lock with two renames;
a kill between them leaves ``out`` missing and a complete sibling that readers read and the next
run moves back: ``swap_recovered``). Every later run for the same ``--out`` removes the staging
folders whose owner is no longer running (:func:`remove_stale_staging`, never a complete copy while
``out`` is not one) and reports them (``stale_staging_removed``).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from biview_touch_ros.data import labels as L
from biview_touch_ros.data.bagio import DEFAULT_TOPICS, BagError, GloveStreams, read_glove_streams

if TYPE_CHECKING:
    from biview_touch_ros.stream.glove_input import GloveCalibration
from biview_touch_ros.core.frame_faults import DropCounts
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.data.cache_format import (
    CACHE_FORMAT,
    CACHE_VERSION,
    HANDS,
    LABEL_ARRAYS,
    MISSING,
    OWNER_FILE,
    REPLACED_TAG,
    SESSION_FIELDS,
    STAGING_TAG,
    UNASSIGNED_SPLIT,
    UNKNOWN_FIELD,
    WindowsError,
    array_specs,
    staging_dir,
)
from biview_touch_ros.data.cache_swap import (
    check_out,
    owner_alive,
    publish,
    recover,
    remove_stale_staging,
    start_staging,
    swap_lock,
)
from biview_touch_ros.data.label_alignment import session_label_inputs, window_labels
from biview_touch_ros.data.windows_config import WindowsConfig
from biview_touch_ros.stream.pipeline import StreamPipeline, WindowJob, rate_mismatch, span_rate_hz, stream_recording

__all__ = ["OWNER_FILE", "REPLACED_TAG", "STAGING_TAG", "NpyStreamWriter", "build_cache", "find_bags",
           "format_label_stats", "measured_rate_hz", "remove_stale_staging", "session_fields", "session_pipeline",
           "staging_dir", "unpaired", "unpaired_line"]
_owner_alive = owner_alive  # the older private name (callers that check a staging folder's owner)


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
        self._f.flush()
        os.fsync(self._f.fileno())  # on disk before meta.json makes the cache complete
        self._f.close()

    def abort(self) -> None:
        """Close without finishing the header (the file is then unusable and should be deleted)."""
        if not self._f.closed:
            self._f.close()

    def mark(self) -> tuple[int, int]:
        """The current ``(rows, file position)``, for :meth:`rollback`."""
        return self.rows, self._f.tell()

    def rollback(self, mark: tuple[int, int]) -> None:
        """Forget every row appended since :meth:`mark` returned ``mark`` (a bag that failed half-way)."""
        rows, pos = mark
        self._f.seek(pos)
        self._f.truncate()
        self.rows = rows


# ============================================================================= per-session helpers

def measured_rate_hz(stamps: np.ndarray) -> float | None:
    """Frame rate of a stamp sequence (Hz): :func:`biview_touch_ros.stream.pipeline.span_rate_hz`, the node's estimator.

    Median over ``(t[i + k] - t[i]) / k``, k = 8 intervals: spans over gaps, drops or resets are a
    minority and fall out of the median; spans of k intervals average out per-frame stamp jitter.
    ``None`` for too few stamps.
    """
    return span_rate_hz(stamps)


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

    def mark(self) -> dict[str, tuple[int, int]]:
        return {k: w.mark() for k, w in self.arrays.items()}

    def rollback(self, marks: dict[str, tuple[int, int]]) -> None:
        for k, w in self.arrays.items():
            w.rollback(marks[k])


def _open_writers(tmp: Path, T: int, C: int, H: int) -> _Writers:
    return _Writers({k: NpyStreamWriter(tmp / f"{k}.npy", dt, shp) for k, (dt, shp) in array_specs(T, C, H).items()})


def session_pipeline(cfg: WindowsConfig, num_taxels: int, frames: int, resample: bool | None = None) -> StreamPipeline:
    """The :class:`~biview_touch_ros.stream.pipeline.StreamPipeline` that windows one session.

    Args:
        cfg: windows config; its :attr:`~WindowsConfig.stream` (T, stride S, the node's synchronizer
            slop / regression tolerance and restart gap, resampling) configures the pipeline.
        num_taxels: C.
        frames: N_L + N_R frames of the session, used as the synchronizer's queue bound, i.e. no
            bound (offline the whole recording is at hand; the live bound only guards the node's memory).
        resample: resample each glove to ``cfg.rate_hz`` before pairing (None: ``cfg.stream.resample``).
    """
    settings = cfg.stream
    if resample is not None and bool(resample) != settings.resample:
        settings = settings.replace(f"{cfg.source} (resample={bool(resample)})", resample=bool(resample))
    return StreamPipeline.from_settings(settings, num_taxels, queue_size=max(1, int(frames)), keep_pairs=True,
                                        model_rate_hz=cfg.rate_hz)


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


@dataclass(frozen=True)
class _BuildInputs:
    """What every bag of one build is read and labelled with (the options of :func:`build_cache`)."""

    cfg: WindowsConfig
    layout: HandLayout
    lcfg: L.LabelConfig
    horizons: tuple[int, ...]
    strict: bool = False
    salvage: bool = False
    accept_rate: bool = False
    resample: bool | None = None
    calibration: GloveCalibration | None = None


def _read_bag(bag: Path, job: _BuildInputs) -> GloveStreams:
    """The bag's taxel, force and wrist streams (the config's topics)."""
    t = job.cfg.topics
    return read_glove_streams(
        bag, t.left or DEFAULT_TOPICS["left"], t.right or DEFAULT_TOPICS["right"],
        left_force_topic=t.left_force, right_force_topic=t.right_force,
        left_pose_topic=t.left_pose, right_pose_topic=t.right_pose, num_taxels=job.layout.num_taxels,
        strict=job.strict, salvage=job.salvage, calibration=job.calibration,
    )


def _register_session(rec: dict[str, Any], bag: Path, tables: dict[str, list[str]],
                      seen: dict[str, str]) -> dict[str, int]:
    """Claim the session id (unique across bags) and its rows in the name tables; returns the rows."""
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
    return ids


def _checked_rate(bag: Path, pst: np.ndarray, job: _BuildInputs) -> tuple[float | None, str | None]:
    """The paired frame rate and its mismatch warning; a mismatch fails the bag unless ``accept_rate``."""
    cfg = job.cfg
    measured = measured_rate_hz(pst)  # resampled (resample on): rate_hz
    warning = rate_mismatch(measured, cfg.rate_hz, cfg.stream.rate_tolerance)
    if warning is not None and not job.accept_rate:
        raise WindowsError(
            f"bag {bag}: {warning} (rate_hz of {cfg.source}); horizons and wrist windows would be wrong -- set "
            "rate_hz to the glove's frame rate, or pass --accept-rate to build the cache anyway (the warning is "
            "recorded in meta.json)"
        )
    return measured, warning


def _append_index_arrays(writers: _Writers, win_idx: np.ndarray, pst: np.ndarray, session_row: int,
                         ids: dict[str, int]) -> None:
    """Each window's end stamp, end frame, session row and task / participant / split rows."""
    M = win_idx.shape[0]
    ends = win_idx[:, -1] if M else np.zeros(0, np.int64)
    writers.arrays["end_stamp_ns"].append(pst[ends])
    writers.arrays["frame_end"].append(ends)
    writers.arrays["session"].append(np.full(M, session_row, np.int32))
    for key in SESSION_FIELDS:
        writers.arrays[key].append(np.full(M, ids[key], np.int32))


def _session_record(bag: Path, g: GloveStreams, pipe: StreamPipeline, hands: dict[str, Any], windows: int,
                    paired: int, measured: float | None, warning: str | None, cfg: WindowsConfig) -> dict[str, Any]:
    """The sessions-table fields of a processed bag beyond its session fields (rates, resets, drops, files)."""
    rate = None if measured is None else round(measured, 4)
    return {
        "bag": str(bag.resolve()),
        "paired_frames": paired,
        "windows": windows,
        "measured_rate_hz": rate,
        "rate": {"measured_hz": rate, "expected_hz": cfg.rate_hz,
                 "tolerance": cfg.stream.rate_tolerance, "warning": warning, "accepted": warning is not None,
                 "resampled": pipe.resample_stats()},
        "window_resets": pipe.window_restarts,
        "pipeline_resets": pipe.resets,
        "reset_log": [[int(st), str(why)] for st, why in pipe.reset_log],
        "sync": pipe.sync.stats.as_dict(),
        "pair_dt": pipe.pair_dt.summary(),
        "frame_drops": g.drops.as_dict(),
        "frame_drop_examples": g.drop_examples(),
        "pipeline_drops": pipe.drops.as_dict(),
        "salvaged": [r.as_dict() for r in g.info.salvaged],
        "streams": g.stats(),
        "label_notes": hands["left"].notes + hands["right"].notes,
        "files": [{"path": str(f.resolve()), "size": f.stat().st_size, "mtime_ns": f.stat().st_mtime_ns}
                  for f in g.info.files],
    }


def _process_bag(bag: Path, job: _BuildInputs, writers: _Writers, session_row: int,
                 tables: dict[str, list[str]], seen: dict[str, str]) -> dict[str, Any]:
    """Append one bag's windows and labels to the writers; returns its sessions-table record.

    ``tables`` (task / participant / split name lists) and ``seen`` (session id -> bag) are updated.
    On an error the caller rolls the writers, ``tables`` and ``seen`` back.
    """
    cfg, C = job.cfg, job.layout.num_taxels
    g = _read_bag(bag, job)
    rec = session_fields(g.info.session, bag)
    ids = _register_session(rec, bag, tables, seen)
    pipe = session_pipeline(cfg, C, len(g.left) + len(g.right), job.resample)
    jobs = stream_recording(pipe, g.left.stamps_ns, g.left.values, g.right.stamps_ns, g.right.values, order="epochs",
                            sources={"left": g.left, "right": g.right})
    win_idx = _write_windows(jobs, cfg.window, C, cfg.write_chunk_windows, writers)
    pairs = pipe.pair_stamps()
    pst = pairs[:, 2]
    measured, warning = _checked_rate(bag, pst, job)
    hands = session_label_inputs(g, pairs, cfg, bag, resampled=pipe.resample_hz is not None)
    _append_index_arrays(writers, win_idx, pst, session_row, ids)
    labels = window_labels(win_idx, hands, cfg, job.horizons, job.lcfg)
    for name in LABEL_ARRAYS:
        writers.arrays[name].append(labels[name])
    rec.update(_session_record(bag, g, pipe, hands, win_idx.shape[0], int(pst.size), measured, warning, cfg))
    return rec


def find_bags(paths: Sequence[str | os.PathLike], *, failed: list[dict[str, str]] | None = None) -> list[Path]:
    """Expand the given paths into bags: a bag directory, a ``.mcap`` / ``.db3`` file, or a directory
    searched recursively for bag directories (sorted). Duplicates are dropped, order is kept.

    Args:
        paths: what the user gave.
        failed: when given, a path that does not exist or holds no bag is appended here
            (``{"bag": path, "reason": ...}``) instead of raising.

    Raises:
        WindowsError: a path that does not exist, or a directory without any bag (``failed`` None);
            no path at all.
    """
    out: list[Path] = []
    for given in paths:
        p = Path(given)
        try:
            if not p.exists():
                raise WindowsError(f"bag path not found: {p} (expected a bag directory, a .mcap/.db3 file or a "
                                   "folder of bag directories)")
            if p.is_file() or (p / "metadata.yaml").is_file():
                found = [p]
            else:
                found = sorted(m.parent for m in p.rglob("metadata.yaml"))
                if not found:
                    loose = sorted(str(f) for f in p.rglob("*") if f.suffix in (".mcap", ".db3"))[:5]
                    hint = f"; it holds storage files {loose}: pass them one by one" if loose else ""
                    raise WindowsError(f"{p}: no bags found (no bag directory with a metadata.yaml in it or "
                                       f"below){hint}")
        except WindowsError as exc:
            if failed is None:
                raise
            failed.append({"bag": str(p), "reason": str(exc)})
            continue
        for f in found:
            if f.resolve() not in {o.resolve() for o in out}:
                out.append(f)
    if not out and not failed:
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
                log: Callable[[str], None] | None = None, strict: bool = False, salvage: bool = False,
                accept_rate: bool = False, resample: bool | None = None,
                calibration: GloveCalibration | None = None) -> dict[str, Any]:
    """Build a window cache from bags; returns its ``meta.json`` content.

    Args:
        bags: bag directories / files / folders of bags (see :func:`find_bags`); one session each.
        out: cache directory to create.
        config: windows config (default: the shipped ``config/windows.yaml``).
        layout: hand layout (default: shipped); fixes C and the fingerprint.
        label_config: label rules (default: shipped ``config/labels.yaml``).
        overwrite: replace an existing cache at ``out`` (never a directory that is not a cache).
        log: progress sink (e.g. ``print``); ``None`` is silent.
        strict: abort on the first malformed frame or failing bag (default: drop and count
            malformed frames, list a failing bag in ``failed_bags`` and keep the others).
        salvage: read truncated / corrupt MCAP files up to their intact part (``salvaged`` reports the loss).
        accept_rate: build even when a bag's paired frame rate is not ``rate_hz`` (the one rate rule,
            :func:`~biview_touch_ros.stream.pipeline.rate_mismatch`); the warning goes to ``rate_warnings``.
        resample: resample each glove to ``rate_hz`` before pairing (the node's ``resample``; the rate
            check then sees the resampled rate); None: node_config's ``resample``.
        calibration: converts raw (integer) taxel topics into frames (C must be the layout's);
            None: a bag with raw taxel topics fails (``failed_bags``). Recorded in ``calibration``.

    Raises:
        WindowsError, BagError, LabelError: bad inputs, with what / where / expected (no bag usable,
            or the first failure with ``strict``).
    """
    cfg = config or WindowsConfig.load()
    layout = layout or HandLayout.default()
    if calibration is not None:
        calibration = calibration.check_layout(layout)  # C, and the layout file's index_map
    lcfg = label_config or L.default_config()
    say = log or (lambda _msg: None)
    out = Path(out)
    recovered, stale = _recover_and_clear(out, say)
    check_out(out, overwrite)
    failed: list[dict[str, str]] = []
    bag_paths = find_bags(bags, failed=None if strict else failed)
    if not bag_paths:
        raise WindowsError(_none_usable(failed))
    job = _BuildInputs(cfg, layout, lcfg, L.horizon_frames(lcfg.horizons_ms, cfg.rate_hz), strict=strict,
                       salvage=salvage, accept_rate=accept_rate, resample=resample, calibration=calibration)
    tmp = start_staging(out)
    writers = _open_writers(tmp, cfg.window, layout.num_taxels, len(job.horizons))
    try:
        t0 = time.perf_counter()
        n_bags = len(bag_paths) + len(failed)
        tables, sessions = _add_bags(bag_paths, job, writers, failed, say)
        if not sessions:
            raise WindowsError(_none_usable(failed))
        writers.close()
        meta = _cache_meta(tmp, writers, job, tables, sessions, failed, n_bags, stale)
        meta["swap_recovered"] = recovered
        publish(tmp, out, meta, overwrite)
        used = f"{len(sessions)} of {n_bags} bag(s)" if failed else f"{len(sessions)} bag(s)"
        say(f"wrote {meta['num_windows']} windows from {used} to {out} in {time.perf_counter() - t0:.1f} s")
        return meta
    except BaseException:
        writers.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _recover_and_clear(out: Path, say: Callable[[str], None]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Put back a cache a killed run left beside a missing ``out``, then remove (and report) dead runs' folders."""
    if not out.parent.is_dir():
        return [], []
    with swap_lock(out):
        recovered = recover(out)
        stale = remove_stale_staging(out)
    for r in recovered:
        say(f"recovered the window cache {out}: process {r['pid']} was killed during its build / --overwrite swap "
            f"and left out missing; moved the {r['cache']} cache back from {r['path']}")
    for r in stale:
        say(f"removed stale staging folder {r['path']} ({r['bytes'] / 2**20:.1f} MB) left by process {r['pid']}, "
            "which no longer runs (a killed or crashed earlier run)")
    return recovered, stale


def _add_bags(bag_paths: list[Path], job: _BuildInputs, writers: _Writers, failed: list[dict[str, str]],
              say: Callable[[str], None]) -> tuple[dict[str, list[str]], list[dict[str, Any]]]:
    """Process the bags in order; a failing bag is rolled back and listed in ``failed`` (raised with ``strict``).

    Returns the name tables and the sessions' records (with their window ranges).
    """
    tables: dict[str, list[str]] = {k: [] for k in SESSION_FIELDS}
    sessions: list[dict[str, Any]] = []
    seen: dict[str, str] = {}
    start = 0
    for k, bag in enumerate(bag_paths):
        marks = writers.mark()
        saved = ({key: list(v) for key, v in tables.items()}, dict(seen))
        try:
            rec = _process_bag(bag, job, writers, len(sessions), tables, seen)
        except (BagError, WindowsError, L.LabelError) as exc:
            if job.strict:
                raise
            writers.rollback(marks)
            tables.clear()
            tables.update(saved[0])
            seen.clear()
            seen.update(saved[1])
            failed.append({"bag": str(bag), "reason": str(exc)})
            say(f"[{k + 1}/{len(bag_paths)}] {bag}: FAILED, skipped ({type(exc).__name__}): {exc}")
            continue
        rec["window_start"], rec["window_stop"] = start, start + rec["windows"]
        start += rec["windows"]
        sessions.append(rec)
        say(f"[{k + 1}/{len(bag_paths)}] {bag}: {_bag_line(rec)}")
    return tables, sessions


def _bag_line(rec: dict[str, Any]) -> str:
    """The progress line of a processed bag: session, windows, drops, rate, salvage, label notes."""
    notes = rec["label_notes"]
    drops, pdrops = DropCounts(), DropCounts()
    drops.merge(rec["frame_drops"])
    pdrops.merge(rec["pipeline_drops"])
    return (f"session {rec['session_id']} ({rec['task']}, {rec['split']}): "
            f"{rec['paired_frames']} paired frames -> {rec['windows']} windows"
            + (f"; frame drops: {drops.line()}" if drops.total() else "")
            + (f"; pipeline drops: {pdrops.line()}" if pdrops.total() else "")
            + (f"; unpaired frames: {unpaired_line(rec['sync']['dropped'])}" if _unpaired_total(rec) else "")
            + (f"; rate accepted: {rec['rate']['warning']}" if rec["rate"]["warning"] else "")
            + "".join(f"; {_salvage_line(r)}" for r in rec["salvaged"])
            + (f"; label notes: {'; '.join(notes)}" if notes else ""))


def unpaired(sync_dropped: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    """``{side: {reason: n}}`` of the frames the synchronizer never paired (non-zero only; ``sync.dropped``)."""
    return {side: {r: int(n) for r, n in per.items() if n} for side, per in sync_dropped.items()
            if any(per.values())}


def unpaired_line(sync_dropped: dict[str, dict[str, int]]) -> str:
    """``"left unmatched 4; right unmatched 4"`` (the frames no pair used, per side and reason)."""
    return "; ".join(f"{side} " + ", ".join(f"{r} {n}" for r, n in per.items())
                     for side, per in unpaired(sync_dropped).items()) or "none"


def _unpaired_total(rec: dict[str, Any]) -> int:
    return sum(sum(per.values()) for per in unpaired(rec["sync"]["dropped"]).values())


def _cache_meta(tmp: Path, writers: _Writers, job: _BuildInputs, tables: dict[str, list[str]],
                sessions: list[dict[str, Any]], failed: list[dict[str, str]], n_bags: int,
                stale: list[dict[str, Any]]) -> dict[str, Any]:
    """``meta.json`` of the finished (closed) arrays in ``tmp``."""
    cfg, layout, lcfg = job.cfg, job.layout, job.lcfg
    arrays = {k: np.load(tmp / f"{k}.npy", mmap_mode="r") for k in writers.arrays}
    frame_drops, pipeline_drops = DropCounts(), DropCounts()
    for r in sessions:
        frame_drops.merge(r["frame_drops"])
        pipeline_drops.merge(r["pipeline_drops"])
    return {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        "num_windows": sum(r["windows"] for r in sessions),
        "window": cfg.window,
        "stride": cfg.stride,
        "rate_hz": cfg.rate_hz,
        "num_taxels": layout.num_taxels,
        "horizons_ms": list(lcfg.horizons_ms),
        "horizons_frames": list(job.horizons),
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
        "bags_given": n_bags,
        "frame_drops": frame_drops.as_dict(),
        "frame_drops_line": frame_drops.line(),
        "pipeline_drops": pipeline_drops.as_dict(),
        "unpaired_frames": _sum_unpaired(sessions),
        "failed_bags": failed,
        "salvaged": [dict(s, bag=r["bag"]) for r in sessions for s in r["salvaged"]],
        "rate_warnings": [{"bag": r["bag"], "warning": r["rate"]["warning"]} for r in sessions
                          if r["rate"]["warning"]],
        "options": {"strict": job.strict, "salvage": job.salvage, "accept_rate": job.accept_rate,
                    "resample": cfg.stream.resample if job.resample is None else bool(job.resample)},
        "stale_staging_removed": stale,
        "calibration": None if job.calibration is None else job.calibration.describe(),
    }


def _sum_unpaired(sessions: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """The sessions' unpaired frames summed: ``{side: {reason: n}}``."""
    total: dict[str, dict[str, int]] = {}
    for r in sessions:
        for side, per in unpaired(r["sync"]["dropped"]).items():
            for reason, n in per.items():
                total.setdefault(side, {})[reason] = total.get(side, {}).get(reason, 0) + n
    return total


def _salvage_line(r: dict[str, Any]) -> str:
    return (f"salvaged {r['file']}: {r['messages_recovered']} messages up to byte {r['intact_bytes']} of "
            f"{r['size_bytes']} ({r['lost_bytes']} bytes lost, last good log time {r['last_good_log_ns']} ns)")


def _none_usable(failed: list[dict[str, str]]) -> str:
    """The error when no bag could be used: every failure with its reason."""
    if len(failed) == 1:
        return failed[0]["reason"]
    listed = "; ".join(f"[{i + 1}] {f['bag']}: {f['reason']}" for i, f in enumerate(failed))
    return f"none of the {len(failed)} bags could be used, nothing written: {listed}"
