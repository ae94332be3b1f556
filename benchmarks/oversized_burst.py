"""The inference node's memory around a burst of oversized messages, over real DDS (prints figures, asserts nothing).

Starts ``inference_node`` (a freshly initialized checkpoint of ``--config``, ``float32_multiarray``
input, ``--qos`` profile and depth: node.yaml's unless given), feeds both gloves normal frames at
60 Hz, reads the node process's RSS (``/proc/<pid>/status`` VmRSS) once it settled, then sends
``--count`` messages of ``--values`` float32 values each (alternating gloves, as fast as DDS takes
them) while sampling the RSS every 10 ms, then normal frames again for ``--settle`` s. Prints the RSS
before, at the peak and after, the growth kept (after - before), the node's ``oversized`` drop
counts and whether predictions resumed.

Usage::

    .venv/bin/python benchmarks/oversized_burst.py [--count 60] [--values 10000000] [--qos reliable]
        [--depth N] [--config tiny] [--settle 5] [--domain ID] [--json out.json]
"""

from __future__ import annotations

import argparse
import array
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from std_msgs.msg import Float32MultiArray

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model import ModelConfig
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, pick_free_domain, ros_env
from biview_touch_ros.serving.bench import build_predictor
from biview_touch_ros.serving.checkpoint import save_checkpoint

KIND = "float32_multiarray"


def rss_mb(pid: int) -> float:
    """Resident set size of a process (MB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class RssSampler:
    """Samples a process's RSS every ``period_s`` on a thread; :attr:`peak` (MB)."""

    def __init__(self, pid: int, period_s: float = 0.01) -> None:
        self.pid, self.period_s, self.peak = pid, period_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_mb(self.pid))
            time.sleep(self.period_s)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join(2.0)
        return self.peak


def feed_normal(probe: GraphProbe, seconds: float, channels: int, seed: int) -> None:
    """Both gloves, random 0..1 frames at 60 Hz for ``seconds``."""
    n = int(seconds * 60)
    rng = np.random.default_rng(seed)
    left, right = rng.random((n, channels), dtype=np.float32), rng.random((n, channels), dtype=np.float32)
    probe.publish_pairs(left, right, np.zeros(n, np.int64), rate_hz=60.0, input_type=KIND)


def oversized_message(values: int) -> Float32MultiArray:
    """One Float32MultiArray of ``values`` zeros (built without a Python list)."""
    msg = Float32MultiArray()
    msg.data = array.array("f", bytes(4 * values))
    return msg


def make_checkpoint(cfg_name: str, workdir: Path) -> Path:
    layout = HandLayout.default()
    ckpt = workdir / f"{cfg_name}.pt"
    pred = build_predictor(ModelConfig.load(cfg_name), layout, "float32")
    save_checkpoint(ckpt, pred.model, layout, pred.heads, provenance={"command": "oversized_burst (random init)"})
    return ckpt


def run(args: argparse.Namespace, workdir: Path) -> dict:
    """One measurement; its figures."""
    channels = HandLayout.default().num_taxels
    ckpt = make_checkpoint(args.config, workdir)
    domain = args.domain if args.domain >= 0 else pick_free_domain(120, 232, probe_s=0.5, attempts=6)
    qos = ["-p", f"qos.profile:={args.qos}", *(["-p", f"qos.depth:={args.depth}"] if args.depth else [])]
    node = ManagedProcess([*executable("inference_node"), "--ros-args", "-p", f"model_path:={ckpt}",
                           "-p", f"input_type:={KIND}", "-p", "diagnostics.period_s:=0.5", *qos],
                          ros_env(domain), workdir / "node.log", "inference_node")
    try:
        with GraphProbe(domain) as probe:
            if not probe.wait_for_node(timeout=180.0, input_type=KIND):
                raise RuntimeError(f"node did not start:\n{node.output()}")
            feed_normal(probe, 3.0, channels, seed=0)
            time.sleep(1.0)
            before = rss_mb(node.pid)
            sampler = RssSampler(node.pid)
            msg = oversized_message(args.values)
            pubs = [probe.publisher(s, KIND) for s in ("left", "right")]
            t0 = time.monotonic()
            for i in range(args.count):
                pubs[i % 2].publish(msg)
            burst_s = time.monotonic() - t0
            del msg
            time.sleep(1.0)
            n0 = len(probe.snapshot())
            feed_normal(probe, args.settle, channels, seed=1)
            time.sleep(1.0)
            peak, after = sampler.stop(), rss_mb(node.pid)
            probe.wait_for_diagnostics(2)
            inputs = probe.status("inputs")
            resumed = len(probe.snapshot()) - n0
    finally:
        node.stop()
    oversized = {s: int(inputs.get(f"{s}.dropped.oversized", "0")) for s in ("left", "right")}
    return {"config": args.config, "qos": args.qos, "depth": args.depth or "node.yaml", "count": args.count,
            "values": args.values, "message_mb": round(4 * args.values / 2**20, 1), "burst_s": round(burst_s, 2),
            "rss_before_mb": round(before, 1), "rss_peak_mb": round(peak, 1), "rss_after_mb": round(after, 1),
            "kept_mb": round(after - before, 1), "oversized_dropped": oversized,
            "predictions_after_burst": resumed}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=60, help="oversized messages sent")
    ap.add_argument("--values", type=int, default=10_000_000, help="float32 values per oversized message")
    ap.add_argument("--qos", choices=("reliable", "sensor_data"), default="reliable")
    ap.add_argument("--depth", type=int, default=0, help="qos.depth (0: node.yaml's)")
    ap.add_argument("--config", default="tiny", help="model config of the random checkpoint")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds of normal frames after the burst")
    ap.add_argument("--domain", type=int, default=-1, help="ROS_DOMAIN_ID (-1: a free one in 120..232)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="oversized_burst_") as tmp:
        res = run(args, Path(tmp))
    print(" ".join(f"{k}={v}" for k, v in res.items()))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
