"""The live browser view (``biview-touch view``): state, server, and the page in a real headless Chromium.

Unit parts (no DDS): the geometry of every shipped layout, the state's phase / staleness / history,
the server with a client that never reads. Real parts: the inference node (tiny checkpoint) fed by
this process, ``view_node`` as a child process, Chromium over the DevTools protocol
(``headless_chromium.py``); and ``biview-touch demo --view PORT`` end to end.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from headless_chromium import Browser, ensure_chromium
from test_foxglove_layout import block_domain
from test_ros_demo import demo_config, strays
from test_ros_node import make_tiny_checkpoint

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.vocab import PHASE_CLASSES
from biview_touch_ros.ros.processes import stoppable_child
from biview_touch_ros.ros.view_server import ViewServer
from biview_touch_ros.ros.view_state import ViewSettings, ViewState, layout_geometry

BIVIEW = [sys.executable, "-m", "biview_touch_ros.cli"]
LAYOUTS = ["hand_layout.yaml", "layouts/pads_20.yaml", "layouts/grid_32x32_548.yaml"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(url: str, timeout: float = 5.0) -> dict:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def inside(point: np.ndarray, polygon: np.ndarray) -> bool:
    """Ray casting: is ``point`` inside the closed ``polygon``?"""
    x, y = point
    hit = False
    for (x0, y0), (x1, y1) in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            hit = not hit
    return hit


# --------------------------------------------------------------------------------------------- no DDS


@pytest.mark.parametrize("name", LAYOUTS)
def test_geometry_draws_every_taxel_inside_its_region_outline(name: str) -> None:
    layout = HandLayout.from_file(config_path(name))
    geo = layout_geometry(layout)
    json.dumps(geo, allow_nan=False)
    assert geo["num_taxels"] == layout.num_taxels == len(geo["coordinates"])
    assert [r["name"] for r in geo["regions"]] == list(layout.region_names)
    coords = np.asarray(geo["coordinates"])
    (lo, hi) = np.asarray(geo["bounds"])
    assert (coords >= lo).all() and (coords <= hi).all()
    assert geo["radius"] > 0
    for k, reg in enumerate(geo["regions"]):
        outline = np.asarray(reg["outline"])
        assert len(outline) >= 3, reg["name"]
        for i in layout.taxels_of_region(k):
            assert inside(coords[i], outline), (name, reg["name"], i)


def _settings(**over) -> ViewSettings:
    cfg = ViewSettings.load()
    return ViewSettings.from_dict({**cfg.to_dict(), **over}, "test")


def _prediction(hand_phase: dict[str, int], contact: float = 0.7) -> dict[str, float]:
    values = {}
    for hand, k in hand_phase.items():
        probs = np.full(6, 0.04)
        probs[k] = 0.8
        values.update({f"{hand}/phase/{c}": float(p) for c, p in zip(PHASE_CLASSES, probs, strict=True)})
        values.update({f"{hand}/contact": contact, f"{hand}/transition/500ms": 0.2, f"{hand}/force": 1.5,
                       f"status/{hand}_stale": 0.0})
    return values


def test_state_names_the_phase_flags_a_silent_glove_and_bounds_its_history(layout: HandLayout) -> None:
    state = ViewState(_settings(stale_timeout_s=0.5, history_s=2.0), layout)
    frame = np.linspace(0, 1, layout.num_taxels, dtype=np.float32)
    for i in range(50):  # 5 s of predictions at 10 Hz, both gloves live
        t = i * 0.1
        state.on_frame("left", frame, t)
        state.on_frame("right", frame, t)
        state.on_prediction(_prediction({"left": 2, "right": 4}, contact=i / 50), 10**18 + i, t, 3.0)
    snap = state.snapshot(4.95)
    json.dumps(snap, allow_nan=False)
    assert snap["hands"]["left"]["phase"] == "onset" and snap["hands"]["right"]["phase"] == "unloading"
    assert snap["hands"]["left"]["phase_probs"]["onset"] == pytest.approx(0.8)
    assert snap["hands"]["left"]["transition"] == {"500ms": 0.2}
    assert len(snap["hands"]["left"]["taxels"]) == layout.num_taxels
    assert not snap["hands"]["left"]["stale"] and not snap["prediction"]["stale"]
    assert snap["prediction"]["rate_hz"] == pytest.approx(10.0, rel=0.15)
    hist = snap["history"]
    assert min(hist["t"]) >= -2.0 and len(hist["t"]) <= 21  # history_s = 2 s at 10 Hz
    assert hist["series"]["left/contact"][-1] == pytest.approx(49 / 50)
    state.on_frame("right", frame, 5.5)  # the left glove goes silent
    snap = state.snapshot(5.6)
    assert snap["hands"]["left"]["stale"] and snap["hands"]["left"]["frame_age_s"] == pytest.approx(0.7)
    assert not snap["hands"]["right"]["stale"]
    assert snap["prediction"]["stale"]
    state.on_frame_error("left", "left glove: image width is 3 taxels, expected 290")
    assert state.snapshot(5.6)["hands"]["left"]["errors"] == 1


def test_state_keeps_only_the_inference_nodes_diagnostics(layout: HandLayout) -> None:
    state = ViewState(_settings(), layout)
    state.on_diagnostics({"other_node: inputs": {"level": 2, "message": "x"}}, 1.0)
    assert state.snapshot(1.0)["node"]["level_name"] == "STALE"  # nothing of the inference node yet
    state.on_diagnostics({"inference_node: inference": {"level": 1, "message": "reload refused",
                                                        "latency_ms.p50": "4.5", "model_id": "m"},
                          "inference_node: inputs": {"level": 0, "message": "ok"}}, 2.0)
    state.on_model_info({"runtime": {"name": "openvino", "dtype": "bfloat16"}})
    node = state.snapshot(2.5)["node"]
    assert node["level_name"] == "WARN" and node["latency_ms"]["p50"] == 4.5 and node["model_id"] == "m"
    assert [s["name"] for s in node["statuses"]] == ["inference", "inputs"]
    assert node["runtime"] == "openvino bfloat16"
    assert state.snapshot(2.0 + 10.0)["node"]["level_name"] == "STALE"  # /diagnostics silent for 10 s


class _Reader(threading.Thread):
    """Reads an event stream and counts its ``data:`` lines."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.count, self.last = url, 0, b""
        self.resp = urllib.request.urlopen(url, timeout=10)
        self.start()

    def run(self) -> None:
        try:
            for line in self.resp:
                if line.startswith(b"data: "):
                    self.count += 1
                    self.last = line
        except OSError:
            pass


def _blocked_client(port: int) -> socket.socket:
    """An event-stream client that never reads (a tiny receive buffer, so the server's sends block soon)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    return s


def test_server_a_client_that_never_reads_is_dropped_and_delays_no_one() -> None:
    big = {"seq": 0, "blob": "x" * 200_000}  # 200 kB per push: a non-reading client's buffers fill at once

    def state() -> dict:
        big["seq"] += 1
        return big

    server = ViewServer("127.0.0.1", 0, state, {"regions": []}, push_rate_hz=20.0, send_timeout_s=0.5,
                        max_clients=3).start()
    try:
        base = f"http://127.0.0.1:{server.port}"
        blocked = [_blocked_client(server.port) for _ in range(2)]
        reader = _Reader(f"{base}/events")
        t0 = time.monotonic()
        time.sleep(2.0)
        rate = reader.count / (time.monotonic() - t0)
        assert rate >= 10.0, rate  # the reading client got >= 10 pushes/s while two others never read
        assert server.stats["dropped_clients"] == 2, server.stats  # both dropped after send_timeout_s
        assert server.stats["push_ms_max"] < 200.0, server.stats  # a push never waited on a socket
        assert get_json(f"{base}/state")["seq"] > 0
        extra = [urllib.request.urlopen(f"{base}/events", timeout=5) for _ in range(2)]  # 2 of 3 streams
        with pytest.raises(urllib.error.HTTPError, match="503"):
            urllib.request.urlopen(f"{base}/events", timeout=5)
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(f"{base}/nothing", timeout=5)
        for r in extra:
            r.close()
        for s in blocked:
            s.close()
    finally:
        server.close()


# --------------------------------------------------------------------------------------------- real parts

@pytest.fixture(scope="module")
def chromium() -> str:
    path, why = ensure_chromium()
    if path is None:
        pytest.skip(f"no headless browser: {why}")
    return path


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_view.pt", seed=29)


class Feeder(threading.Thread):
    """Both gloves at 60 Hz from this process (a moving pressure blob); ``paused`` silences a glove."""

    def __init__(self, probe, num_taxels: int) -> None:
        super().__init__(daemon=True)
        self.probe, self.C = probe, num_taxels
        self.paused: set[str] = set()
        self.stop = threading.Event()
        self.start()

    def run(self) -> None:
        i, t0 = 0, time.monotonic()
        idx = np.arange(self.C)
        while not self.stop.is_set():
            stamp = time.time_ns()
            centre = (i * 2) % self.C
            frame = np.exp(-((idx - centre) ** 2) / 200.0).astype(np.float32)
            for side in ("left", "right"):
                if side not in self.paused:
                    self.probe.publish_frame(side, frame, stamp)
            i += 1
            time.sleep(max(0.0, t0 + i / 60.0 - time.monotonic()))


@pytest.fixture(scope="module")
def live(tiny_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    """inference_node (tiny model) + view_node as children, both gloves fed from here, on a domain of its own."""
    from biview_touch_ros.ros.graph_probe import GraphProbe
    from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env

    domain = block_domain(0)  # the last id of this worker's block
    logs = tmp_path_factory.mktemp("view_live")
    port = free_port()
    env = ros_env(domain)
    node = ManagedProcess([*executable("inference_node"), "--ros-args", "-p", f"model_path:={tiny_ckpt}",
                           "-p", "stale.timeout_s:=0.5"], env, logs / "node.log", "inference_node")
    view = ManagedProcess([*executable("view_node"), "--port", str(port)], env, logs / "view.log", "view_node")
    probe = GraphProbe(domain)
    feeder = None
    try:
        if not probe.wait_for_node(timeout=90.0):
            pytest.fail(f"node did not come up:\n{node.output()}\n{view.output()}")
        feeder = Feeder(probe, HandLayout.default().num_taxels)
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                st = get_json(f"{base}/state")
                if st["hands"]["left"]["phase"] and st["hands"]["right"]["phase"] and st["node"]["level"] < 3:
                    break
            except OSError:
                pass
            assert view.poll() is None, view.output()
            time.sleep(0.2)
        else:
            pytest.fail(f"the view shows no predictions:\n{view.output()}\n{node.output()}")
        yield {"base": base, "probe": probe, "feeder": feeder, "node": node, "view": view}
    finally:
        if feeder is not None:
            feeder.stop.set()
            feeder.join(2.0)
        probe.close()
        view.stop()
        node.stop()


def _distinct_colours(png: bytes) -> int:
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    return len(img.getcolors(maxcolors=1 << 20) or [])


PAGE = ("(() => { const t = (id) => (document.getElementById(id) || {}).textContent;"
        " const h = (id) => document.getElementById(id);"
        " return {left: t('phase-left'), right: t('phase-right'), conn: t('conn'), level: t('node-level'),"
        " staleLeft: h('hand-left') && h('hand-left').dataset.stale, staleRight: h('hand-right') &&"
        " h('hand-right').dataset.stale, diag: document.querySelectorAll('#diag-rows tr').length}; })()")

#: both hands show a phase by name and the page is live
SHOWS_BOTH = (f"(() => {{ const p = {PAGE}, names = {json.dumps(list(PHASE_CLASSES))}; "
              "return names.includes(p.left) && names.includes(p.right) && p.conn === 'live' && p; })()")


@pytest.mark.slow
@pytest.mark.ros
def test_page_in_chromium_shows_both_hands_updates_and_flags_a_stalled_glove(live: dict, chromium: str) -> None:
    base, feeder = live["base"], live["feeder"]
    a = get_json(f"{base}/state")
    time.sleep(0.5)
    b = get_json(f"{base}/state")
    assert b["seq"] > a["seq"] and b["prediction"]["count"] > a["prediction"]["count"]  # /state changes
    assert b["hands"]["left"]["taxels"] != a["hands"]["left"]["taxels"]
    reader = _Reader(f"{base}/events")
    time.sleep(1.0)
    assert reader.count >= 10, reader.count  # >= 10 pushes per second
    with Browser(chromium, 1280, 860) as browser:
        page = browser.open(base + "/")
        ok = page.wait_for(SHOWS_BOTH, 20.0)
        dom = page.evaluate(PAGE)
        assert ok, dom
        assert dom["staleLeft"] == "false" and dom["staleRight"] == "false" and dom["diag"] >= 4, dom
        png = page.screenshot()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and _distinct_colours(png) > 50
        feeder.paused.add("left")  # the left glove stalls
        try:
            stale = page.wait_for(f"{PAGE}.staleLeft === 'true'", 10.0)
            dom = page.evaluate(PAGE)
            st = get_json(f"{base}/state")
        finally:
            feeder.paused.clear()
        assert stale, dom
        assert dom["staleRight"] == "false" and dom["conn"] == "live", dom
        assert st["hands"]["left"]["stale"] and not st["hands"]["right"]["stale"]
        assert page.evaluate("document.getElementById('stale-left').hidden") is False
        assert page.wait_for(f"{PAGE}.staleLeft === 'false'", 10.0)  # back when the glove is


def _delays_ms(probe, seconds: float) -> np.ndarray:
    """stamp -> receive here (ms) of the predictions of the next ``seconds``."""
    n0 = len(probe.snapshot())
    time.sleep(seconds)
    recs = probe.snapshot()[n0:]
    return np.array([(r.received_wall_ns - r.stamp_ns) / 1e6 for r in recs])


@pytest.mark.slow
@pytest.mark.ros
def test_a_browser_that_never_reads_does_not_delay_predictions(live: dict) -> None:
    base, probe = live["base"], live["probe"]
    port = int(base.rsplit(":", 1)[1])
    n0 = len(probe.snapshot())  # predictions flowing again (an earlier test stalled a glove: windows refill)
    assert probe.wait_for(lambda: len(probe.snapshot()) > n0 + 5, 15.0)
    reader = _Reader(f"{base}/events")
    before = _delays_ms(probe, 3.0)
    blocked = [_blocked_client(port) for _ in range(4)]
    try:
        during = _delays_ms(probe, 4.0)
        pushes = reader.count
        st = get_json(f"{base}/state")
    finally:
        for s in blocked:
            s.close()
    p50 = (float(np.median(before)), float(np.median(during)))
    p99 = (float(np.percentile(before, 99)), float(np.percentile(during, 99)))
    print(f"stamp -> receive p50 {p50[0]:.1f} -> {p50[1]:.1f} ms, p99 {p99[0]:.1f} -> {p99[1]:.1f} ms "
          f"({len(before)} / {len(during)} predictions) without / with 4 never-reading clients; "
          f"server {st['server']}")
    assert len(before) > 10 and len(during) / 4.0 > 0.7 * len(before) / 3.0
    assert p50[1] < max(3.0 * p50[0], p50[0] + 50.0), (p50, p99)  # generous: a 2-core machine shared by tests
    assert st["server"]["dropped_clients"] >= 1 or st["server"]["replaced"] > 0, st["server"]
    assert pushes > 0 and reader.is_alive()


@pytest.mark.slow
@pytest.mark.ros
def test_demo_view_shows_both_gloves_in_chromium(tiny_ckpt: Path, tmp_path: Path, chromium: str) -> None:
    cfg, corpus = demo_config(tmp_path)
    port = free_port()
    proc = subprocess.Popen([*BIVIEW, "demo", "--view", str(port), "--duration", "60", "--model", str(tiny_ckpt),
                             "--config", str(cfg), "--no-live"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=dict(os.environ), start_new_session=True,
                            preexec_fn=stoppable_child)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 120.0
        st: dict = {}
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                st = get_json(f"{base}/state")
                if st["hands"]["left"]["phase"] and st["hands"]["right"]["phase"]:
                    break
            except OSError:
                pass
            time.sleep(0.3)
        assert st.get("hands", {}).get("right", {}).get("phase"), (proc.poll(), st)
        with Browser(chromium, 1280, 860) as browser:
            page = browser.open(base + "/")
            dom = page.wait_for(SHOWS_BOTH, 20.0)
            assert dom, page.evaluate(PAGE)
            assert _distinct_colours(page.screenshot()) > 50
        assert st["hands"]["left"]["frames"] > 0 and st["hands"]["right"]["frames"] > 0
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, out
    assert f"live view: http://127.0.0.1:{port}/" in out
    assert strays(tiny_ckpt, corpus) == []


def test_view_refuses_a_busy_port_and_a_bad_setting_with_the_reason(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = subprocess.run([*BIVIEW, "view", "--port", str(port)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and f"cannot serve the view on 127.0.0.1:{port}" in res.stderr, res.stderr
    res = subprocess.run([*BIVIEW, "view", "--port", "70000"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "port" in res.stderr and "70000" in res.stderr, res.stderr


@pytest.mark.slow
@pytest.mark.ros
def test_a_20_pad_glove_draws_in_chromium_and_a_bad_frame_is_counted(tmp_path: Path, chromium: str) -> None:
    import yaml

    from biview_touch_ros.ros.graph_probe import GraphProbe
    from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env

    cfg = yaml.safe_load(config_path("view.yaml").read_text())
    cfg["layout_path"] = str(config_path("layouts/pads_20.yaml"))
    (tmp_path / "view.yaml").write_text(yaml.safe_dump(cfg))
    domain, port = block_domain(2), free_port()
    view = ManagedProcess([*executable("view_node"), "--port", str(port), "--config", str(tmp_path / "view.yaml")],
                          ros_env(domain), tmp_path / "view.log", "view_node")
    base = f"http://127.0.0.1:{port}"
    try:
        with GraphProbe(domain) as probe:
            pubs = [probe.publisher(s) for s in ("left", "right")]
            assert probe.wait_for(lambda: all(p.get_subscription_count() for p in pubs), 30.0), view.output()
            time.sleep(0.5)  # best effort: let the match settle before the first message
            frame = np.linspace(0.0, 1.0, 20, dtype=np.float32)
            for i in range(60):
                if i % 20 == 0:
                    probe.publish_frame("left", np.zeros(3, np.float32), time.time_ns())  # the wrong width: counted
                for side in ("left", "right"):
                    probe.publish_frame(side, frame, time.time_ns())
                time.sleep(1 / 60)
            probe.wait_for(lambda: get_json(f"{base}/state")["hands"]["left"]["errors"] >= 1, 10.0)
            st = get_json(f"{base}/state")
            assert st["hands"]["left"]["errors"] >= 1 and st["hands"]["left"]["frames"] > 0, st["hands"]["left"]
            assert st["num_taxels"] == 20 and st["hands"]["right"]["taxels"] == pytest.approx(frame.tolist(), abs=1e-3)
            assert "expected 20" in st["hands"]["left"]["last_error"]
            assert st["node"]["level_name"] == "STALE" and st["hands"]["left"]["phase"] is None  # no inference node
            with Browser(chromium, 1280, 860) as browser:
                page = browser.open(base + "/")
                assert page.wait_for("(document.getElementById('phase-left') || {}).textContent === "
                                     "'(no prediction yet)'", 20.0)
                assert page.evaluate("fetch('layout').then((r) => r.json()).then((l) => l.coordinates.length)") == 20
                info = page.evaluate("document.querySelector('#hand-left .glove-info').textContent")
                assert " undecodable (last: left glove: image width is 3 taxels" in info, info
                assert _distinct_colours(page.screenshot()) > 30
    finally:
        view.stop()
