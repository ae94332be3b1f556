"""Bring your own glove, end to end (README "Bring your own glove"): the whole chain a user runs.

A non-default layout (the 20-pad glove, built by ``biview-touch layout`` from
``config/layouts/pads_20.csv``), a calibration file (20 wiring channels in a permuted wiring
order, a 12-bit ADC in a UInt16, the example's power law), "recorded driver bags" whose taxel
topics are headerless ``std_msgs/msg/UInt16MultiArray`` counts at 200 Hz, then ``windows
--layout --calibration --resample`` -> ``pretrain`` (tiny) -> ``probe --export`` -> ``replay``
-> ``inference_node`` (``input_type:=uint16_multiarray``, ``resample:=true``, ``use_sim_time``)
fed by ``bag_player``. Each step's wall time is printed (``-s`` shows it).

The recorded bags: the synthetic corpus (``biview-touch corpus``, overlay ``corpus.layout`` =
the built layout, ``glove.rate_hz: 200``) with each glove Image topic replaced by
``GloveCalibration.to_raw`` of its readings (counts in wiring order), written at the Image's
recorded *log* time (what ``ros2 bag record`` stores for a headerless driver: the receive time);
force and pose topics and the session metadata are copied unchanged. The conversion lives here,
not in the package: a user with a glove records real bags, and one without can feed the node raw
counts live with ``glove_sim_node`` (``input_type: uint16_multiarray``, ``calibration_path``).

What the node-vs-replay check compares, and why it is not bit-for-bit by construction:

* Headerless frames carry no sample time. ``replay`` stamps them with the bag's log time; the node
  stamps them on arrival with its clock, which under ``use_sim_time`` is the player's ``/clock``.
  The player publishes ``/clock`` = the message's log time right before each message, so a frame
  gets exactly its log time when the node's executor takes that clock update before the frame and
  no later one (rclpy's ``/clock`` subscription keeps only the newest message). When the executor
  falls behind by a few ms (three processes share one core here), or a frame overtakes its clock
  message, the frame is stamped with a neighbouring log time (the other glove's, or the next
  frame's): its resampled values move slightly, or it is dropped as a ``duplicate`` stamp. A window
  spans 200 input frames per glove, so in practice no window is free of such a frame (measured:
  1-6 % of the frames are duplicate drops alone, depending on load), and per-window float equality
  is not a usable criterion. The Image path, where the sample time travels in the header, is compared for float
  equality in test_ros_play.py; online and offline resampling of the same stamps are identical in
  test_resample.py.
* Window *stamps* are exact anyway: with ``resample`` every window ends on a stamp of the absolute
  60 Hz grid (multiples of 1/60 s from t = 0), whatever the input stamps were. Which grid stamps
  carry a window depends on where the node's first paired grid frame fell (a first frame stamped
  late, or before the first ``/clock``, shifts it by a grid frame: in about half the runs the node's
  stride-5 windows sit one frame off the default replay's), so the reference is a second ``replay --stride 1``: a
  prediction at every grid stamp (equal to the default-stride replay where both have one). A
  window is a function of its last T grid frames only, so the node's window at stamp g is the
  replay's at g, up to the stamping above.
* Checked: every played frame reached the node (>= 99 %, reliable QoS) and it paired at 60 Hz;
  every online stamp is a grid stamp the replay predicted; the node published >= 90 % of the
  default-stride replay's windows of the played span. At matching stamps: every value of all but
  :data:`MAX_LOOSE_FRACTION` of the windows within :data:`ATOL` of the replay's (probabilities,
  force in N), and every value within :data:`MAX_ABS`; the rms difference at most
  :data:`MAX_SHIFT_RATIO` of the rms change of the replay's predictions over one 60 Hz frame (a
  window off by one frame gives 1) and at most :data:`MAX_WIRING_RATIO` of the rms difference a
  wiring error makes (a control: the same replay with the calibration's ``index_map`` left out).
  Printed: the deviations and ratios, how many windows are equal to rtol 1e-4 / atol 1e-5,
  received frames and duplicate-stamp drops.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from biview_touch_ros.cli import main as biview_touch
from biview_touch_ros.data import cdr
from biview_touch_ros.data.bagio import open_bag
from biview_touch_ros.ros.graph_probe import GraphProbe
from biview_touch_ros.ros.processes import ManagedProcess, executable, ros_env
from biview_touch_ros.stream.glove_input import GloveCalibration
from biview_touch_ros.stream.pipeline import ResampleGrid
from biview_touch_ros.stream.wire_types import RAW_DTYPES

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
LEFT, RIGHT = "/glove/left/taxels", "/glove/right/taxels"
RATE_HZ = 200
MODEL_HZ = 60.0
W = 20
#: driver channel of canonical taxel i: connectors wired in reverse, pads swapped pairwise
WIRING = [(W - 1 - i) ^ 1 for i in range(W)]
PLAY_S = 6.0
RAW = "std_msgs/msg/UInt16MultiArray"
#: bound on |online - replay| (probabilities; force in N) for all but MAX_LOOSE_FRACTION of the online windows:
#: measured 5e-3 .. 4e-2 on one shared core (the wiring-order control: up to ~1.6)
ATOL = 0.1
#: share of the online windows allowed a value beyond ATOL (but within MAX_ABS): a fresh-clone suite on a loaded
#: machine once stamped a frame far enough off that one window's value moved by 0.30
MAX_LOOSE_FRACTION = 0.05
#: bound on every |online - replay| value, that window included (a third of the wiring-order control's largest)
MAX_ABS = 0.5
#: bound on rms(online - replay) / rms(replay(g) - replay(g - 1 frame)): measured 0.04 .. 0.21 (one frame off: 1)
MAX_SHIFT_RATIO = 0.5
#: bound on rms(online - replay) / rms(replay with the wiring order ignored - replay): measured ~0.01 .. 0.03
MAX_WIRING_RATIO = 0.1

TINY_PROBE = {
    "extends": "probe.yaml",
    "budgets": [0.25], "budget_draws": 1, "head_seeds": [0], "visibilities": ["full"],
    "max_eval_windows": 32, "max_steps": 6, "eval_every": 3, "patience": 1, "lr_grid": [3e-3],
    "batch_size": 16, "feature_batch": 32, "compute_dtype": "float32", "export": {"budget": 0.25, "seed": 0},
}


def calibration_doc() -> dict:
    """The glove's calibration: 20 channels in :data:`WIRING` order, 12-bit ADC at 3.3 V, the example's power law."""
    return {
        "name": "pads_20_test_glove", "wiring_width": W, "num_taxels": W, "index_map": WIRING,
        "adc": {"scale": 3.3 / 4095, "offset": 0.0, "min_count": 0, "max_count": 4095},
        "power_law": {"a": 0.7216, "b": 0.5025, "c": 0.0398}, "saturation": None, "dead": [],
    }


def uint16_multiarray_cdr(counts: np.ndarray) -> np.ndarray:
    """(N, W) counts -> (N, L) uint8 CDR of headerless ``std_msgs/msg/UInt16MultiArray`` (no dims, offset 0)."""
    n, w = counts.shape
    head = np.frombuffer(b"\x00\x01\x00\x00" + np.array([0, 0, w], "<u4").tobytes(), np.uint8)
    body = np.ascontiguousarray(counts.astype("<u2")).view(np.uint8).reshape(n, 2 * w)
    return np.concatenate([np.broadcast_to(head, (n, head.size)), body], axis=1)


def record_raw_bag(src: Path, dst: Path, cal: GloveCalibration) -> int:
    """Rewrite corpus bag ``src`` as a raw driver's recording at ``dst``: glove taxel Images -> UInt16MultiArray counts.

    The counts are ``cal.to_raw`` of the Image readings (wiring order), logged at the Image's log time;
    every other topic (force, pose) and the session metadata are copied as they are. Returns the
    number of raw messages written.
    """
    store = get_typestore(Stores.ROS2_JAZZY)
    dtype = RAW_DTYPES["uint16_multiarray"]
    with open_bag(src) as b:
        custom = dict(b.info.custom_data)
    reader = Reader(src)
    reader.open()
    try:
        per_conn: dict[int, list[tuple[int, bytes]]] = {}
        for conn, log_ns, data in reader.messages():
            per_conn.setdefault(conn.id, []).append((log_ns, data))
        items: list[tuple[int, int, bytes]] = []  # (log_ns, connection index, payload)
        plan = []
        raw_written = 0
        for conn in reader.connections:
            msgs = per_conn.get(conn.id, [])
            if conn.topic in (LEFT, RIGHT):
                _, frames = cdr.decode_images([d for _, d in msgs])
                counts = cal.to_raw(frames).astype(dtype)
                payloads = uint16_multiarray_cdr(counts)
                plan.append((conn.topic, RAW, conn.ext.offered_qos_profiles))
                items += [(t, len(plan) - 1, payloads[i].tobytes()) for i, (t, _) in enumerate(msgs)]
                raw_written += len(msgs)
            else:
                plan.append((conn.topic, conn.msgtype, conn.ext.offered_qos_profiles))
                items += [(t, len(plan) - 1, d) for t, d in msgs]
    finally:
        reader.close()
    ref = store.serialize_cdr(store.types[RAW](layout=store.types["std_msgs/msg/MultiArrayLayout"](
        dim=[], data_offset=0), data=counts[-1]), RAW)
    assert bytes(ref) == payloads[-1].tobytes()  # the hand-built CDR is the typestore's
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(topic, typ, typestore=store, offered_qos_profiles=list(qos))
                 for topic, typ, qos in plan]
        for t, k, d in sorted(items, key=lambda x: (x[0], x[1])):
            w.write(conns[k], t, d)
        for key, value in custom.items():
            w.set_custom_data(key, value)
    return raw_written


def run_cli(args: list[str]) -> None:
    rc = biview_touch(args)
    assert rc == 0, f"biview-touch {' '.join(args)} exited {rc}"


def test_raw_200hz_glove_with_calibration_and_built_layout_end_to_end(tmp_path: Path, ros_domain_id: int) -> None:
    timings: dict[str, float] = {}

    @contextlib.contextmanager
    def step(name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        yield
        timings[name] = time.perf_counter() - t0

    # (a) the layout, from the CSV of the glove's pads
    layout = tmp_path / "pads_20.yaml"
    with step("layout"):
        run_cli(["layout", "--csv", str(REPO / "config/layouts/pads_20.csv"),
                 "--hand", "right", "--out", str(layout)])
    assert (tmp_path / "pads_20.png").is_file()

    # (b) the calibration file
    cal_path = tmp_path / "calibration_pads_20.yaml"
    cal_path.write_text(yaml.safe_dump(calibration_doc(), sort_keys=False))
    cal = GloveCalibration.load(cal_path)
    assert list(cal.index_map) != list(range(W)) and sorted(cal.index_map) == list(range(W))

    # (c) "recorded driver bags": a tiny synthetic corpus on the layout at 200 Hz, taxels as raw counts
    overlay = tmp_path / "corpus_pads_20.yaml"
    overlay.write_text(yaml.safe_dump({"extends": "corpus_small.yaml", "corpus": {"layout": str(layout)},
                                       "glove": {"rate_hz": RATE_HZ}}))
    with step("corpus"):
        run_cli(["corpus", "--config", str(overlay), "--out", str(tmp_path / "corpus"), "--no-progress",
                 "--no-stats"])
    manifest = json.loads((tmp_path / "corpus" / "corpus.json").read_text())
    recorded = tmp_path / "recorded"
    recorded.mkdir()
    with step("record raw bags"):
        for s in manifest["sessions"]:
            record_raw_bag(tmp_path / "corpus" / s["bag"], recorded / s["bag"], cal)
    bags = sorted(p for p in recorded.iterdir() if p.is_dir())
    play_bag = bags[0]
    with open_bag(play_bag) as b:
        assert b.info.topics[LEFT].msgtype == RAW and b.info.topics["/glove/left/force"].msgtype.endswith("Image")
        start_ns = b.info.start_ns

    # (d) windows: layout, calibration, resampling 200 Hz -> 60 Hz
    cache = tmp_path / "cache"
    with step("windows"):
        run_cli(["windows", str(recorded), "--out", str(cache), "--layout", str(layout), "--calibration",
                 str(cal_path), "--resample", "--stride", "30", "--quiet"])
    meta = json.loads((cache / "meta.json").read_text())
    assert meta["num_taxels"] == W

    # (e) pretrain (tiny, a few steps)
    with step("pretrain"):
        run_cli(["pretrain", str(cache), "--out", str(tmp_path / "run"), "--config", "tiny", "--layout",
                 str(layout), "--steps", "4", "--threads", "1", "--no-progress"])

    # (f) probe with --export: the node-ready checkpoint
    probe_cfg = tmp_path / "probe_tiny.yaml"
    probe_cfg.write_text(yaml.safe_dump(TINY_PROBE))
    model = tmp_path / "pads_20_model.pt"
    with step("probe --export"):
        run_cli(["probe", str(cache), "--out", str(tmp_path / "probe"), "--backbone",
                 f"biview={tmp_path / 'run' / 'checkpoint.pt'}", "--baselines", "--no-random-init", "--layout",
                 str(layout), "--config", str(probe_cfg), "--export", str(model), "--threads", "1", "--no-progress"])
    assert model.is_file()

    # (g) replay the raw bag (the user's evaluation), and at stride 1 (the reference at every grid stamp)
    common = [str(play_bag), "--model", str(model), "--layout", str(layout), "--calibration", str(cal_path),
              "--resample"]
    with step("replay"):
        run_cli(["replay", *common, "--out", str(tmp_path / "replay")])
    with step("replay --stride 1"):
        run_cli(["replay", *common, "--out", str(tmp_path / "replay_dense"), "--stride", "1"])
    # the control: the same replay with the calibration's wiring order left out (identity index map)
    unwired = tmp_path / "calibration_identity_wiring.yaml"
    unwired.write_text(yaml.safe_dump({**calibration_doc(), "index_map": None}, sort_keys=False))
    run_cli(["replay", str(play_bag), "--model", str(model), "--layout", str(layout), "--calibration", str(unwired),
             "--resample", "--out", str(tmp_path / "replay_unwired")])
    with np.load(tmp_path / "replay_unwired" / "predictions.npz") as z:
        assert np.array_equal(z["stamp_ns"], np.load(tmp_path / "replay" / "predictions.npz")["stamp_ns"])
        unwired_values = z["values"]
    with np.load(tmp_path / "replay" / "predictions.npz") as z:
        default_stamps, default_values = z["stamp_ns"].astype(np.int64), z["values"]
    with np.load(tmp_path / "replay_dense" / "predictions.npz") as z:
        dense_stamps, names, dense = z["stamp_ns"].astype(np.int64), [str(n) for n in z["names"]], z["values"]
    grid = ResampleGrid(MODEL_HZ)
    assert all(grid.stamp(grid.index_at_or_after(int(s))) == s for s in dense_stamps)  # on the absolute grid
    at = {int(s): i for i, s in enumerate(dense_stamps)}
    np.testing.assert_allclose(dense[[at[int(s)] for s in default_stamps]], default_values, rtol=1e-5, atol=1e-6)

    # (h) the node on the raw topics, fed by the player (/clock)
    with step("node + player"):
        online, inputs, node_log = run_node_on_bag(tmp_path, ros_domain_id, play_bag, model, layout, cal_path)
    timings_text = ", ".join(f"{k} {v:.1f} s" for k, v in timings.items())
    print(f"\nBYO glove chain: {timings_text}; total {sum(timings.values()):.1f} s")

    # transport and resampling: every played frame reached the node, which paired at the model's 60 Hz
    end_ns = start_ns + int(PLAY_S * 1e9)
    with open_bag(play_bag) as b:
        played = {side: sum(1 for _, t, _ in b.messages([topic]) if t <= end_ns)
                  for side, topic in (("left", LEFT), ("right", RIGHT))}
    received = {side: int(inputs.get(f"{side}.received", 0)) for side in played}
    duplicates = {side: int(inputs.get(f"{side}.dropped.duplicate", 0)) for side in played}
    assert all(received[s] >= 0.99 * played[s] for s in played), (received, played, node_log)
    assert float(inputs.get("pair_rate_hz", 0)) == pytest.approx(MODEL_HZ, rel=0.02), (inputs, node_log)

    # window stamps: exact (the absolute grid); at least 90 % of the replay's windows of the played span
    index = {int(s): i for i, s in enumerate(dense_stamps)}
    expected = [s for s in default_stamps if s <= end_ns]
    stray = [r.stamp_ns for r in online if r.stamp_ns not in index]
    assert not stray, f"online windows at stamps the replay never produced: {stray[:5]}\n{node_log}"
    assert len(online) >= 0.9 * len(expected), f"node published {len(online)} of {len(expected)} windows\n{node_log}"

    # values at matching stamps: within a fraction of what one grid frame of shift changes
    rows = np.array([index[r.stamp_ns] for r in online])
    got = np.array([[r.values[n] for n in names] for r in online])
    want = dense[rows]
    dev = np.abs(got - want)
    exact = np.all(np.isclose(got, want, rtol=1e-4, atol=1e-5), axis=1)
    later = rows[rows > 0]
    shift = dense[later] - dense[later - 1]  # the replay's change over one 60 Hz frame at the same stamps
    rms = float(np.sqrt((dev ** 2).mean()))
    ratio = rms / float(np.sqrt((shift ** 2).mean()))
    wiring = rms / float(np.sqrt(((unwired_values - default_values) ** 2).mean()))
    print(f"node vs replay: {len(online)} online windows ({len(expected)} in the replay's played span, "
          f"{sum(r.stamp_ns in set(expected) for r in online)} at its stamps); values: max |diff| {dev.max():.2e}, "
          f"median {np.median(dev):.2e}, rms {rms:.2e} = {ratio:.3f} of the rms one-frame change and {wiring:.3f} of "
          f"the wiring control's rms difference; {int(exact.sum())} windows "
          f"equal to rtol 1e-4 / atol 1e-5; frames received {received} of {played}, duplicate-stamp drops "
          f"{duplicates}")
    loose = dev.max(axis=1) > ATOL  # (N,) windows with a value beyond ATOL
    assert loose.mean() <= MAX_LOOSE_FRACTION, (
        f"{int(loose.sum())} of {len(online)} online windows have a value more than {ATOL} off the replay's "
        f"(at most {MAX_LOOSE_FRACTION:.0%} may)\n{node_log}")
    assert dev.max() <= MAX_ABS, f"largest |online - replay| {dev.max():.3g} > {MAX_ABS}\n{node_log}"
    assert ratio <= MAX_SHIFT_RATIO, f"online - replay is {ratio:.2f} of a one-frame change\n{node_log}"
    assert wiring <= MAX_WIRING_RATIO, f"online - replay is {wiring:.2f} of a wiring-order error\n{node_log}"


def run_node_on_bag(tmp_path: Path, domain: int, bag: Path, model: Path, layout: Path,
                    cal_path: Path) -> tuple[list, dict, str]:
    """Start ``inference_node`` on raw UInt16 input, play ``PLAY_S`` s of ``bag``.

    Returns: the predictions received, the node's last ``inputs`` diagnostics, the end of its log.
    """
    procs: list[ManagedProcess] = []
    try:
        node = ManagedProcess([*executable("inference_node"), "--ros-args",
                               "--params-file", str(REPO / "config/node.yaml"),
                               "-p", f"model_path:={model}", "-p", f"layout_path:={layout}",
                               "-p", "input_type:=uint16_multiarray", "-p", f"calibration_path:={cal_path}",
                               "-p", "resample:=true", "-p", "use_sim_time:=true", "-p", "qos.profile:=reliable",
                               "-p", "qos.depth:=400", "-p", "markers.enabled:=false",
                               "-r", f"left/taxels:={LEFT}", "-r", f"right/taxels:={RIGHT}"],
                              ros_env(domain), tmp_path / "node.log", "inference_node")
        procs.append(node)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        with GraphProbe(domain, qos=qos) as probe:
            assert probe.wait_for(lambda: probe.diagnostics_count > 0 and probe.node.count_subscribers(LEFT) > 0
                                  and probe.node.count_publishers("/inference_node/prediction") > 0,
                                  60.0), node.output()
            time.sleep(0.3)
            play = ManagedProcess([*executable("bag_player"), str(bag), "--duration", str(PLAY_S), "--topics", LEFT,
                                   RIGHT, "--wait-for-subscribers", "1"], ros_env(domain), tmp_path / "play.log",
                                  "bag_player")
            procs.append(play)
            assert play.wait(60) == 0, play.output()
            time.sleep(1.0)
            online = probe.snapshot()
            assert probe.wait_for_diagnostics(1, 5.0)
            inputs = probe.status("inputs")
        return online, inputs, node.output()[-4000:]
    finally:
        for p in procs:
            p.stop()
