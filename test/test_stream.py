"""The one frame -> pair -> window path (biview_touch_ros.stream), shared by node, replay and window cache."""

from __future__ import annotations

import random

import numpy as np
import pytest
from test_sync import reference_pairs

from biview_touch_ros.stream import StreamPipeline, epoch_frames, merged_frames, stream_recording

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
