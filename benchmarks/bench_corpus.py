"""Corpus generation speed (x real time), split into simulation and bag writing.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_corpus.py [--config corpus_train.yaml]
        [--sessions 4] [--storage mcap|sqlite3]

Simulates and writes the first ``--sessions`` sessions of the config's plan into a temporary
directory and prints recorded seconds per wall second for each stage and in total. No asserts.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from biview_touch_ros.data.corpus.generate import _layout, _load_config, session_meta
from biview_touch_ros.data.corpus.plan import plan_corpus
from biview_touch_ros.data.corpus.session import SessionSimulator
from biview_touch_ros.data.corpus.tasks import parse_tasks
from biview_touch_ros.data.corpus.writer import topic_map, write_session_bag


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="corpus_train.yaml")
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    args = ap.parse_args()

    cfg, source = _load_config(args.config, {"storage": args.storage})
    layout = _layout(cfg.corpus.layout)
    plans, _ = plan_corpus(cfg, parse_tasks(cfg.tasks, layout))
    plans = plans[: args.sessions]
    sim = SessionSimulator(cfg, layout)
    t_sim = t_write = recorded = 0.0
    n_msgs = n_bytes = 0
    print(f"config {source}: {len(plans)} session(s), storage {args.storage}")
    print(f"{'session':40s} {'rec s':>7s} {'sim s':>7s} {'write s':>8s} {'x real':>7s}")
    with tempfile.TemporaryDirectory(prefix="bench_corpus_") as tmp:
        for plan in plans:
            t0 = time.perf_counter()
            rec = sim.simulate(plan)
            t1 = time.perf_counter()
            topics = topic_map(cfg)
            counts = {topics[s][k]: len(rec.glove[s].stamp_ns if k != "pose" else rec.wrist[s].stamp_ns)
                      for s in ("left", "right") for k in ("taxels", "force", "pose")}
            bag, _ = write_session_bag(rec, Path(tmp), cfg, layout.num_taxels,
                                       session_meta(plan, rec, cfg, layout, "bench", counts), args.storage)
            t2 = time.perf_counter()
            t_sim += t1 - t0
            t_write += t2 - t1
            recorded += rec.duration_s
            n_msgs += sum(counts.values())
            n_bytes += sum(f.stat().st_size for f in bag.iterdir())
            print(f"{plan.bag_name[:40]:40s} {rec.duration_s:7.1f} {t1 - t0:7.2f} {t2 - t1:8.2f}"
                  f" {rec.duration_s / (t2 - t0):7.0f}")
    total = t_sim + t_write
    print(f"\nrecorded {recorded:.0f} s ({recorded / 3600:.3f} h) in {total:.1f} s wall:"
          f" {recorded / total:.0f}x real time (simulation {recorded / t_sim:.0f}x, writing {recorded / t_write:.0f}x);"
          f" {n_msgs / t_write:,.0f} messages/s written, {n_bytes / 2**20:.0f} MiB")


if __name__ == "__main__":
    main()
