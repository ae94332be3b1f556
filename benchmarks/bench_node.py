"""The inference node under load, over real DDS (prints figures, asserts nothing).

For each model config x dtype x glove rate x synchronizer rule it starts ``inference_node`` (stride S,
sensor-data QoS, a freshly initialized checkpoint of that config: timing does not depend on the
weights), feeds both gloves from this process at the rate, stamped with their scheduled wall-clock
sample times (a glove's clock: exactly periodic) -- the right glove ``--offset-ms`` after the left,
stamped and sent then, as two gloves that are not simultaneous -- and measures over a fixed window after a warm-up:

* stamp -> publish latency p50 / p99 (ms), from the node's own ``/diagnostics`` (node clock), and
  stamp -> receive p50 / p99 as seen by this process;
* per window, stamp -> publish minus inference p50 / p99 (ms: what the node and the transport add)
  and where it goes, p50 / p99 of each stage of
  :data:`~biview_touch_ros.ros.diagnostics.LATENCY_STAGES` (the node's ``/diagnostics``; the node
  keeps ``diagnostics.latency_samples`` = the windows due in the measured span, so the percentiles
  cover about that span);
* the node process's CPU use (% of one core, from /proc/<pid>/stat);
* windows due vs published, windows dropped by the latest-only slot.

The rules (``--rules``): ``rate_aware`` (``sync.rate_aware: true``, ``sync.jitter_ms`` from
``--jitter-ms`` or node.yaml: a pair is released once no later frame can be nearer) and
``next_frame`` (``sync.rate_aware: false``: a pair waits for the next frame of the glove behind in
stamp, one period). Both by default, so one run shows the difference.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_node.py [--configs small paper]
        [--dtypes float32 bfloat16] [--rates 60 240] [--stride 5] [--seconds 8] [--offset-ms 2]
        [--rules rate_aware next_frame] [--jitter-ms 4] [--json out.json]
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

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import ModelConfig
from biview_touch_ros.ros.diagnostics import LATENCY_STAGES
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, pick_free_domain, ros_env
from biview_touch_ros.serving.bench import build_predictor
from biview_touch_ros.serving.checkpoint import save_checkpoint

CLK_TCK = os.sysconf("SC_CLK_TCK")
#: the synchronizer rules compared: name -> node parameters
RULES = {"rate_aware": ["-p", "sync.rate_aware:=true"], "next_frame": ["-p", "sync.rate_aware:=false"]}
#: fewest latency samples the node keeps (diagnostics.latency_samples' lower bound)
MIN_LATENCY_SAMPLES = 10


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def feed(probe: GraphProbe, rate_hz: float, stop: threading.Event, channels: int, seed: int,
         offset_s: float = 0.0) -> None:
    """Publish both gloves at ``rate_hz`` until ``stop`` (one random pool of frames), as gloves with a clock.

    Tick ``i`` is stamped with its wall-clock sample time ``t0 + i / rate_hz`` (exactly periodic, as a
    glove's hardware clock) and sent at that time; the right frame is stamped and sent ``offset_s`` later
    (s, < one period). A late send (a busy machine) shows as transport latency, not as stamp jitter.
    """
    rng = np.random.default_rng(seed)
    pool = rng.random((64, channels), dtype=np.float32)
    period_ns, offset_ns = 1e9 / rate_hz, int(round(offset_s * 1e9))
    wall0, mono0 = time.time_ns(), time.monotonic()
    i = 0
    while not stop.is_set():
        stamp = wall0 + int(round(i * period_ns))
        for side, frame, extra in (("left", pool[i % 64], 0), ("right", pool[(i + 7) % 64], offset_ns)):
            delay = mono0 + (i * period_ns + extra) / 1e9 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            probe.publish_frame(side, frame, stamp + extra)
        i += 1


def run_cell(cfg_name: str, dtype: str, rate: float, stride: int, seconds: float, warmup: float,
             workdir: Path, domain: int, rule: str = "rate_aware", offset_ms: float = 0.0,
             jitter_ms: float | None = None, runtime: str = "torch", threads: int = 1) -> dict:
    """One measurement (``rule``: a key of :data:`RULES`; ``offset_ms``: right glove after left, ms); its figures."""
    layout = HandLayout.default()
    ckpt = workdir / f"{cfg_name}.pt"
    if not ckpt.exists():
        pred = build_predictor(ModelConfig.load(cfg_name), layout, "float32")
        save_checkpoint(ckpt, pred.model, layout, pred.heads, provenance={"command": "bench_node (random init)"})
    samples = max(MIN_LATENCY_SAMPLES, int(round(seconds * rate / stride)))
    extra = [*RULES[rule], *(["-p", f"sync.jitter_ms:={jitter_ms}"] if jitter_ms is not None else []),
             "-p", f"runtime:={runtime}", "-p", f"torch_threads:={threads}"]
    node = ManagedProcess([*executable("inference_node"), "--ros-args", "-p", f"model_path:={ckpt}",
                           "-p", f"dtype:={dtype}", "-p", f"stride:={stride}", "-p", f"frame_rate_hz:={rate}",
                           "-p", "diagnostics.period_s:=0.5", "-p", "markers.enabled:=true",
                           "-p", f"diagnostics.latency_samples:={samples}", *extra],
                          ros_env(domain), workdir / f"node_{cfg_name}_{dtype}_{rate:g}_{rule}.log", "inference_node")
    stop = threading.Event()
    try:
        with GraphProbe(domain) as probe:
            if not probe.wait_for_node(timeout=180.0):
                raise RuntimeError(f"node did not start:\n{node.output()}")
            feeder = threading.Thread(target=feed, args=(probe, rate, stop, layout.num_taxels, 0, offset_ms / 1e3),
                                      daemon=True)
            feeder.start()
            time.sleep(warmup)
            probe.wait_for_diagnostics(1)
            d0 = probe.status("inference")
            s0 = probe.status("sync")
            cpu0, w0 = cpu_seconds(node.pid), time.monotonic()
            n0 = len(probe.snapshot())
            time.sleep(seconds)
            cpu1, w1 = cpu_seconds(node.pid), time.monotonic()
            stop.set()  # the measured span ends: the last windows finish, then the figures are read
            feeder.join(2.0)
            probe.wait_for_diagnostics(2)
            recs = probe.snapshot()[n0:]
            d1, s1 = probe.status("inference"), probe.status("sync")
    finally:
        stop.set()
        node.stop()
    # stamps are wall-clock ns set by the feeder: stamp -> receive here, ms
    recv_ms = np.array([(r.received_wall_ns - r.stamp_ns) / 1e6 for r in recs]) if recs else np.array([np.nan])
    published = int(d1["inferences"]) - int(d0["inferences"])
    pairs = int(s1["pairs"]) - int(s0["pairs"])
    return {
        "config": cfg_name, "dtype": dtype, "rate_hz": rate, "stride": stride, "seconds": round(w1 - w0, 2),
        "rule": rule, "offset_ms": offset_ms, "min_spacing_ms": float(s1["left.min_spacing_ms"]),
        "spacing_violations": int(s1["left.spacing_violations"]) + int(s1["right.spacing_violations"]),
        "latency_p50_ms": float(d1["latency_ms.p50"]), "latency_p99_ms": float(d1["latency_ms.p99"]),
        "minus_inference_p50_ms": float(d1["latency_minus_inference_ms.p50"]),
        "minus_inference_p99_ms": float(d1["latency_minus_inference_ms.p99"]),
        "stages_ms": {k: {"p50": float(d1[f"stage_ms.{k}.p50"]), "p99": float(d1[f"stage_ms.{k}.p99"])}
                      for k in LATENCY_STAGES},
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
    ap.add_argument("--offset-ms", type=float, default=2.0,
                    help="right glove stamped (and sent) this long after the left, ms (0: simultaneous gloves)")
    ap.add_argument("--rules", nargs="+", choices=sorted(RULES), default=["rate_aware", "next_frame"],
                    help="synchronizer rules to compare (rate_aware: sync.rate_aware true; next_frame: false)")
    ap.add_argument("--jitter-ms", type=float, default=None,
                    help="sync.jitter_ms of the rate-aware rule (default: config/node.yaml's)")
    ap.add_argument("--runtime", default="torch", help="the node's runtime parameter (torch | torch-compile | openvino"
                                                       " | auto)")
    ap.add_argument("--threads", type=int, default=1, help="the node's torch_threads parameter")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    domain = pick_free_domain(120, 232, probe_s=0.5, attempts=6)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-node-") as tmp:
        for cfg in args.configs:
            for dtype in args.dtypes:
                for rate in args.rates:
                    for rule in args.rules:
                        row = run_cell(cfg, dtype, rate, args.stride, args.seconds, args.warmup, Path(tmp), domain,
                                       rule=rule, offset_ms=args.offset_ms, jitter_ms=args.jitter_ms,
                                       runtime=args.runtime, threads=args.threads)
                        row["runtime"], row["threads"] = args.runtime, args.threads
                        rows.append(row)
                        print(json.dumps(row), flush=True)
    hdr = (f"{'config':7} {'dtype':9} {'Hz':>5} {'rule':10} {'lat p50':>8} {'lat p99':>8} {'recv p50':>8} "
           f"{'inf p50':>8} {'inf p99':>8} {'-inf p50':>8} {'-inf p99':>8} {'CPU %':>6} {'due':>5} {'publ':>5} "
           f"{'drop':>5}")
    print(f"\nright glove {args.offset_ms:g} ms after the left; ms; -inf: stamp -> publish minus inference\n" + hdr)
    for r in rows:
        print(f"{r['config']:7} {r['dtype']:9} {r['rate_hz']:5.0f} {r['rule']:10} {r['latency_p50_ms']:8.1f} "
              f"{r['latency_p99_ms']:8.1f} {r['receive_p50_ms']:8.1f} {r['inference_p50_ms']:8.1f} "
              f"{r['inference_p99_ms']:8.1f} {r['minus_inference_p50_ms']:8.1f} {r['minus_inference_p99_ms']:8.1f} "
              f"{r['cpu_pct']:6.1f} {r['windows_due']:5d} {r['published']:5d} {r['dropped_latest_only']:5d}")
    print("\nstages, p50 / p99 ms (biview_touch_ros.ros.diagnostics.LATENCY_STAGES)")
    print(f"{'config':7} {'dtype':9} {'Hz':>5} {'rule':10} " + " ".join(f"{k:>13}" for k in LATENCY_STAGES))
    for r in rows:
        st = r["stages_ms"]
        print(f"{r['config']:7} {r['dtype']:9} {r['rate_hz']:5.0f} {r['rule']:10} "
              + " ".join(f"{st[k]['p50']:6.2f}/{st[k]['p99']:6.2f}" for k in LATENCY_STAGES))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
