"""``biview-touch demo`` end to end (two child processes over DDS) and the simulated glove driver."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.qos import qos_profile_sensor_data
from test_ros_node import make_tiny_checkpoint

from biview_touch_ros.core.resources import config_path
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, pick_free_domain, ros_env, stoppable_child

pytestmark = pytest.mark.ros
BIVIEW = [sys.executable, "-m", "biview_touch_ros.cli"]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_demo.pt", seed=21)


def demo_config(tmp_path: Path) -> tuple[Path, Path]:
    """A demo.yaml whose simulator reads a corpus config copy at a unique path (to find stray children)."""
    corpus = tmp_path / "corpus_demo.yaml"
    shutil.copy(config_path("corpus_small.yaml"), corpus)
    doc = yaml.safe_load(config_path("demo.yaml").read_text())
    doc["sim_parameters"]["corpus_config"] = str(corpus)
    doc["startup_timeout_s"] = 120.0
    cfg = tmp_path / "demo.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    # corpus_small extends corpus_train by file name: keep it resolvable next to the copy
    shutil.copy(config_path("corpus_train.yaml"), tmp_path / "corpus_train.yaml")
    return cfg, corpus


def strays(*markers: Path) -> list[str]:
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if any(str(m) in line for m in markers) and "ps -eo" not in line]


@pytest.mark.slow
def test_demo_runs_prints_summary_and_cleans_up(tiny_ckpt: Path, tmp_path: Path) -> None:
    cfg, corpus = demo_config(tmp_path)
    res = subprocess.run([*BIVIEW, "demo", "--duration", "4", "--model", str(tiny_ckpt), "--config", str(cfg),
                          "--no-live"], capture_output=True, text=True, timeout=240, env=dict(os.environ))
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    assert "BiView-Touch demo summary" in out
    for key in ("frames received", "inferences", "latency", "phase agreement", "sessions played"):
        assert key in out, key
    inferences = int(out.split("inferences")[-1].split("published")[0])
    assert inferences > 10  # ~4 s at 60 Hz, stride 5
    assert "block_handover" in out  # the simulator announced its session
    assert strays(tiny_ckpt, corpus) == []


@pytest.mark.slow
def test_demo_ctrl_c_stops_children(tiny_ckpt: Path, tmp_path: Path) -> None:
    cfg, corpus = demo_config(tmp_path)
    proc = subprocess.Popen([*BIVIEW, "demo", "--duration", "60", "--model", str(tiny_ckpt), "--config", str(cfg),
                             "--no-live"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=stoppable_child)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:  # wait for the first live status line
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("inputs"):
                break
        assert any(ln.startswith("inputs") for ln in lines), "".join(lines)
        signals = [ln.strip() for ln in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                   if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))]  # named if the SIGINT is lost
        proc.send_signal(signal.SIGINT)
        try:
            rest, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"demo still running 60 s after SIGINT; its signal state when sent: {signals}")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest
    assert "BiView-Touch demo summary" in rest and "interrupted" in rest
    assert strays(tiny_ckpt, corpus) == []


def test_demo_without_model_says_how_to_get_one(tmp_path: Path) -> None:
    res = subprocess.run([*BIVIEW, "demo", "--model", str(tmp_path / "none.pt")], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2 and "model checkpoint not found" in res.stderr


def test_free_domain_skips_a_busy_one(ros_domain_id: int) -> None:
    busy = ros_domain_id
    with GraphProbe(busy, name="someone_else"):
        with pytest.raises(RuntimeError, match="no free ROS_DOMAIN_ID"):
            pick_free_domain(busy, busy, probe_s=1.5, attempts=1)
        free = pick_free_domain(busy, busy + 1, probe_s=1.5, attempts=2, seed=0)
    assert free == busy + 1


def test_glove_sim_publishes_corpus_signals_and_ground_truth(ros_domain_id: int, tmp_path: Path) -> None:
    sim = ManagedProcess([*executable("glove_sim_node"), "--ros-args", "-p", "publish_force:=true",
                          "-p", "tasks:=bar_lift"], ros_env(ros_domain_id), tmp_path / "sim.log", "sim")
    try:
        with GraphProbe(ros_domain_id, qos=qos_profile_sensor_data, sim_fqn="/glove_sim_node") as probe:
            from sensor_msgs.msg import Image

            frames: list[Image] = []
            probe.node.create_subscription(Image, "/left/taxels", frames.append, qos_profile_sensor_data)
            forces: list[Image] = []
            probe.node.create_subscription(Image, "/right/force", forces.append, qos_profile_sensor_data)
            assert probe.wait_for(lambda: len(frames) > 60, 60.0), sim.output()
            n0, t0 = len(frames), time.monotonic()
            time.sleep(2.0)
            rate = (len(frames) - n0) / (time.monotonic() - t0)
            assert 50.0 < rate < 70.0, rate  # 60 Hz minus the corpus's simulated drops
            msg = frames[-1]
            assert (msg.encoding, msg.height, msg.width, msg.header.frame_id) == ("32FC1", 1, 290, "left_glove")
            values = np.frombuffer(msg.data, np.float32)
            assert np.isfinite(values).all() and values.min() >= 0.0
            assert len(forces) > 60
            assert probe.wait_for(lambda: len(probe.ground_truth["left"]) > 100, 10.0)
            gt = list(probe.ground_truth["left"].values())[-1]
            assert set(gt) == {"left/phase", "left/contact", "left/force"}
            assert gt["left/phase"] in range(6) and gt["left/contact"] in (0.0, 1.0)
            assert probe.sessions and probe.sessions[0]["task"] == "bar_lift"
            assert json.dumps(probe.sessions[0])  # JSON-able session description
    finally:
        rc = sim.stop()
    assert rc == 0, sim.output()  # SIGINT: a clean exit
    assert "session S" in sim.output()
