"""The one frame -> pair -> window path (biview_touch_ros.stream.pipeline), shared by node, replay and window cache."""

from __future__ import annotations

import random

import numpy as np
import pytest
from test_sync import reference_pairs

from biview_touch_ros.stream.pipeline import (
    StreamPipeline,
    epoch_frames,
    merged_frames,
    rate_mismatch,
    stream_recording,
)
from biview_touch_ros.stream.settings import StreamSettings
from biview_touch_ros.stream.sync import DropReason

C, T, S = 290, 60, 5
DT = 16_666_667
T0 = 1_000_000_000_000


def pipeline(**kw) -> StreamPipeline:
    args = {"num_taxels": C, "window": T, "stride": S, "slop_ns": 8_000_000, "stale_gap_ns": 500_000_000}
    args.update(kw)
    return StreamPipeline(**args)


def feed(p: StreamPipeline, left: np.ndarray, right: np.ndarray, stamps: np.ndarray) -> list:
    jobs = []
    for i, s in enumerate(stamps):
        jobs += p.add("left", int(s), left[i])
        jobs += p.add("right", int(s), right[i])
    return jobs


def frames(n: int, seed: int, c: int = C) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, c), dtype=np.float32), rng.random((n, c), dtype=np.float32)


# ----------------------------------------------------------------------------- live input


def test_windows_are_due_every_stride_with_their_frames_and_stamps() -> None:
    n = T + 3 * S + 2
    left, right = frames(n, 0)
    stamps = T0 + DT * np.arange(n, dtype=np.int64)
    jobs = feed(pipeline(), left, right, stamps)
    ends = list(range(T - 1, n, S))
    assert [j.stamp_ns for j in jobs] == [int(stamps[e]) for e in ends]
    for j, e in zip(jobs, ends, strict=True):
        np.testing.assert_array_equal(j.left, left[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.right, right[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.left_stamps, stamps[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.pair_index, np.arange(e - T + 1, e + 1))
        assert j.generation == 0 and j.stale == (False, False)
    assert not np.shares_memory(jobs[0].left, jobs[1].left)  # jobs own their data


def test_regression_starts_a_new_generation_with_only_new_frames() -> None:
    left, right = frames(2 * T, 1)
    first = T0 + DT * np.arange(T, dtype=np.int64)
    second = T0 - 5_000_000_000 + DT * np.arange(T, dtype=np.int64)
    p = pipeline()
    jobs = feed(p, left[:T], right[:T], first) + feed(p, left[T:], right[T:], second)
    assert [j.generation for j in jobs] == [0, 1]
    np.testing.assert_array_equal(jobs[1].left, left[T:])
    assert p.sync_resets == 1 and "regression" in p.last_reset_reason
    assert p.window_resets == 0 and p.window_restarts == 1  # restarted by the pipeline, not by the rings


def test_stamp_gap_restarts_the_windows() -> None:
    left, right = frames(T + T // 2 + T, 2)
    stamps = T0 + DT * np.arange(len(left), dtype=np.int64)
    stamps[T + T // 2:] += 2_000_000_000  # a 2 s stall (> the 0.5 s stale gap)
    p = pipeline(stride=1000)
    jobs = feed(p, left, right, stamps)
    assert [j.stamp_ns for j in jobs] == [int(stamps[T - 1]), int(stamps[-1])]
    np.testing.assert_array_equal(jobs[1].left, left[T + T // 2:])
    assert p.window_resets == 1 and p.window_restarts == 1 and p.resets == 0


def test_held_pairs_flag_the_stale_side_and_reuse_its_last_frame() -> None:
    left, right = frames(2 * T, 3)
    stamps = T0 + DT * np.arange(2 * T, dtype=np.int64)
    p = pipeline(stride=1000)
    feed(p, left[:1], right[:1], stamps[:1])
    jobs = []
    for i in range(1, T + 1):
        jobs += p.add_held("left", int(stamps[i]), left[i])
    assert len(jobs) == 1 and jobs[0].stale == (False, True)
    np.testing.assert_array_equal(jobs[0].right[-1], right[0])
    np.testing.assert_array_equal(jobs[0].left, left[:T])  # the first pair (synchronized) + T - 1 held ones


def test_pair_stamps_describe_each_pair_index() -> None:
    n = T + 2 * S
    left, right = frames(n, 4)
    stamps = T0 + DT * np.arange(n, dtype=np.int64)
    p = pipeline(keep_pairs=True)
    jobs = []
    for i in range(n):
        jobs += p.add("left", int(stamps[i]), left[i])
        jobs += p.add("right", int(stamps[i]) + 2_000_000, right[i])  # right frames 2 ms after the left ones
    jobs += p.flush()  # the last pair settles only at the end of the stream
    pairs = p.pair_stamps()
    assert pairs.shape == (n, 3) and pairs.dtype == np.int64 and len(jobs) == 3
    for j in jobs:
        np.testing.assert_array_equal(pairs[j.pair_index, 0], j.left_stamps)
        np.testing.assert_array_equal(pairs[j.pair_index, 1], j.right_stamps)
        np.testing.assert_array_equal(j.right_stamps - j.left_stamps, 2_000_000)
        assert pairs[j.pair_index[-1], 2] == j.stamp_ns == j.right_stamps[-1]
    with pytest.raises(RuntimeError, match="keep_pairs=True"):
        pipeline().pair_stamps()


# ----------------------------------------------------------------------------- recorded streams


def test_merged_frames_keep_each_stream_order() -> None:
    order = list(merged_frames(np.array([1, 3, 3, 2]), np.array([2, 3])))
    assert order == [("left", 0), ("right", 0), ("left", 1), ("left", 2), ("left", 3), ("right", 1)]


def test_epoch_frames_split_each_stream_at_its_regressions() -> None:
    order = list(epoch_frames(np.array([0, 10, 20, 0, 10]), np.array([1, 10, 10, 21, 1]), regression_tolerance_ns=5))
    assert order == [("left", 0, 0), ("right", 0, 0), ("left", 1, 0), ("right", 1, 0), ("right", 2, 0),
                     ("left", 2, 0), ("right", 3, 0), ("left", 3, 1), ("right", 4, 1), ("left", 4, 1)]


@pytest.mark.parametrize("order", ["arrival", "epochs"])
def test_recorded_pairs_are_the_mutual_nearest_matching(order: str) -> None:
    rng = random.Random(7)
    for _ in range(40):
        left = sorted(set(rng.randrange(0, 2_000) for _ in range(rng.randint(0, 40))))
        right = sorted(set(rng.randrange(0, 2_000) for _ in range(rng.randint(0, 40))))
        slop = rng.randint(0, 60)
        p = StreamPipeline(1, 1, 1, slop_ns=slop, queue_size=200, keep_pairs=True)
        lf, rf = np.zeros((len(left), 1), np.float32), np.zeros((len(right), 1), np.float32)
        jobs = list(stream_recording(p, np.array(left, np.int64), lf, np.array(right, np.int64), rf, order=order))
        assert [tuple(r) for r in p.pair_stamps()[:, :2].tolist()] == reference_pairs(left, right, slop)
        assert len(jobs) == p.pairs_pushed  # T = S = 1: one window per pair


def test_epochs_order_pairs_every_epoch_fully_and_never_straddles_a_restart() -> None:
    """A clock restart inside a recording: offline nothing that can pair is lost; live the queues are dropped."""
    n, cut = 2 * T + 20, T + 10
    left, right = frames(n, 5)
    stamps = T0 + DT * np.arange(n, dtype=np.int64)
    stamps[cut:] -= 40 * DT * 2  # the recorder's clock jumps back 1.3 s
    rstamps = stamps + 3_000_000  # right frames 3 ms after the left ones
    p = pipeline(keep_pairs=True)
    jobs = list(stream_recording(p, stamps, left, rstamps, right, order="epochs"))
    assert p.pairs_pushed == n and p.sync.stats.dropped_total() == 0 and p.sync_resets == 1
    ends = [e for e in range(T - 1, cut, S)] + [e for e in range(cut + T - 1, n, S)]
    assert [j.stamp_ns for j in jobs] == [int(rstamps[e]) for e in ends]
    for j, e in zip(jobs, ends, strict=True):
        np.testing.assert_array_equal(j.left, left[e - T + 1:e + 1])
        np.testing.assert_array_equal(j.right, right[e - T + 1:e + 1])
        assert j.generation == (0 if e < cut else 1)
    live = pipeline()
    list(stream_recording(live, stamps, left, rstamps, right, order="arrival"))
    assert live.pairs_pushed < n  # the frames interleaved around the restart are discarded live


def test_stream_recording_rejects_bad_input() -> None:
    left, right = frames(3, 6, c=2)
    st = np.arange(3, dtype=np.int64)
    with pytest.raises(ValueError, match="1-D integer"):
        list(stream_recording(pipeline(num_taxels=2), st.astype(float), left, st, right))
    with pytest.raises(ValueError, match="right has 2 stamps but 3 frames"):
        list(stream_recording(pipeline(num_taxels=2), st, left, st[:2], right))
    with pytest.raises(ValueError, match="order must be one of"):
        list(stream_recording(pipeline(num_taxels=2), st, left, st, right, order="sorted"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="1-D integer"):
        list(epoch_frames(np.zeros((2, 2), np.int64), st, regression_tolerance_ns=0))


# ----------------------------------------------------------------------------- stamp outliers, pair dt, rate

HOUR = 3_600_000_000_000
N = 300
BAD = 150  # index of the one left frame with a bad stamp


def _run(p: StreamPipeline, ls: np.ndarray, left: np.ndarray, rs: np.ndarray, right: np.ndarray, how: str) -> list:
    if how == "live":
        jobs = []
        for i in range(len(ls)):
            jobs += p.add("left", int(ls[i]), left[i])
            jobs += p.add("right", int(rs[i]), right[i])
        return jobs + p.flush()
    return list(stream_recording(p, ls, left, rs, right, order=how))


@pytest.mark.parametrize("how", ["live", "arrival", "epochs"])
@pytest.mark.parametrize("bad", ["zero", "plus_1h"])
def test_a_single_bad_stamp_is_dropped_and_counted_without_a_reset(bad: str, how: str) -> None:
    """One frame stamped 0 or +1 h in a 60 Hz stream: no reset, 1 bad_stamp, every other frame paired and windowed."""
    left, right = frames(N, 8, c=4)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    ls = stamps.copy()
    ls[BAD] = 0 if bad == "zero" else ls[BAD] + HOUR
    p = pipeline(num_taxels=4, keep_pairs=True, queue_size=N if how == "epochs" else 120)
    resets: list[str] = []
    p.on_reset = resets.append
    jobs = _run(p, ls, left, stamps, right, how)
    assert p.resets == 0 and p.sync_resets == 0 and p.window_restarts == 0 and resets == [] and p.reset_log == []
    assert p.drops.as_dict() == {"left": {"bad_stamp": 1}}
    st = p.sync.stats
    # its right partner is the only other frame left out (no left frame within the slop)
    assert st.dropped_total() == 1 and st.dropped["right"][DropReason.UNMATCHED] == 1
    kept = np.delete(np.arange(N), BAD)
    np.testing.assert_array_equal(p.pair_stamps()[:, 0], stamps[kept])
    ends = list(range(T - 1, N - 1, S))  # windows over the N - 1 pairs, every S, none lost to a restart
    assert [j.stamp_ns for j in jobs] == [int(stamps[kept[e]]) for e in ends]
    assert {j.generation for j in jobs} == {0}
    for j, e in zip(jobs, ends, strict=True):
        np.testing.assert_array_equal(j.left, left[kept[e - T + 1:e + 1]])
        np.testing.assert_array_equal(j.right, right[kept[e - T + 1:e + 1]])


def test_the_old_rule_reset_on_a_single_bad_stamp() -> None:
    """outlier_confirm_frames = 1 passes every jump on (the behaviour before the gate): the stamp-0 frame resets."""
    left, right = frames(N, 8, c=4)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    ls = stamps.copy()
    ls[BAD] = 0
    p = pipeline(num_taxels=4, outlier_confirm_frames=1)
    jobs = _run(p, ls, left, stamps, right, "live")
    assert p.sync_resets == 1 and p.drops.total() == 0
    assert len(jobs) < (N - 1 - T) // S + 1


@pytest.mark.parametrize("how", ["live", "epochs"])
def test_a_sustained_regression_still_resets(how: str) -> None:
    """A bag loop: the new timeline is confirmed by 3 frames, then the pipeline resets once; nothing is dropped."""
    left, right = frames(N, 9, c=4)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    stamps[BAD:] -= BAD * DT + 5_000_000_000  # the recording starts over, 5 s before its first stamp
    p = pipeline(num_taxels=4, keep_pairs=True)
    resets: list[str] = []
    p.on_reset = resets.append
    if how == "live":
        jobs = []
        for i in range(N):
            jobs += p.add("left", int(stamps[i]), left[i])
            jobs += p.add("right", int(stamps[i]), right[i])
            if i == BAD + 1:
                assert p.resets == 0  # two frames of the new timeline: still held back
            if i == BAD + 2:
                assert p.sync_resets == 1  # the third confirms it: reset
        jobs += p.flush()
        assert "left stamp regression" in resets[0] and p.reset_log == [(int(stamps[BAD]), resets[0])]
    else:
        jobs = _run(p, stamps, left, stamps, right, how)
    assert p.resets == 1 and len(resets) == 1 and len(p.reset_log) == 1
    assert p.drops.total() == 0 and p.sync.stats.dropped_total() == 0 and p.pairs_pushed == N
    ends = list(range(T - 1, BAD, S)) + list(range(BAD + T - 1, N, S))
    assert [j.stamp_ns for j in jobs] == [int(stamps[e]) for e in ends]
    for j, e in zip(jobs, ends, strict=True):
        assert j.generation == (0 if e < BAD else 1)
        np.testing.assert_array_equal(j.left, left[e - T + 1:e + 1])


def test_a_short_regression_burst_is_dropped_and_duplicates_are_counted() -> None:
    left, right = frames(N, 10, c=4)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    ls = stamps.copy()
    ls[BAD:BAD + 2] = [5 * DT, 6 * DT]  # two frames of an old timeline, fewer than outlier_confirm_frames
    ls[BAD + 10] = ls[BAD + 9]  # a repeated stamp
    p = pipeline(num_taxels=4)
    _run(p, ls, left, stamps, right, "live")
    assert p.resets == 0
    assert p.drops.as_dict() == {"left": {"bad_stamp": 2, "duplicate": 1}}


def test_pair_dt_of_a_constant_30ms_offset() -> None:
    """Right frames 30 ms after the left ones at 60 Hz: each right frame pairs with the left frame two periods later.

    Right r_i = t_i + 30 ms; its nearest left frame is t_{i+2} = t_i + 33.333334 ms (3.333334 ms away; t_{i+1} is
    13.33 ms away) and that left frame's nearest right frame is r_i, so left - right = +3.333334 ms for N - 2 pairs.
    """
    left, right = frames(N, 11, c=4)
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    rs = stamps + 30_000_000
    p = pipeline(num_taxels=4, keep_pairs=True)
    _run(p, stamps, left, rs, right, "live")
    assert p.pair_dt.summary() == pytest.approx(
        {"n": N - 2, "mean_ms": 3.333334, "median_ms": 3.333334, "p95_abs_ms": 3.333334, "max_abs_ms": 3.333334})
    np.testing.assert_array_equal(p.pair_stamps()[:, 0] - p.pair_stamps()[:, 1], 2 * DT - 30_000_000)
    st = p.sync.stats
    assert st.dropped["left"][DropReason.UNMATCHED] == 2 and st.dropped["right"][DropReason.UNMATCHED] == 2
    # with a slop below that residual every frame is dropped: no pair, and the counts say so
    tight = pipeline(num_taxels=4, slop_ns=3_000_000)
    _run(tight, stamps, left, rs, right, "live")
    assert tight.pairs_pushed == 0
    assert tight.pair_dt.summary() == {"n": 0, "mean_ms": None, "median_ms": None, "p95_abs_ms": None,
                                       "max_abs_ms": None}
    assert tight.sync.stats.dropped_total(DropReason.UNMATCHED) == 2 * N


def test_pair_dt_statistics_by_hand() -> None:
    p = pipeline(num_taxels=1, window=1, stride=1)
    dts = [-2, 4, 0, 6]  # ms, left - right
    for i, d in enumerate(dts):
        t = T0 + i * 20 * DT
        p.add("left", t + d * 1_000_000, np.zeros(1, np.float32))
        p.add("right", t, np.zeros(1, np.float32))
    p.flush()
    summary = p.pair_dt.summary()
    assert summary["n"] == 4 and summary["mean_ms"] == pytest.approx(2.0) and summary["median_ms"] == pytest.approx(2.0)
    assert summary["max_abs_ms"] == pytest.approx(6.0)
    assert summary["p95_abs_ms"] == pytest.approx(float(np.percentile([2, 4, 0, 6], 95)))


def test_pair_rate_of_a_100hz_stream() -> None:
    left, right = frames(200, 12, c=4)
    stamps = T0 + 10_000_000 * np.arange(200, dtype=np.int64)
    p = pipeline(num_taxels=4, slop_ns=4_000_000)
    assert p.pair_rate_hz() is None
    _run(p, stamps[:2], left, stamps[:2], right, "live")
    assert p.pair_rate_hz() is None  # two pairs are too few
    p = pipeline(num_taxels=4, slop_ns=4_000_000)
    _run(p, stamps, left, stamps + 1_000_000, right, "live")
    assert p.pair_rate_hz() == pytest.approx(100.0, rel=1e-6)
    assert rate_mismatch(p.pair_rate_hz(), 60.0, 0.05) == (
        "paired input rate 100.0 Hz differs from the model's 60.0 Hz by 67 % (tolerance 5 %)")


def test_rate_mismatch_is_the_one_rule() -> None:
    assert rate_mismatch(None, 60.0, 0.05) is None
    assert rate_mismatch(60.0, 60.0, 0.0) is None
    assert rate_mismatch(62.9, 60.0, 0.05) is None
    assert rate_mismatch(57.0, 60.0, 0.05) is None  # exactly 5 %: accepted
    assert rate_mismatch(30.0, 60.0, 0.05) == (
        "paired input rate 30.0 Hz differs from the model's 60.0 Hz by 50 % (tolerance 5 %)")
    assert rate_mismatch(90.0, 60.0, 0.1) == (
        "paired input rate 90.0 Hz differs from the model's 60.0 Hz by 50 % (tolerance 10 %)")
    with pytest.raises(ValueError, match="model_hz must be > 0"):
        rate_mismatch(60.0, 0.0, 0.05)


def test_node_yaml_declares_the_outlier_and_rate_settings() -> None:
    s = StreamSettings.from_node_config()
    assert (s.outlier_ns, s.outlier_confirm_frames, s.rate_tolerance) == (1_000_000_000, 3, 0.05)
    p = StreamPipeline.from_settings(s, 4)
    assert (p.gate.outlier_ns, p.gate.regression_tolerance_ns, p.gate.confirm_frames) == (
        1_000_000_000, s.regression_tolerance_ns, 3)
    assert s.resample is False and p.resamplers is None  # resampling is opt-in (test_resample.py)
