"""bag_player over real DDS (/clock, rate, offset, duration, loop, remap, raw bytes) and online/offline parity.

Parity: a corpus bag played into the inference node (use_sim_time, /clock from the player) gives
the same predictions, at the same stamps, as ``biview-touch replay`` on the same bag.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from test_ros_node import make_tiny_checkpoint

from biview_touch_ros.data.bagio import open_bag
from biview_touch_ros.data.corpus.generate import generate_corpus
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.messages import stamp_to_ns
from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.train.replay import replay_bag

pytestmark = pytest.mark.ros
LEFT, RIGHT = "/glove/left/taxels", "/glove/right/taxels"


@pytest.fixture(scope="module")
def corpus_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    res = generate_corpus("corpus_small.yaml", out, tasks=["block_handover"], progress=False)
    return out / res.manifest["sessions"][0]["bag"]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_play.pt", seed=11)


class Listener:
    """A raw-bytes recorder of some topics plus /clock, spinning on its own thread."""

    def __init__(self, domain_id: int, topics: list[str]) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("listener", context=self.context)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.raw: dict[str, list[bytes]] = {t: [] for t in topics}
        self.clock: list[int] = []
        for t in topics:
            self.node.create_subscription(Image, t, lambda m, t=t: self.raw[t].append(m), qos, raw=True)
        self.node.create_subscription(Clock, "/clock", lambda m: self.clock.append(stamp_to_ns(m.clock)), qos)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutdown race
                return

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self.thread.join(2.0)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[list[ManagedProcess]]:
    started: list[ManagedProcess] = []
    try:
        yield started
    finally:
        for p in started:
            p.stop()


def start(procs: list[ManagedProcess], name: str, args: list[str], domain: int, log: Path) -> ManagedProcess:
    p = ManagedProcess([*executable(name), *args], ros_env(domain), log, name)
    procs.append(p)
    return p


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def bag_payloads(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    with open_bag(bag) as b:
        return [(t, bytes(d)) for _, t, d in b.messages([topic])]


def test_player_raw_bytes_clock_offset_duration_remap(corpus_bag: Path, procs, ros_domain_id: int,
                                                       tmp_path: Path) -> None:
    lis = Listener(ros_domain_id, ["/my/left", RIGHT])
    try:
        play = start(procs, "bag_player", [str(corpus_bag), "--rate", "2", "--start-offset", "2", "--duration", "3",
                                           "--remap", f"{LEFT}:=/my/left", "--topics", LEFT, RIGHT,
                                           "--wait-for-subscribers", "1"], ros_domain_id, tmp_path / "play.log")
        t0 = time.monotonic()
        assert play.wait(60) == 0, play.output()
        wall = time.monotonic() - t0
        time.sleep(0.3)
    finally:
        lis.close()
    rec = bag_payloads(corpus_bag, LEFT)
    start_ns = open_bag(corpus_bag).info.start_ns + 2_000_000_000
    want = [d for t, d in rec if start_ns <= t <= start_ns + 3_000_000_000]
    assert lis.raw["/my/left"] == want  # byte-identical republication, remapped, offset and duration applied
    assert len(lis.raw[RIGHT]) == pytest.approx(len(want), abs=3)
    assert 1.2 < wall < 10.0  # 3 s of bag at rate 2 (+ start-up)
    clk = np.asarray(lis.clock)
    assert clk.size > 50 and np.all(np.diff(clk) >= 0)
    assert start_ns <= clk[0] and clk[-1] <= start_ns + 3_000_000_000


def test_player_loop_jumps_back(corpus_bag: Path, procs, ros_domain_id: int, tmp_path: Path) -> None:
    lis = Listener(ros_domain_id, [LEFT])
    try:
        play = start(procs, "bag_player", [str(corpus_bag), "--rate", "4", "--duration", "1", "--loop", "--topics",
                                           LEFT, "--wait-for-subscribers", "1"], ros_domain_id, tmp_path / "p.log")
        assert wait_until(lambda: len(lis.raw[LEFT]) > 150, 30.0), play.output()
        play.stop()
    finally:
        lis.close()
    clk = np.asarray(lis.clock)
    assert (np.diff(clk) < -500_000_000).sum() >= 1  # time went back to the start at least once
    assert play.poll() == 0


def test_player_errors_are_clear(corpus_bag: Path, procs, ros_domain_id: int, tmp_path: Path) -> None:
    p = start(procs, "bag_player", [str(corpus_bag), "--topics", "/nope"], ros_domain_id, tmp_path / "e1.log")
    assert p.wait(60) == 2
    assert "/nope" in p.output() and LEFT in p.output()
    p = start(procs, "bag_player", [str(corpus_bag), "--remap", "nonsense"], ros_domain_id, tmp_path / "e2.log")
    assert p.wait(60) == 2 and "FROM:=TO" in p.output()
    p = start(procs, "bag_player", [str(tmp_path / "missing_bag")], ros_domain_id, tmp_path / "e3.log")
    assert p.wait(60) == 2 and "bag not found" in p.output()


@pytest.mark.slow
def test_online_predictions_equal_offline_replay(corpus_bag: Path, tiny_ckpt: Path, procs, ros_domain_id: int,
                                                 tmp_path: Path) -> None:
    node = start(procs, "inference_node", [
        "--ros-args", "-p", f"model_path:={tiny_ckpt}", "-p", "use_sim_time:=true", "-p", "qos.profile:=reliable",
        "-p", "qos.depth:=200", "-p", "markers.enabled:=false", "-r", f"left/taxels:={LEFT}",
        "-r", f"right/taxels:={RIGHT}"], ros_domain_id, tmp_path / "node.log")
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    with GraphProbe(ros_domain_id, qos=qos) as probe:
        assert probe.wait_for(lambda: probe.diagnostics_count > 0 and probe.node.count_subscribers(LEFT) > 0
                              and probe.node.count_publishers("/inference_node/prediction") > 0, 60.0), node.output()
        time.sleep(0.3)
        play = start(procs, "bag_player", [str(corpus_bag), "--duration", "6", "--topics", LEFT, RIGHT,
                                           "--wait-for-subscribers", "1"], ros_domain_id, tmp_path / "play.log")
        assert play.wait(60) == 0, play.output()
        time.sleep(1.0)
        online = probe.snapshot()
        dropped = int(probe.status("inference").get("window_dropped_latest_only", "0"))

    offline = replay_bag(corpus_bag, tmp_path / "replay", Predictor.from_checkpoint(tiny_ckpt),
                         StreamSettings.from_node_config())
    index = {int(s): i for i, s in enumerate(offline.stamps_ns)}
    start_ns = open_bag(corpus_bag).info.start_ns
    expected = [s for s in index if s <= start_ns + 6_000_000_000]
    assert len(online) + dropped >= len(expected) - 1
    assert len(online) >= 0.9 * len(expected), f"node kept up with only {len(online)}/{len(expected)} windows"
    for rec in online:
        assert rec.stamp_ns in index, "an online window ends at a stamp the replay never produced"
        got = np.array([rec.values[n] for n in offline.names])
        np.testing.assert_allclose(got, offline.values[index[rec.stamp_ns]], rtol=1e-4, atol=1e-5)
