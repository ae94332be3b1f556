"""``biview-touch corpus``: write a synthetic bimanual glove corpus as rosbag2 bags + a manifest.

Usage::

    biview-touch corpus --config corpus_small.yaml --out DIR [--hours H] [--participants N]
        [--rate-hz 60] [--seed S] [--storage mcap|sqlite3] [--tasks a,b] [--resume]

One bag per session (``DIR/<session>_<task>_<participant>_<side>-active/``),
``DIR/corpus.json`` (sessions, splits, tasks with their coupling matrices, participants, the
validated config) and ``DIR/corpus_stats.json`` (per-task coupling and wrist-trace statistics of
what was written, :mod:`.stats`; one line per task is printed). Same seed and config ->
byte-identical message payloads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError, thaw
from biview_touch_ros.data.corpus.config import (
    DEFAULT_CONFIG,
    CorpusSettings,
    apply_overrides,
    config_digest,
    load_corpus_config,
    load_raw,
)
from biview_touch_ros.data.corpus.plan import SPLITS, SessionPlan, plan_corpus
from biview_touch_ros.data.corpus.session import SessionRecording, SessionSimulator
from biview_touch_ros.data.corpus.stats import (
    STATS_FILE,
    SessionSignals,
    corpus_stats,
    read_session_signals,
    signals_from_recording,
    summary_lines,
    write_stats,
)
from biview_touch_ros.data.corpus.tasks import DIRECTIONS, TaskSpec, parse_tasks
from biview_touch_ros.data.corpus.writer import STORAGE, read_session_meta, topic_map, write_session_bag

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


def _layout(name: str) -> HandLayout:
    p = Path(name)
    try:
        return HandLayout.from_file(p if p.exists() else config_path(name))
    except FileNotFoundError as exc:
        raise ConfigError(f"corpus.layout: hand layout {name!r} not found: {exc}") from exc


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
    cfg, source = _load_config(config, overrides)
    try:
        layout = _layout(cfg.corpus.layout)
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
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = SessionSimulator(cfg, layout)
    storage = cfg.corpus.storage
    metas: list[dict[str, Any]] = []
    signals: list[SessionSignals] = []
    written = skipped = 0
    recorded = 0.0
    bar = tqdm(total=round(sum(p.duration_s for p in plans)), unit="s", desc="corpus (recorded s)",
               disable=not progress, dynamic_ncols=True)
    try:
        for plan in plans:
            bag = out / plan.bag_name
            if bag.exists():
                meta = read_session_meta(bag)
                same = (meta is not None and meta.get("config_digest") == digest
                        and meta.get("generator_version") == GENERATOR_VERSION
                        and meta.get("session_id") == plan.session_id)
                if not resume or not same:
                    why = "pass --resume to keep it" if same else "it was written by a different config or version"
                    raise FileExistsError(f"bag {bag} exists already ({why}); remove it or choose another --out")
                metas.append(meta)
                if stats:
                    signals.append(read_session_signals(bag, meta, layout))
                skipped += 1
                recorded += meta["duration_s"]
                bar.update(round(plan.duration_s))
                continue
            rec = sim.simulate(plan)
            counts = {topic: len(arr) for side in ("left", "right") for topic, arr in (
                (topic_map(cfg)[side]["taxels"], rec.glove[side].stamp_ns),
                (topic_map(cfg)[side]["force"], rec.glove[side].stamp_ns),
                (topic_map(cfg)[side]["pose"], rec.wrist[side].stamp_ns))}
            meta = session_meta(plan, rec, cfg, layout, digest, counts)
            write_session_bag(rec, out, cfg, layout.num_taxels, meta, storage)
            metas.append(meta)
            if stats:
                signals.append(signals_from_recording(rec, layout))
            written += 1
            recorded += rec.duration_s
            bar.update(round(plan.duration_s))
    finally:
        bar.close()

    heldout = cfg.splits.heldout_task
    test_ids = {p.pid for p in participants[-cfg.splits.test_participants:]}
    manifest = {
        "format": "biview_touch_synthetic_corpus",
        "generator_version": GENERATOR_VERSION,
        "name": cfg.corpus.name,
        "config_source": source,
        "config_digest": digest,
        "config": thaw(cfg),
        "seed": cfg.corpus.seed,
        "storage": storage,
        "rate_hz": cfg.glove.rate_hz,
        "tracker_rate_hz": cfg.tracker.rate_hz,
        "layout": {"name": layout.name, "fingerprint": layout.fingerprint(), "num_taxels": layout.num_taxels,
                   "region_names": list(layout.region_names)},
        "topics": topic_map(cfg),
        "coupling_convention": "coupling[d][i][j]: N added to target region i per N on source region j of the other "
                               "hand, lag s earlier, through regions in contact, except the part coupling_free[d][i][j]"
                               " which needs no contact (see data/corpus/physics.py)",
        "tasks": {t.name: _task_entry(t, heldout) for t in specs},
        "participants": {p.pid: {**p.as_dict(), "held_out": p.pid in test_ids} for p in participants},
        "splits": {s: [m["session_id"] for m in metas if m["split"] == s] for s in SPLITS},
        "sessions": metas,
        "totals": {"sessions": len(metas), "recorded_s": round(recorded, 3), "hours": round(recorded / 3600, 4),
                   "messages": sum(sum(m["message_counts"].values()) for m in metas)},
    }
    path = out / MANIFEST
    _write_json_atomic(path, manifest)
    wall = time.perf_counter() - t_wall
    doc = stats_path = None
    if stats:
        doc = corpus_stats(signals, manifest["tasks"], cfg, layout.num_regions)
        doc["corpus"] = {"name": cfg.corpus.name, "config_digest": digest, "sessions": len(signals),
                         "generator_version": GENERATOR_VERSION}
        stats_path = write_stats(out, doc)
    return CorpusResult(out_dir=out, manifest_path=path, manifest=manifest, written=written, skipped=skipped,
                        recorded_s=recorded, wall_s=wall, stats=doc, stats_path=stats_path,
                        stats_wall_s=time.perf_counter() - t_wall - wall)


# ---------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch corpus``."""
    parser.add_argument("--config", default=DEFAULT_CONFIG,
                        help=f"corpus config file or shipped config name (default {DEFAULT_CONFIG})")
    parser.add_argument("--out", required=True, help="output directory (one bag per session + corpus.json)")
    parser.add_argument("--hours", type=float, help="override corpus.hours (target recorded hours)")
    parser.add_argument("--participants", type=int, help="override corpus.participants")
    parser.add_argument("--rate-hz", type=float, help="override glove.rate_hz (glove frame rate)")
    parser.add_argument("--seed", type=int, help="override corpus.seed")
    parser.add_argument("--storage", choices=sorted(STORAGE), help="override corpus.storage")
    parser.add_argument("--tasks", help="comma-separated task names: write only their sessions of the full plan")
    parser.add_argument("--resume", action="store_true", help="keep complete bags of an interrupted run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-stats", action="store_true", help=f"do not compute {STATS_FILE}")


def main(args: argparse.Namespace) -> int:
    """Run ``biview-touch corpus``; returns the exit status (2 on bad input)."""
    overrides = {"hours": args.hours, "participants": args.participants, "rate_hz": args.rate_hz,
                 "seed": args.seed, "storage": args.storage}
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    try:
        res = generate_corpus(args.config, args.out, overrides=overrides, tasks=tasks, resume=args.resume,
                              progress=not args.no_progress, stats=not args.no_stats)
    except (ConfigError, FileExistsError) as exc:
        print(f"biview-touch corpus: error: {exc}", file=sys.stderr)
        return 2
    tot = res.manifest["totals"]
    print(f"wrote {res.written} session bag(s) ({res.skipped} kept) to {res.out_dir}: {tot['hours']:.3f} h recorded,"
          f" {tot['messages']} messages, {res.wall_s:.1f} s wall ({res.speed:.0f}x real time);"
          f" manifest {res.manifest_path}")
    if res.stats is not None:
        print(f"corpus statistics ({res.stats_wall_s:.1f} s) -> {res.stats_path}")
        for line in summary_lines(res.stats):
            print(f"  {line}")
    return 0
