"""Any input rate: each glove resampled to the model's rate on one time grid (biview_touch_ros.stream.pipeline).

The resampler (:class:`~biview_touch_ros.stream.pipeline.StreamResampler`) sits in
:class:`~biview_touch_ros.stream.pipeline.StreamPipeline` between the stamp gate and the synchronizer, so
the node (live ``add``), ``replay`` and the window cache (``stream_recording``) resample alike.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from test_bagio import make_session, session_json, write_session_bag

from biview_touch_ros import cli
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.stream.pipeline import ResampleGrid, StreamPipeline, StreamResampler, stream_recording
from biview_touch_ros.stream.settings import INFERENCE_NODE, STREAM_PARAMS, NodeSettings, StreamSettings
from biview_touch_ros.stream.sync import DropReason

C, T, S = 24, 60, 5
MODEL_HZ = 60.0
T0 = 1_700_000_000_123_456_789  # a real clock, not on the 60 Hz grid
GAP = 500_000_000  # the node's stale.timeout_s (0.5 s): the pipeline's stale gap
F_HZ, AMP, OFFSET = 3.0, 1.0, 1.5  # the test sine: 3 Hz, amplitude 1, offset 1.5 (readings stay > 0)
PHASES = 2 * np.pi * np.arange(C) / C  # a different phase per taxel


def sine(stamps: np.ndarray) -> np.ndarray:
    """(N, C) float64 the analytic per-taxel sine at int64 stamps (ns; phase from T0 in exact integers)."""
    t = (np.asarray(stamps, np.int64) - T0).astype(np.float64) / 1e9
    return OFFSET + AMP * np.sin(2 * np.pi * F_HZ * t[:, None] + PHASES[None, :])


def interp_bound(stamps: np.ndarray) -> float:
    """Largest error of linear interpolation of the sine between these samples, plus float32 rounding.

    |e| <= h^2 / 8 * max|x''| = h^2 / 8 * A (2 pi f)^2 (h: the longest input interval, s), and the
    float32 frames add at most one rounding of the input and one of the output (2^-24 relative each).
    """
    h = float(np.max(np.diff(stamps))) / 1e9
    return h * h / 8 * AMP * (2 * np.pi * F_HZ) ** 2 + 2 * 2.0**-24 * (OFFSET + AMP)


def pipeline(**kw) -> StreamPipeline:
    args = {"num_taxels": C, "window": T, "stride": S, "slop_ns": 8_000_000, "stale_gap_ns": GAP,
            "resample_hz": MODEL_HZ}
    args.update(kw)
    return StreamPipeline(**args)


def jittered(n: int, rate_hz: float, seed: int, jitter_ns: int = 1_000_000, start: int = T0) -> np.ndarray:
    """(n,) increasing int64 stamps at ``rate_hz`` with independent uniform jitter of +-``jitter_ns``."""
    rng = np.random.default_rng(seed)
    period = int(round(1e9 / rate_hz))
    return start + np.arange(n, dtype=np.int64) * period + rng.integers(-jitter_ns, jitter_ns + 1, n)


def grid_between(lo: int, hi: int, rate_hz: float = MODEL_HZ) -> np.ndarray:
    g = ResampleGrid(rate_hz)
    k0, k1 = g.index_at_or_after(lo), g.index_at_or_after(hi + 1)
    return np.array([g.stamp(k) for k in range(k0, k1)], np.int64)


def live_feed(p: StreamPipeline, ls: np.ndarray, left: np.ndarray, rs: np.ndarray, right: np.ndarray,
              seed: int) -> list:
    """Frame by frame ``p.add`` in an interleaved arrival order: each frame arrives 0-20 ms after its stamp
    (random transport delay), each side keeping its own order, as a node receives them over DDS."""
    rng = np.random.default_rng(seed)
    arrivals = []
    for side, st in (("left", ls), ("right", rs)):
        at = np.maximum.accumulate(st + rng.integers(0, 20_000_000, st.size))  # a side's messages stay in order
        arrivals += [(int(a), side, i) for i, a in enumerate(at.tolist())]
    arrivals.sort()
    frames = {"left": (ls, left), "right": (rs, right)}
    jobs = []
    for _, side, i in arrivals:
        st, fr = frames[side]
        jobs += p.add(side, int(st[i]), fr[i])
    return jobs + p.flush()


def assert_same_windows(a: list, b: list) -> None:
    assert len(a) == len(b) and a
    for x, y in zip(a, b, strict=True):
        assert (x.index, x.generation, x.stamp_ns, x.stale) == (y.index, y.generation, y.stamp_ns, y.stale)
        for name in ("left", "right", "left_stamps", "right_stamps", "pair_index"):
            u, v = getattr(x, name), getattr(y, name)
            assert u.dtype == v.dtype and u.tobytes() == v.tobytes(), name  # bitwise


# ----------------------------------------------------------------------------- the grid


def test_one_absolute_grid_of_rounded_model_periods() -> None:
    g = ResampleGrid(60.0)
    assert [g.stamp(k) for k in range(4)] == [0, 16_666_667, 33_333_333, 50_000_000]
    k = g.index_at_or_after(T0)
    assert g.stamp(k) >= T0 > g.stamp(k - 1)
    assert g.stamp(k) == round(Fraction(k * 10**9, 60))  # k model periods from t = 0 ns, not from the first frame
    assert g.index_at_or_after(g.stamp(k)) == k
    ntsc = ResampleGrid(59.94)  # 2997 / 50 Hz exactly: no drift of the float's binary expansion
    assert ntsc.stamp(2997) == 50 * 10**9
    with pytest.raises(ValueError, match="rate_hz"):
        ResampleGrid(0.0)


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("rate_hz", [200.0, 100.0])
@pytest.mark.parametrize("jitter_ns", [0, 1_000_000])
def test_a_known_sine_resampled_to_60hz_is_within_the_interpolation_bound(rate_hz: float, jitter_ns: int) -> None:
    n = int(2 * rate_hz)  # 2 s
    stamps = jittered(n, rate_hz, seed=1, jitter_ns=jitter_ns)
    x = sine(stamps).astype(np.float32)
    r = StreamResampler(ResampleGrid(MODEL_HZ), GAP)
    out = [o for i in range(n) for o in r.add(int(stamps[i]), x[i])]
    got_st = np.array([s for s, _ in out], np.int64)
    got = np.stack([f for _, f in out])
    # every grid stamp inside the input span, none outside it (no extrapolation), at 60 Hz
    np.testing.assert_array_equal(got_st, grid_between(int(stamps[0]), int(stamps[-1])))
    assert got.dtype == np.float32 and got.shape == (got_st.size, C)
    assert abs(got_st.size - 2 * MODEL_HZ) <= 1
    err = float(np.max(np.abs(got.astype(np.float64) - sine(got_st))))
    bound = interp_bound(stamps)
    print(f"{rate_hz:g} Hz -> 60 Hz, jitter {jitter_ns / 1e6:g} ms: max error {err:.3e} (bound {bound:.3e})")
    assert err <= bound
    if rate_hz == 200.0 and jitter_ns == 0:  # h = 5 ms: 5e-3^2 / 8 * (6 pi)^2 = 1.11e-3
        assert bound == pytest.approx(1.110e-3, rel=1e-3)
    # a much looser check against reality: the error is not trivially zero (it is interpolating)
    assert err > bound / 100


def test_each_grid_frame_comes_with_the_first_input_frame_at_or_after_it() -> None:
    stamps = jittered(400, 200.0, seed=2)
    x = sine(stamps).astype(np.float32)
    r = StreamResampler(ResampleGrid(MODEL_HZ), GAP)
    for i in range(stamps.size):
        for g, _ in r.add(int(stamps[i]), x[i]):
            assert stamps[i] >= g and (i == 0 or stamps[i - 1] < g)  # latency: no later than needed
    # a 200 Hz glove on a 60 Hz grid leaves about 40 % of its frames out: downsampled, none resampled away
    assert r.stats() == {"received": 400, "emitted": r.emitted, "late": 0, "restarts": 0,
                         "downsampled": r.downsampled, "resampled_away": 0}
    assert 0.35 < r.downsampled / 400 < 0.45


def test_a_frame_on_a_grid_stamp_is_passed_through_exactly() -> None:
    g = ResampleGrid(MODEL_HZ)
    k = g.index_at_or_after(T0)
    r = StreamResampler(g, GAP)
    a, b = np.full(C, 0.1, np.float32), np.full(C, 0.7, np.float32)
    (s0, f0), = r.add(g.stamp(k), a)  # the first frame, on the grid: emitted at once
    assert s0 == g.stamp(k) and f0.tobytes() == a.tobytes()
    (s1, f1), = r.add(g.stamp(k + 1), b)
    assert s1 == g.stamp(k + 1) and f1.tobytes() == b.tobytes()


# ----------------------------------------------------------------------------- through the pipeline


@pytest.mark.parametrize("rate_hz", [200.0, 100.0])
def test_jittered_gloves_pair_one_to_one_on_the_grid(rate_hz: float) -> None:
    n = int(3 * rate_hz)
    ls, rs = jittered(n, rate_hz, seed=3), jittered(n, rate_hz, seed=4, start=T0 + 2_000_000)
    left, right = sine(ls).astype(np.float32), (2.0 * sine(rs)).astype(np.float32)
    p = pipeline(keep_pairs=True)
    jobs = live_feed(p, ls, left, rs, right, seed=5)
    pairs = p.pair_stamps()
    want = grid_between(max(int(ls[0]), int(rs[0])), min(int(ls[-1]), int(rs[-1])))
    np.testing.assert_array_equal(pairs[:, 0], want)  # every common grid stamp pairs, 1:1, exactly
    np.testing.assert_array_equal(pairs[:, 1], want)
    np.testing.assert_array_equal(pairs[:, 2], want)
    lonely = {s: p.resamplers[s].emitted - want.size for s in ("left", "right")}
    st = p.sync.stats
    assert {s: st.dropped[s][DropReason.UNMATCHED] for s in ("left", "right")} == lonely  # only the edges
    assert max(lonely.values()) <= 1
    assert p.pair_dt.summary()["max_abs_ms"] == 0.0
    assert p.pair_rate_hz() == pytest.approx(MODEL_HZ, rel=1e-6)
    assert [j.stamp_ns for j in jobs] == [int(want[e]) for e in range(T - 1, want.size, S)]
    last = jobs[-1]
    np.testing.assert_array_equal(last.left_stamps, last.right_stamps)
    assert np.max(np.abs(last.left - sine(last.left_stamps))) <= interp_bound(ls)
    assert np.max(np.abs(last.right - 2.0 * sine(last.right_stamps))) <= 2 * interp_bound(rs)


@pytest.mark.parametrize("rate_hz", [200.0, 100.0])
def test_online_and_offline_resample_to_identical_windows(rate_hz: float) -> None:
    n = int(4 * rate_hz)
    ls, rs = jittered(n, rate_hz, seed=6), jittered(n, rate_hz, seed=7, start=T0 - 3_000_000)
    rng = np.random.default_rng(8)
    left = (sine(ls) + rng.normal(0, 0.05, (n, C))).astype(np.float32)
    right = (sine(rs)[:, ::-1] + rng.normal(0, 0.05, (n, C))).astype(np.float32)
    live = live_feed(pipeline(), ls, left, rs, right, seed=9)
    live2 = live_feed(pipeline(), ls, left, rs, right, seed=10)  # another interleaving
    arrival = list(stream_recording(pipeline(), ls, left, rs, right, order="arrival"))
    epochs = list(stream_recording(pipeline(queue_size=2 * n), ls, left, rs, right, order="epochs"))
    assert len(live) >= 3
    assert_same_windows(live, live2)
    assert_same_windows(live, arrival)
    assert_same_windows(live, epochs)


def test_a_gap_above_the_stale_gap_is_not_interpolated_across() -> None:
    ls = jittered(600, 200.0, seed=11)
    ls[300:] += 1_000_000_000  # a 1 s stall (> the 0.5 s stale gap)
    x = sine(ls).astype(np.float32)
    p = pipeline(stride=1000, keep_pairs=True)
    jobs = list(stream_recording(p, ls, x, ls, x, order="arrival"))
    pst = p.pair_stamps()[:, 2]
    want = np.concatenate([grid_between(int(ls[0]), int(ls[299])), grid_between(int(ls[300]), int(ls[-1]))])
    np.testing.assert_array_equal(pst, want)  # nothing inside the gap, nothing extrapolated at its edges
    assert p.resamplers["left"].restarts == 1 and p.resamplers["right"].restarts == 1
    assert p.window_resets == 1  # the pair-stamp gap restarts the windows too
    assert [j.generation for j in jobs] == [0, 0] and jobs[1].left_stamps[0] >= ls[300]


def test_a_bad_stamp_never_reaches_the_resampler_and_a_regression_restarts_it() -> None:
    ls = jittered(400, 200.0, seed=12)
    x = sine(ls).astype(np.float32)
    bad = ls.copy()
    bad[150] = 0  # one frame stamped 0: the stamp gate drops it (bad_stamp)
    p = pipeline(keep_pairs=True)
    list(stream_recording(p, bad, x, ls, x))
    assert p.drops.get("left", "bad_stamp") == 1 and p.resamplers["left"].received == 399
    assert p.resamplers["left"].restarts == 0 and p.resets == 0
    ref = pipeline(keep_pairs=True)
    list(stream_recording(ref, ls, x, ls, x))
    # the dropped frame's neighbours bracket its grid stamps: same pairs, slightly different values
    np.testing.assert_array_equal(p.pair_stamps(), ref.pair_stamps())
    # a clock reset 10 s back (confirmed by the following frames) restarts the grids and the windows
    back = np.concatenate([ls, ls[-1] - 10_000_000_000 + (ls - ls[0])])
    xx = np.concatenate([x, x])
    for how in ("live", "epochs"):
        q = pipeline(queue_size=len(back))
        if how == "live":  # both gloves restart together, frame by frame
            jobs = [j for i in range(len(back)) for side in ("left", "right") for j in q.add(side, int(back[i]), xx[i])]
            jobs += q.flush()
        else:
            jobs = list(stream_recording(q, back, xx, back, xx, order="epochs"))
        # live: the regressed frame restarts each grid; epochs: end_epoch resets the resamplers first
        assert q.resets == 1 and q.resamplers["left"].restarts == q.resamplers["right"].restarts == (how == "live")
        gens = [j.generation for j in jobs]
        assert gens[0] == 0 and gens[-1] == 1 and gens == sorted(gens)
        for j in jobs:
            assert np.all(np.diff(j.left_stamps) > 0)  # no window straddles the reset
        g1 = [j for j in jobs if j.generation == 1]
        assert g1[0].left_stamps[0] >= back[400]  # the new grid starts at the new timeline's first frame


def test_a_held_pair_is_made_per_grid_frame_of_the_live_glove() -> None:
    ls = jittered(100, 200.0, seed=13)
    x = sine(ls).astype(np.float32)
    p = pipeline(window=4, stride=1)
    for i in range(10):  # the right glove's last frames (50 ms: its last grid frames), then it goes stale
        p.add("right", int(ls[i]), x[i])
    held_right = p.last_frame("right")
    assert held_right is not None
    jobs = []
    for i in range(10, 100):
        jobs += p.add_held("left", int(ls[i]), x[i])
    assert all(j.stale == (False, True) for j in jobs)
    assert len(jobs) == p.resamplers["left"].emitted - 3  # one held pair per grid frame, once T = 4 filled
    g = ResampleGrid(MODEL_HZ)
    for j in jobs:
        assert all(g.stamp(g.index_at_or_after(int(s))) == s for s in j.left_stamps)  # grid stamps
        np.testing.assert_array_equal(j.right[-1], held_right)


# ----------------------------------------------------------------------------- off: today's behaviour


def test_resample_off_is_the_unresampled_pipeline() -> None:
    settings = StreamSettings.from_node_config()
    assert settings.resample is False and "resample" in STREAM_PARAMS
    assert NodeSettings.load().parameters(INFERENCE_NODE)["resample"] is False
    pipe = StreamPipeline.from_settings(settings, C, model_rate_hz=MODEL_HZ)
    assert pipe.resamplers is None and pipe.resample_hz is None and pipe.resample_stats() is None
    ls = jittered(300, 100.0, seed=14)
    x = sine(ls).astype(np.float32)
    plain = StreamPipeline.from_settings(settings, C)
    assert_same_windows(list(stream_recording(pipe, ls, x, ls, x)), list(stream_recording(plain, ls, x, ls, x)))
    assert 99.0 < plain.pair_rate_hz() < 101.0  # unresampled: the glove's own rate (the rate check warns)
    on = settings.replace(resample=True)
    with pytest.raises(ValueError, match="model_rate_hz"):
        StreamPipeline.from_settings(on, C)
    res = StreamPipeline.from_settings(on, C, model_rate_hz=MODEL_HZ)
    assert res.resample_hz == MODEL_HZ and res.resamplers["left"].max_gap_ns == settings.stale_gap_ns
    assert res.resamplers["left"].grid is res.resamplers["right"].grid


# ----------------------------------------------------------------------------- replay / windows on a 200 Hz bag


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from biview_touch_ros.core.layout import HandLayout

    layout = HandLayout.default()
    torch.manual_seed(3)
    mcfg = ModelConfig.load("tiny")
    model = BiViewTouch(mcfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.3), torch.full((layout.num_taxels,), 0.2))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny_resample.pt", model, layout,
                           ReadoutHeads(mcfg, mcfg.num_patches, layout.num_regions))


def test_replay_and_windows_on_a_200hz_bag_pass_the_rate_check_with_resample(
        tmp_path: Path, tiny_ckpt: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_session_bag(tmp_path / "bag200", make_session(800, seed=8, rate_hz=200.0), custom=session_json("h"))
    # off: the rate check refuses the bag, naming both rates
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "r0"), "--model", str(tiny_ckpt)])
    assert rc == 2 and "paired input rate 200.0 Hz differs from the model's 60.0 Hz" in capsys.readouterr().err
    # on: resampled to the checkpoint's 60 Hz, the check passes
    rc = cli.main(["replay", str(bag), "--out", str(tmp_path / "r"), "--model", str(tiny_ckpt), "--resample"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    rate = summary["rate"]
    assert rate["warning"] is None and rate["accepted"] is False and summary["config"]["resample"] is True
    assert rate["measured_hz"] == pytest.approx(60.0, abs=1e-3) and rate["model_hz"] == 60.0
    assert rate["resampled"]["left"]["received"] == 800
    grid = 4 * 60 - 1  # 800 frames at 200 Hz span 3.995 s: 239 or 240 grid stamps
    assert abs(rate["resampled"]["left"]["emitted"] - grid) <= 1
    assert summary["pairs"] == rate["resampled"]["left"]["emitted"] and summary["pair_dt"]["max_abs_ms"] == 0.0
    assert summary["windows"] == 1 + (summary["pairs"] - 60) // 5
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "w"), "--resample"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    meta = json.loads((tmp_path / "w" / "meta.json").read_text())
    assert meta["rate_warnings"] == [] and meta["options"]["resample"] is True
    sess = meta["sessions"][0]
    assert sess["rate"]["measured_hz"] == pytest.approx(60.0, abs=1e-3) and sess["rate"]["warning"] is None
    assert sess["paired_frames"] == summary["pairs"]  # the same resampled pairs offline as in replay
    assert meta["num_windows"] == 1 + (sess["paired_frames"] - 60) // meta["stride"]
    rc = cli.main(["windows", str(bag), "--out", str(tmp_path / "w0")])
    assert rc == 1 and "paired input rate 200.0 Hz" in capsys.readouterr().err
    assert math.isfinite(rate["measured_hz"])


def test_the_node_resamples_to_its_models_rate_and_follows_a_model_of_another_rate(
        tiny_ckpt: Path, ros_domain_id: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """In process (frames handed to the node's input callback): 200 Hz gloves, ``resample: true``."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from biview_touch_ros.ros.inference_node import InferenceNode
    from biview_touch_ros.ros.messages import frame_to_image
    from biview_touch_ros.stream.pipeline import rate_mismatch

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = InferenceNode(context=ctx, parameter_overrides=[
            Parameter("model_path", value=str(tiny_ckpt)), Parameter("resample", value=True),
            Parameter("autostart", value=False)])
        try:
            assert node.stream_settings().resample is True
            node.trigger_configure()
            pipe = node._pipeline
            assert pipe is not None and pipe.resample_hz == node.model_rate_hz() == 60.0
            c = node._layout.num_taxels
            st = jittered(300, 200.0, seed=15)
            x = np.repeat(sine(st)[:, :1], c, axis=1).astype(np.float32)
            for i in range(st.size):
                for side in ("left", "right"):
                    node._on_frame(side, frame_to_image(x[i], int(st[i]), side))
            assert pipe.pairs_pushed == pipe.resamplers["left"].emitted > 80
            assert rate_mismatch(pipe.pair_rate_hz(), 60.0, 0.05) is None  # no rate WARN
            monkeypatch.setattr(node, "model_rate_hz", lambda: 100.0)  # a hot-swapped model trained at 100 Hz
            node._on_frame("left", frame_to_image(x[-1], int(st[-1]) + 5_000_000, "left"))
            assert node._pipeline is not pipe and node._pipeline.resample_hz == 100.0
            node.trigger_cleanup()
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_interpolate_track_matches_hand_computed_values_and_refuses_gaps() -> None:
    from biview_touch_ros.data.label_alignment import interpolate_track

    st = np.array([0, 10, 20, 100], dtype=np.int64)
    v = np.array([0.0, 1.0, 3.0, 5.0])
    q = np.array([-1, 0, 5, 10, 15, 20, 60, 100, 101], dtype=np.int64)
    out, ok = interpolate_track(st, v, q, max_gap_ns=10)
    np.testing.assert_array_equal(ok, [False, True, True, True, True, True, False, True, False])
    np.testing.assert_allclose(out[ok], [0.0, 0.5, 1.0, 2.0, 3.0, 5.0])  # 60 lies in an 80 ns gap: refused


def test_resampled_windows_keep_their_force_labels(tmp_path: Path) -> None:
    """Grid stamps fall between 200 Hz force samples: the force is interpolated, not matched (labels survive)."""
    from biview_touch_ros.data.cache_reader import WindowCache

    bag = write_session_bag(tmp_path / "bag200", make_session(800, seed=9, rate_hz=200.0), custom=session_json("h"))
    assert cli.main(["windows", str(bag), "--out", str(tmp_path / "w"), "--resample"]) == 0
    labels = WindowCache(tmp_path / "w").labels
    for hand in ("left", "right"):
        phase = np.asarray(labels[f"phase_{hand}"])
        assert phase.size > 0 and (phase >= 0).all(), f"{hand}: {int((phase < 0).sum())} of {phase.size} unlabelled"
        force = np.asarray(labels[f"force_{hand}"])
        assert np.isfinite(force).all() and (force >= 0).all()
