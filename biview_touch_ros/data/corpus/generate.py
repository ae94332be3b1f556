"""Write a synthetic bimanual glove corpus as rosbag2 bags + a manifest (``biview-touch corpus``).

One bag per session (``DIR/<session>_<task>_<participant>_<side>-active/``),
``DIR/corpus.json`` (sessions, splits, tasks with their coupling matrices, participants, the
validated config) and ``DIR/corpus_stats.json`` (per-task coupling and wrist-trace statistics of
what was written, :mod:`.stats`). Same seed and config -> byte-identical message payloads.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError, thaw
from biview_touch_ros.data.corpus.config import (
    CorpusSettings,
    apply_overrides,
    config_digest,
    corpus_layout,
    load_corpus_config,
    load_raw,
)
from biview_touch_ros.data.corpus.plan import SPLITS, SessionPlan, plan_corpus
from biview_touch_ros.data.corpus.program import Participant
from biview_touch_ros.data.corpus.session import SessionRecording, SessionSimulator
from biview_touch_ros.data.corpus.stats import (
    SessionSignals,
    corpus_stats,
    read_session_signals,
    signals_from_recording,
    write_stats,
)
from biview_touch_ros.data.corpus.tasks import DIRECTIONS, TaskSpec, parse_tasks
from biview_touch_ros.data.corpus.writer import read_session_meta, topic_map, write_session_bag

GENERATOR_VERSION = "2.0.0"
MANIFEST = "corpus.json"


@dataclass
class CorpusResult:
    """What :func:`generate_corpus` wrote."""

    out_dir: Path
    manifest_path: Path
    manifest: dict[str, Any]
    written: int
    skipped: int
    recorded_s: float
    wall_s: float
    stats: dict[str, Any] | None = None
    stats_path: Path | None = None
    stats_wall_s: float = 0.0

    @property
    def speed(self) -> float:
        """Recorded seconds generated per wall-clock second (x real time)."""
        return self.recorded_s / self.wall_s if self.wall_s > 0 else float("inf")


def _load_config(config: str | os.PathLike | dict[str, Any], overrides: dict[str, Any] | None
                 ) -> tuple[CorpusSettings, str]:
    """The validated config and its source (a path, or ``"<dict>"`` for an unvalidated mapping)."""
    if isinstance(config, dict):
        return CorpusSettings.from_dict(apply_overrides(config, overrides), "<dict>"), "<dict>"
    path = Path(config)
    if not path.exists():
        try:
            path = config_path(str(config))
        except FileNotFoundError as exc:
            raise ConfigError(f"corpus config {str(config)!r} not found: {exc}") from exc
    load_raw(path)  # surfaces YAML / extends errors with the file name first
    return load_corpus_config(path, overrides), str(path)


def session_meta(plan: SessionPlan, rec: SessionRecording, cfg: CorpusSettings, layout: HandLayout,
                 digest: str, counts: dict[str, int]) -> dict[str, Any]:
    """The JSON stored under ``biview_touch/session`` in a bag's metadata."""
    return {
        "session_id": plan.session_id,
        "session_index": plan.index,
        "bag": plan.bag_name,
        "task": plan.task.name,
        "task_family": plan.task.family,
        "bvt20": plan.task.bvt20,
        "participant": plan.participant.pid,
        "roles": {"active": plan.active, "support": plan.support},
        "split": plan.split,
        "generator_version": GENERATOR_VERSION,
        "seed": cfg.corpus.seed,
        "config_digest": digest,
        "rate_hz": cfg.glove.rate_hz,
        "tracker_rate_hz": cfg.tracker.rate_hz,
        "layout_name": layout.name,
        "layout_fingerprint": layout.fingerprint(),
        "num_taxels": layout.num_taxels,
        "region_names": list(layout.region_names),
        "coupling": {k: m.round(6).tolist() for k, m in rec.coupling.items()},
        "coupling_lag_s": {k: round(v, 6) for k, v in rec.lag_s.items()},
        "coupling_free": {k: m.round(6).tolist() for k, m in rec.coupling_free.items()},
        "object_mass_kg": {k: round(v, 6) for k, v in rec.object_mass_kg.items()},
        "coupled": bool(plan.task.coupled),
        "start_ns": int(rec.glove["left"].stamp_ns[0]),
        "duration_s": round(rec.duration_s, 6),
        "message_counts": counts,
        "topics": topic_map(cfg),
        "sensor": rec.sensor,
        "participant_params": plan.participant.as_dict(),
        "contacts": rec.contacts,
    }


def _task_entry(t: TaskSpec, heldout: str) -> dict[str, Any]:
    return {"family": t.family, "bvt20": t.bvt20, "description": t.description, "coupled": t.coupled,
            "heldout": t.name == heldout, "coupling": t.coupling_lists(), "coupling_free": t.coupling_free_lists(),
            "coupling_lag_s": {d: t.lag_s[d] for d in DIRECTIONS}, "carry_roles": list(t.carry_roles),
            "object_mass_kg": t.mass_kg}


def _write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
    tmp.replace(path)


@dataclass
class _Written:
    """What the session loop has produced so far (manifest entries, signals for the statistics, counts)."""

    metas: list[dict[str, Any]] = field(default_factory=list)
    signals: list[SessionSignals] = field(default_factory=list)
    written: int = 0
    skipped: int = 0
    recorded: float = 0.0


@dataclass(frozen=True)
class _Job:
    """One corpus run's fixed inputs: the validated config, its layout, tasks, plans and digest."""

    cfg: CorpusSettings
    source: str
    layout: HandLayout
    specs: list[TaskSpec]
    plans: list[SessionPlan]
    participants: list[Participant]
    digest: str


def _plan_job(config: str | os.PathLike | dict[str, Any], overrides: dict[str, Any] | None,
              tasks: list[str] | None) -> _Job:
    """Validate the config and the layout, plan every session, keep the ``tasks`` given."""
    cfg, source = _load_config(config, overrides)
    try:
        layout = corpus_layout(cfg.corpus.layout)
    except LayoutError as exc:
        raise ConfigError(f"corpus.layout: {exc}") from exc
    specs = parse_tasks(cfg.tasks, layout)
    plans, participants = plan_corpus(cfg, specs)
    if tasks:
        unknown = sorted(set(tasks) - {t.name for t in specs})
        if unknown:
            raise ConfigError(f"--tasks: unknown task(s) {unknown} (tasks: {', '.join(t.name for t in specs)})")
        plans = [p for p in plans if p.task.name in tasks]
    digest = config_digest({"config": cfg, "layout": layout.fingerprint(), "generator": GENERATOR_VERSION})
    return _Job(cfg, source, layout, specs, plans, participants, digest)


def _keep_session(bag: Path, plan: SessionPlan, job: _Job, resume: bool, stats: bool, acc: _Written) -> None:
    """Account for a bag already on disk: kept with ``resume`` when the same config wrote it, else an error."""
    meta = read_session_meta(bag)
    same = (meta is not None and meta.get("config_digest") == job.digest
            and meta.get("generator_version") == GENERATOR_VERSION
            and meta.get("session_id") == plan.session_id)
    if not resume or not same:
        why = "pass --resume to keep it" if same else "it was written by a different config or version"
        raise FileExistsError(f"bag {bag} exists already ({why}); remove it or choose another --out")
    acc.metas.append(meta)
    if stats:
        acc.signals.append(read_session_signals(bag, meta, job.layout))
    acc.skipped += 1
    acc.recorded += meta["duration_s"]


def _write_session(plan: SessionPlan, sim: SessionSimulator, out: Path, job: _Job, stats: bool,
                   acc: _Written) -> None:
    """Simulate one session and write its bag."""
    cfg = job.cfg
    rec = sim.simulate(plan)
    counts = {topic: len(arr) for side in ("left", "right") for topic, arr in (
        (topic_map(cfg)[side]["taxels"], rec.glove[side].stamp_ns),
        (topic_map(cfg)[side]["force"], rec.glove[side].stamp_ns),
        (topic_map(cfg)[side]["pose"], rec.wrist[side].stamp_ns))}
    meta = session_meta(plan, rec, cfg, job.layout, job.digest, counts)
    write_session_bag(rec, out, cfg, job.layout.num_taxels, meta, cfg.corpus.storage)
    acc.metas.append(meta)
    if stats:
        acc.signals.append(signals_from_recording(rec, job.layout))
    acc.written += 1
    acc.recorded += rec.duration_s


def _write_sessions(job: _Job, out: Path, resume: bool, progress: bool, stats: bool) -> _Written:
    """Every planned session, in plan order: kept (an existing bag) or simulated and written."""
    sim = SessionSimulator(job.cfg, job.layout)
    acc = _Written()
    bar = tqdm(total=round(sum(p.duration_s for p in job.plans)), unit="s", desc="corpus (recorded s)",
               disable=not progress, dynamic_ncols=True)
    try:
        for plan in job.plans:
            bag = out / plan.bag_name
            if bag.exists():
                _keep_session(bag, plan, job, resume, stats, acc)
            else:
                _write_session(plan, sim, out, job, stats, acc)
            bar.update(round(plan.duration_s))
    finally:
        bar.close()
    return acc


def _manifest(job: _Job, metas: list[dict[str, Any]], recorded: float) -> dict[str, Any]:
    """``corpus.json``: config, layout, topics, tasks, participants, splits, sessions and totals."""
    cfg, layout = job.cfg, job.layout
    heldout = cfg.splits.heldout_task
    test_ids = {p.pid for p in job.participants[-cfg.splits.test_participants:]}
    return {
        "format": "biview_touch_synthetic_corpus",
        "generator_version": GENERATOR_VERSION,
        "name": cfg.corpus.name,
        "config_source": job.source,
        "config_digest": job.digest,
        "config": thaw(cfg),
        "seed": cfg.corpus.seed,
        "storage": cfg.corpus.storage,
        "rate_hz": cfg.glove.rate_hz,
        "tracker_rate_hz": cfg.tracker.rate_hz,
        "layout": {"name": layout.name, "fingerprint": layout.fingerprint(), "num_taxels": layout.num_taxels,
                   "region_names": list(layout.region_names)},
        "topics": topic_map(cfg),
        "coupling_convention": "coupling[d][i][j]: N added to target region i per N on source region j of the other "
                               "hand, lag s earlier, through regions in contact, except the part coupling_free[d][i][j]"
                               " which needs no contact (see data/corpus/physics.py)",
        "tasks": {t.name: _task_entry(t, heldout) for t in job.specs},
        "participants": {p.pid: {**p.as_dict(), "held_out": p.pid in test_ids} for p in job.participants},
        "splits": {s: [m["session_id"] for m in metas if m["split"] == s] for s in SPLITS},
        "sessions": metas,
        "totals": {"sessions": len(metas), "recorded_s": round(recorded, 3), "hours": round(recorded / 3600, 4),
                   "messages": sum(sum(m["message_counts"].values()) for m in metas)},
    }


def _write_corpus_stats(job: _Job, out: Path, signals: list[SessionSignals],
                        tasks: dict[str, Any]) -> tuple[dict[str, Any], Path]:
    """Compute ``corpus_stats.json`` of the sessions' signals and write it into ``out``."""
    cfg = job.cfg
    doc = corpus_stats(signals, tasks, cfg, job.layout.num_regions)
    doc["corpus"] = {"name": cfg.corpus.name, "config_digest": job.digest, "sessions": len(signals),
                     "generator_version": GENERATOR_VERSION}
    return doc, write_stats(out, doc)


def generate_corpus(config: str | os.PathLike | dict[str, Any], out_dir: str | os.PathLike, *,
                    overrides: dict[str, Any] | None = None, tasks: list[str] | None = None,
                    resume: bool = False, progress: bool = True, stats: bool = True) -> CorpusResult:
    """Simulate and write every session of a corpus config.

    Args:
        config: config file (path or shipped ``config/`` name) or an unvalidated mapping.
        out_dir: output directory (created).
        overrides: ``hours``, ``participants``, ``seed``, ``storage``, ``rate_hz`` (None = keep).
        tasks: keep only these tasks' sessions of the full plan (same ids and content).
        resume: keep complete bags written by the same config instead of failing on them.
        progress: show a tqdm bar (recorded seconds; its rate is the x-real-time speed).
        stats: compute and write ``corpus_stats.json`` (:mod:`.stats`; kept bags are read back).

    Raises:
        ConfigError: bad config, override or task name (the message names the key).
        FileExistsError: a bag exists and ``resume`` is off, or was written by another config.
    """
    t_wall = time.perf_counter()
    job = _plan_job(config, overrides, tasks)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    acc = _write_sessions(job, out, resume, progress, stats)
    manifest = _manifest(job, acc.metas, acc.recorded)
    path = out / MANIFEST
    _write_json_atomic(path, manifest)
    wall = time.perf_counter() - t_wall
    doc = stats_path = None
    if stats:
        doc, stats_path = _write_corpus_stats(job, out, acc.signals, manifest["tasks"])
    return CorpusResult(out_dir=out, manifest_path=path, manifest=manifest, written=acc.written,
                        skipped=acc.skipped, recorded_s=acc.recorded, wall_s=wall, stats=doc, stats_path=stats_path,
                        stats_wall_s=time.perf_counter() - t_wall - wall)
