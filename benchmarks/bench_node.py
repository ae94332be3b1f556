"""The inference node under load, over real DDS (prints figures, asserts nothing).

For each model config x dtype x glove rate it starts ``inference_node`` (stride S, sensor-data QoS,
a freshly initialized checkpoint of that config: timing does not depend on the weights), feeds both
gloves from this process at the rate with wall-clock stamps, and measures over a fixed window after
a warm-up:

* stamp -> publish latency p50 / p99 (ms), from the node's own ``/diagnostics`` (node clock), and
  stamp -> receive p50 / p99 as seen by this process;
* the node process's CPU use (% of one core, from /proc/<pid>/stat);
* windows due vs published, windows dropped by the latest-only slot, frames lost on the way.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_node.py [--configs small paper]
        [--dtypes float32 bfloat16] [--rates 60 240] [--stride 5] [--seconds 8] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from biview_touch_ros.bench import build_predictor
from biview_touch_ros.layout import HandLayout
from biview_touch_ros.model import ModelConfig
from biview_touch_ros.model.checkpoint import save_checkpoint
from biview_touch_ros.ros.probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, pick_free_domain, ros_env

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def feed(probe: GraphProbe, rate_hz: float, stop: threading.Event, channels: int, seed: int) -> None:
    """Publish both gloves at ``rate_hz`` with wall-clock stamps until ``stop`` (one random pool of frames)."""
    rng = np.random.default_rng(seed)
    pool = rng.random((64, channels), dtype=np.float32)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    i = 0
    while not stop.is_set():
        stamp = time.time_ns()
        probe.publish_frame("left", pool[i % 64], stamp)
        probe.publish_frame("right", pool[(i + 7) % 64], stamp)
        i += 1
        delay = t0 + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def run_cell(cfg_name: str, dtype: str, rate: float, stride: int, seconds: float, warmup: float,
             workdir: Path, domain: int) -> dict:
    """One measurement; returns its figures."""
    layout = HandLayout.default()
    ckpt = workdir / f"{cfg_name}.pt"
    if not ckpt.exists():
        pred = build_predictor(ModelConfig.load(cfg_name), layout, "float32")
        save_checkpoint(ckpt, pred.model, layout, pred.heads, provenance={"command": "bench_node (random init)"})
    node = ManagedProcess([*executable("inference_node"), "--ros-args", "-p", f"model_path:={ckpt}",
                           "-p", f"dtype:={dtype}", "-p", f"stride:={stride}", "-p", f"frame_rate_hz:={rate}",
                           "-p", "diagnostics.period_s:=0.5", "-p", "markers.enabled:=true"],
                          ros_env(domain), workdir / f"node_{cfg_name}_{dtype}_{rate:g}.log", "inference_node")
    stop = threading.Event()
    try:
        with GraphProbe(domain) as probe:
            if not probe.wait_for_node(timeout=180.0):
                raise RuntimeError(f"node did not start:\n{node.output()}")
            feeder = threading.Thread(target=feed, args=(probe, rate, stop, layout.num_taxels, 0), daemon=True)
            feeder.start()
            time.sleep(warmup)
            probe.wait_for_diagnostics(1)
            d0 = probe.status("inference")
            s0 = probe.status("sync")
            cpu0, w0 = cpu_seconds(node.pid), time.monotonic()
            n0 = len(probe.snapshot())
            time.sleep(seconds)
            cpu1, w1 = cpu_seconds(node.pid), time.monotonic()
            recs = probe.snapshot()[n0:]
            probe.wait_for_diagnostics(1)
            d1, s1 = probe.status("inference"), probe.status("sync")
            stop.set()
            feeder.join(2.0)
    finally:
        stop.set()
        node.stop()
    # stamps are wall-clock ns set by the feeder: stamp -> receive here, ms
    recv_ms = np.array([(r.received_wall_ns - r.stamp_ns) / 1e6 for r in recs]) if recs else np.array([np.nan])
    published = int(d1["inferences"]) - int(d0["inferences"])
    pairs = int(s1["pairs"]) - int(s0["pairs"])
    return {
        "config": cfg_name, "dtype": dtype, "rate_hz": rate, "stride": stride, "seconds": round(w1 - w0, 2),
        "latency_p50_ms": float(d1["latency_ms.p50"]), "latency_p99_ms": float(d1["latency_ms.p99"]),
        "receive_p50_ms": float(np.nanpercentile(recv_ms, 50)), "receive_p99_ms": float(np.nanpercentile(recv_ms, 99)),
        "inference_p50_ms": float(d1["inference_ms.p50"]), "inference_p99_ms": float(d1["inference_ms.p99"]),
        "cpu_pct": round(100.0 * (cpu1 - cpu0) / (w1 - w0), 1),
        "windows_due": pairs // stride, "published": published,
        "dropped_latest_only": int(d1["window_dropped_latest_only"]) - int(d0["window_dropped_latest_only"]),
        "pairs_per_s": round(pairs / (w1 - w0), 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["small", "paper"])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--rates", nargs="+", type=float, default=[60.0, 240.0])
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per cell")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds of load before measuring")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    domain = pick_free_domain(120, 232, probe_s=0.5, attempts=6)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-node-") as tmp:
        for cfg in args.configs:
            for dtype in args.dtypes:
                for rate in args.rates:
                    row = run_cell(cfg, dtype, rate, args.stride, args.seconds, args.warmup, Path(tmp), domain)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    hdr = (f"{'config':7} {'dtype':9} {'Hz':>5} {'lat p50':>8} {'lat p99':>8} {'recv p50':>8} {'inf p50':>8} "
           f"{'CPU %':>6} {'due':>5} {'publ':>5} {'drop':>5}")
    print("\n" + hdr)
    for r in rows:
        print(f"{r['config']:7} {r['dtype']:9} {r['rate_hz']:5.0f} {r['latency_p50_ms']:8.1f} "
              f"{r['latency_p99_ms']:8.1f} {r['receive_p50_ms']:8.1f} {r['inference_p50_ms']:8.1f} "
              f"{r['cpu_pct']:6.1f} {r['windows_due']:5d} {r['published']:5d} {r['dropped_latest_only']:5d}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
