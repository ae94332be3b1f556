"""RollingWindow: time order across wrap-around, zero-copy views, stride cadence, resets, validation."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from biview_touch_ros.stream.window import RollingWindow


def frame(value: float, channels: int = 3) -> np.ndarray:
    """A (C,) float32 frame whose channel j holds value + j / 10 (so rows are distinguishable)."""
    return (value + np.arange(channels) / 10.0).astype(np.float32)


def test_time_order_after_wrap_around() -> None:
    T, C = 4, 3
    w = RollingWindow(T, C, stride=1)
    for n in range(11):  # wraps the ring more than twice
        w.push(frame(n, C), stamp_ns=1000 + n)
        if n >= T - 1:
            expected = np.stack([frame(k, C) for k in range(n - T + 1, n + 1)])
            np.testing.assert_array_equal(w.latest(), expected)
            np.testing.assert_array_equal(w.latest_stamps(), 1000 + np.arange(n - T + 1, n + 1))
    assert w.latest_stamps().dtype == np.int64
    assert w.count == T and w.frames_since_reset == 11 and w.last_stamp_ns == 1010


def test_latest_is_a_read_only_zero_copy_view() -> None:
    w = RollingWindow(5, 2, stride=1)
    for n in range(7):
        w.push(frame(n, 2), n)
    view = w.latest()
    assert view.shape == (5, 2) and view.dtype == np.float32
    assert np.shares_memory(view, w.buffer)
    assert np.shares_memory(w.latest_stamps(), w._stamps)
    with pytest.raises(ValueError):
        view[0, 0] = 1.0  # consumers cannot corrupt the ring
    # the buffer itself stays writable for the next push
    w.push(frame(7, 2), 7)
    np.testing.assert_array_equal(w.latest()[-1], frame(7, 2))


def test_latest_before_full_is_an_error() -> None:
    w = RollingWindow(3, 2, stride=1)
    w.push(frame(0, 2), 0)
    with pytest.raises(RuntimeError, match=r"1/3 frames"):
        w.latest()
    with pytest.raises(RuntimeError, match="not full"):
        w.latest_stamps()


@pytest.mark.parametrize(("T", "S"), [(5, 3), (4, 1), (3, 7)])
def test_stride_cadence(T: int, S: int) -> None:
    w = RollingWindow(T, 2, stride=S)
    due = [n for n in range(40) if w.push(frame(n, 2), n)]
    # first due when first full (frame index T-1), then every S frames
    assert due == list(range(T - 1, 40, S))


def test_reset_on_stamp_regression() -> None:
    w = RollingWindow(3, 2, stride=1)
    for n in range(5):
        w.push(frame(n, 2), 100 + n)
    assert w.is_full and w.resets == 0
    assert w.push(frame(9, 2), 50) is False  # older than the last stamp: reset first, then store
    assert w.resets == 1 and "regression" in (w.last_reset_reason or "")
    assert w.count == 1 and not w.is_full and w.last_stamp_ns == 50
    # a fresh window must fill again before it is due; no old frame leaks into it
    assert w.push(frame(10, 2), 51) is False
    assert w.push(frame(11, 2), 52) is True
    np.testing.assert_array_equal(w.latest(), np.stack([frame(9, 2), frame(10, 2), frame(11, 2)]))
    np.testing.assert_array_equal(w.latest_stamps(), [50, 51, 52])


def test_reset_on_stale_gap_and_not_at_the_limit() -> None:
    w = RollingWindow(2, 1, stride=1, stale_after_ns=100)
    w.push(np.zeros(1, np.float32), 0)
    assert w.push(np.zeros(1, np.float32), 100) is True  # gap == limit: not stale
    assert w.resets == 0
    assert w.push(np.ones(1, np.float32), 201) is False  # gap 101 > 100: stale -> reset
    assert w.resets == 1 and "stale" in (w.last_reset_reason or "")
    assert w.count == 1
    assert w.push(np.ones(1, np.float32), 250) is True
    np.testing.assert_array_equal(w.latest_stamps(), [201, 250])


def test_manual_reset_keeps_the_buffers() -> None:
    w = RollingWindow(2, 2, stride=1)
    buf = w.buffer
    w.push(frame(0, 2), 0)
    w.push(frame(1, 2), 1)
    w.reset()
    assert w.count == 0 and w.last_stamp_ns is None and w.resets == 1
    assert w.buffer is buf
    w.push(frame(2, 2), 0)  # after an explicit reset an older stamp is fine
    assert w.resets == 1


def test_duplicate_stamp_is_ignored_and_counted() -> None:
    w = RollingWindow(2, 2, stride=1)
    w.push(frame(0, 2), 10)
    assert w.push(frame(5, 2), 10) is False
    assert w.duplicates == 1 and w.count == 1 and w.resets == 0
    w.push(frame(1, 2), 11)
    np.testing.assert_array_equal(w.latest(), np.stack([frame(0, 2), frame(1, 2)]))


def test_bad_shape_names_the_expected_shape() -> None:
    w = RollingWindow(4, 290, stride=2)
    with pytest.raises(ValueError, match=r"\(290,\)"):
        w.push(np.zeros(289, np.float32), 0)
    with pytest.raises(ValueError, match=r"\(1, 290\).*\(290,\)"):
        w.push(np.zeros((1, 290), np.float32), 0)
    with pytest.raises(ValueError, match="numpy array"):
        w.push([0.0] * 290, 0)  # type: ignore[arg-type]
    assert w.count == 0


def test_bad_dtype_stamp_and_values() -> None:
    w = RollingWindow(2, 3, stride=1)
    with pytest.raises(ValueError, match="complex128 cannot be stored as float32"):
        w.push(np.zeros(3, np.complex128), 0)
    with pytest.raises(ValueError, match="integer"):
        w.push(np.zeros(3, np.float32), 1.5)  # type: ignore[arg-type]
    bad = np.array([0.0, np.nan, 1.0], np.float32)
    with pytest.raises(ValueError, match="NaN or inf"):
        w.push(bad, 0)
    assert w.count == 0  # rejected frames change nothing
    w.push(np.array([1, 2, 3], np.int16), 0)  # integers cast to the window dtype
    np.testing.assert_array_equal(w.buffer[0], [1.0, 2.0, 3.0])
    lenient = RollingWindow(1, 3, stride=1, allow_nonfinite=True)
    assert lenient.push(bad, 0) is True


@pytest.mark.parametrize(
    "kwargs",
    [{"length": 0, "channels": 2, "stride": 1}, {"length": 2, "channels": 0, "stride": 1},
     {"length": 2, "channels": 2, "stride": 0}, {"length": 2.0, "channels": 2, "stride": 1},
     {"length": 2, "channels": 2, "stride": 1, "stale_after_ns": 0}],
)
def test_constructor_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="RollingWindow"):
        RollingWindow(**kwargs)


def test_push_allocates_no_arrays() -> None:
    C = 4096  # large frames: any per-push array (>= 16 KiB) would dominate the measurement noise
    w = RollingWindow(60, C, stride=10)
    frames = np.random.default_rng(0).random((50, C), dtype=np.float32)
    for n in range(70):
        w.push(frames[n % 50], n)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        for n in range(70, 2070):
            w.push(frames[n % 50], n)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - base < C * 4 // 2
    assert current - base < 1024
