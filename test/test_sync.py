"""TimeSynchronizer: every property of DESIGN.md §4 "Time sync", against a brute-force reference."""

from __future__ import annotations

import json
import random
import threading
from collections.abc import Iterable

import numpy as np
import pytest

from biview_touch_ros.stream.sync import DropReason, Pair, StampGate, TimeSynchronizer, screen_stamps, stream_epochs

MS = 1_000_000
PERIOD = 16_666_667  # 60 Hz, ns


def reference_pairs(left: list[int], right: list[int], slop: int) -> list[tuple[int, int]]:
    """Brute-force mutual-nearest matching within slop (ties -> earlier stamp): the stated rule."""

    def nearest(x: int, others: list[int]) -> int | None:
        return min(others, key=lambda s: (abs(s - x), s)) if others else None

    out = []
    for lt in left:
        rt = nearest(lt, right)
        if rt is not None and nearest(rt, left) == lt and abs(lt - rt) <= slop:
            out.append((lt, rt))
    return out


def run(sync: TimeSynchronizer, events: Iterable[tuple[str, int]], flush: bool = True) -> list[Pair]:
    pairs: list[Pair] = []
    for side, stamp in events:
        pairs.extend(sync.add(side, stamp, (side, stamp)))
    if flush:
        pairs.extend(sync.flush())
    return pairs


def stamps_of(pairs: list[Pair]) -> list[tuple[int, int]]:
    return [(p.left_stamp_ns, p.right_stamp_ns) for p in pairs]


def interleave(left: list[int], right: list[int], rng: random.Random) -> list[tuple[str, int]]:
    """A random arrival order that keeps each stream's own order."""
    out, i, j = [], 0, 0
    while i < len(left) or j < len(right):
        if j >= len(right) or (i < len(left) and rng.random() < 0.5):
            out.append(("left", left[i]))
            i += 1
        else:
            out.append(("right", right[j]))
            j += 1
    return out


def by_stamp(left: list[int], right: list[int]) -> list[tuple[str, int]]:
    return sorted([("left", t) for t in left] + [("right", t) for t in right], key=lambda e: (e[1], e[0]))


def assert_accounted(sync: TimeSynchronizer) -> None:
    """After flush every received frame is in a pair or in exactly one drop counter."""
    st = sync.stats
    assert 2 * st.pairs + st.dropped_total() == st.received["left"] + st.received["right"]
    assert st.queued == {"left": 0, "right": 0}


# ---------------------------------------------------------------------------------------- pairing
def test_exact_pairing_emits_immediately() -> None:
    sync = TimeSynchronizer(slop_ns=2 * MS)
    stamps = [k * PERIOD for k in range(100)]
    for t in stamps:
        assert sync.add("left", t, ("L", t)) == []
        (pair,) = sync.add("right", t, ("R", t))  # equal stamps settle at once: zero added latency
        assert pair == Pair(stamp_ns=t, left_stamp_ns=t, right_stamp_ns=t, left=("L", t), right=("R", t))
    assert sync.flush() == []
    st = sync.stats
    assert st.pairs == 100 and st.dropped_total() == 0 and st.received == {"left": 100, "right": 100}


def test_jittered_pairing_matches_reference_and_pairs_everything() -> None:
    rng = np.random.default_rng(1)
    n = 300
    base = 10 * MS + np.arange(n) * PERIOD
    left = (base + rng.integers(-2 * MS, 2 * MS, n)).tolist()
    right = (base + 4 * MS + rng.integers(-2 * MS, 2 * MS, n)).tolist()  # clock offset + jitter: dt in (0, 8) ms
    sync = TimeSynchronizer(slop_ns=8 * MS)
    pairs = run(sync, by_stamp(left, right))
    assert stamps_of(pairs) == reference_pairs(left, right, 8 * MS)
    assert len(pairs) == n
    assert all(p.stamp_ns == max(p.left_stamp_ns, p.right_stamp_ns) for p in pairs)
    assert all(abs(p.dt_ns) <= 8 * MS for p in pairs)
    assert all(p.left == ("left", p.left_stamp_ns) and p.right == ("right", p.right_stamp_ns) for p in pairs)
    assert_accounted(sync)


@pytest.mark.parametrize("sign", [1, -1])
def test_slop_boundary_is_inclusive(sign: int) -> None:
    slop = 5 * MS
    t0 = 1_000 * MS
    at = TimeSynchronizer(slop_ns=slop)
    pairs = run(at, [("left", t0), ("right", t0 + sign * slop)])
    assert stamps_of(pairs) == [(t0, t0 + sign * slop)]  # |dt| == slop pairs

    over = TimeSynchronizer(slop_ns=slop)
    assert run(over, [("left", t0), ("right", t0 + sign * (slop + 1))]) == []  # slop + 1 ns does not
    st = over.stats
    assert st.dropped["left"][DropReason.UNMATCHED] == 1 and st.dropped["right"][DropReason.UNMATCHED] == 1


def test_zero_slop_pairs_only_equal_stamps() -> None:
    sync = TimeSynchronizer(slop_ns=0)
    pairs = run(sync, [("left", 10), ("right", 10), ("left", 20), ("right", 21)])
    assert stamps_of(pairs) == [(10, 10)]


def test_nearest_partner_wins_and_equal_distance_goes_to_the_earlier_frame() -> None:
    sync = TimeSynchronizer(slop_ns=10)
    # right 9 is nearer to left 10 than to left 0; left 0 has no other partner -> unmatched
    assert stamps_of(run(sync, [("left", 0), ("left", 10), ("right", 9)])) == [(10, 9)]
    tie = TimeSynchronizer(slop_ns=10)
    assert stamps_of(run(tie, [("left", 0), ("right", 5), ("left", 10)])) == [(0, 5)]
    assert tie.stats.dropped["left"][DropReason.UNMATCHED] == 1


def test_output_is_independent_of_arrival_interleaving() -> None:
    rng = random.Random(7)
    for _ in range(60):
        left = sorted(set(rng.randrange(0, 2_000) for _ in range(rng.randint(0, 40))))
        right = sorted(set(rng.randrange(0, 2_000) for _ in range(rng.randint(0, 40))))
        slop = rng.randint(0, 60)
        expected = reference_pairs(left, right, slop)
        for _ in range(4):
            sync = TimeSynchronizer(slop_ns=slop, queue_size=200)
            pairs = run(sync, interleave(left, right, rng))
            assert stamps_of(pairs) == expected
            assert_accounted(sync)


def test_pairs_are_strictly_increasing_in_both_stamps() -> None:
    rng = np.random.default_rng(3)
    left = np.sort(rng.choice(10_000_000, 400, replace=False)).tolist()
    right = np.sort(rng.choice(10_000_000, 150, replace=False)).tolist()
    pairs = run(TimeSynchronizer(slop_ns=40_000, queue_size=1000), interleave(left, right, random.Random(0)))
    assert len(pairs) > 20
    for a, b in zip(pairs, pairs[1:], strict=False):
        assert a.left_stamp_ns < b.left_stamp_ns and a.right_stamp_ns < b.right_stamp_ns and a.stamp_ns < b.stamp_ns


# ---------------------------------------------------------------------------------------- faults
def test_one_glove_stream_stopping_keeps_memory_bounded_and_recovers() -> None:
    q = 20
    sync = TimeSynchronizer(slop_ns=2 * MS, queue_size=q)
    stamps = [k * PERIOD for k in range(200)]
    pairs: list[Pair] = []
    max_queued = 0
    for k, t in enumerate(stamps):
        pairs += sync.add("left", t, k)
        if k < 50 or k >= 150:  # the right glove is silent for frames 50..149
            pairs += sync.add("right", t, k)
        max_queued = max(max_queued, max(sync.stats.queued.values()))
    pairs += sync.flush()
    assert max_queued <= q
    assert [p.left for p in pairs] == list(range(50)) + list(range(150, 200))
    st = sync.stats
    # the oldest waiting lefts were evicted (frame 150's left arrives before its right: one more);
    # the rest were settled unmatched when the right glove came back
    assert st.dropped["left"][DropReason.OVERFLOW] == 100 - q + 1
    assert st.dropped["left"][DropReason.UNMATCHED] == q - 1
    assert_accounted(sync)


def test_dropped_frames_on_one_side() -> None:
    stamps = [k * PERIOD + 1 for k in range(90)]
    right = [t + 1 * MS for k, t in enumerate(stamps) if k % 3 != 1]  # every third right frame lost
    sync = TimeSynchronizer(slop_ns=3 * MS)
    pairs = run(sync, by_stamp(stamps, right))
    assert stamps_of(pairs) == [(r - 1 * MS, r) for r in right]
    assert sync.stats.dropped["left"][DropReason.UNMATCHED] == 30
    assert sync.stats.dropped["right"] == {r: 0 for r in DropReason}


def test_duplicate_stamps_never_overwrite() -> None:
    sync = TimeSynchronizer(slop_ns=MS)
    assert sync.add("left", 100, "first") == []
    assert sync.add("left", 100, "second") == []  # queued duplicate
    (pair,) = sync.add("right", 100, "r")
    assert pair.left == "first"
    assert sync.add("left", 100, "third") == []  # duplicate of an emitted frame
    assert sync.add("right", 100, "r2") == []
    st = sync.stats
    assert st.dropped["left"][DropReason.DUPLICATE] == 2 and st.dropped["right"][DropReason.DUPLICATE] == 1
    assert st.pairs == 1


def test_out_of_order_arrival_is_inserted_in_order() -> None:
    left = [k * PERIOD for k in range(10)]
    right = [t + MS for t in left]
    in_order = stamps_of(run(TimeSynchronizer(slop_ns=2 * MS), by_stamp(left, right)))
    # left frames 3 and 4 arrive swapped, both before right 3: nothing about them is decided yet
    events = by_stamp(left, right)
    i3, i4 = events.index(("left", left[3])), events.index(("left", left[4]))
    events[i3], events[i4] = events[i4], events[i3]
    events.remove(("right", right[3]))
    events.insert(events.index(("left", left[3])) + 1, ("right", right[3]))
    sync = TimeSynchronizer(slop_ns=2 * MS)
    assert stamps_of(run(sync, events)) == in_order
    assert sync.stats.dropped_total() == 0 and sync.stats.resets == 0


def test_reorder_window_pairs_shuffled_arrivals_exactly() -> None:
    rng = random.Random(11)
    for trial in range(40):
        reorder = rng.choice([0, 5, 40, 200])
        left = sorted(set(rng.randrange(0, 3_000) for _ in range(rng.randint(1, 50))))
        right = sorted(set(rng.randrange(0, 3_000) for _ in range(rng.randint(1, 50))))
        slop = rng.randint(0, 60)
        # arrival time = stamp + delay in [0, reorder]: a frame is never overtaken by more than reorder
        arrivals = [
            (t + rng.randint(0, reorder), side, t) for side, ts in (("left", left), ("right", right)) for t in ts
        ]
        events = [(side, t) for _, side, t in sorted(arrivals)]
        sync = TimeSynchronizer(slop_ns=slop, queue_size=500, reorder_ns=reorder, regression_tolerance_ns=10_000)
        assert stamps_of(run(sync, events)) == reference_pairs(left, right, slop), trial
        assert sync.stats.dropped_total(DropReason.LATE) == 0
        assert_accounted(sync)


def test_without_reorder_window_an_overtaken_frame_is_counted_not_mispaired() -> None:
    left = [k * PERIOD for k in range(6)]
    right = [t + MS for t in left]
    events = by_stamp(left, right)
    i3, i4 = events.index(("left", left[3])), events.index(("left", left[4]))
    events[i3], events[i4] = events[i4], events[i3]  # right 3 now sees left 4 but not left 3
    sync = TimeSynchronizer(slop_ns=2 * MS)
    pairs = run(sync, events)
    assert all(abs(p.dt_ns) == MS for p in pairs)  # every emitted pair is a true pair
    st = sync.stats
    assert st.pairs == 5 and st.dropped["left"][DropReason.UNMATCHED] + st.dropped["right"][DropReason.UNMATCHED] == 2
    # the same arrivals with a one-frame reorder window pair everything
    tolerant = TimeSynchronizer(slop_ns=2 * MS, reorder_ns=PERIOD)
    assert stamps_of(run(tolerant, events)) == list(zip(left, right, strict=True))


def test_frame_older_than_the_last_emitted_pair_is_late() -> None:
    sync = TimeSynchronizer(slop_ns=2 * MS)
    run(sync, [("left", 0), ("right", 0), ("left", 10 * MS), ("right", 10 * MS)], flush=False)
    assert sync.stats.pairs == 2
    assert sync.add("left", 5 * MS, "too late") == []  # within tolerance, but its slot is decided
    assert sync.add("right", 5 * MS, "too late") == []
    st = sync.stats
    assert st.dropped["left"][DropReason.LATE] == 1 and st.dropped["right"][DropReason.LATE] == 1
    assert st.resets == 0
    # the stream continues normally
    assert stamps_of(run(sync, [("left", 20 * MS), ("right", 20 * MS)])) == [(20 * MS, 20 * MS)]


def test_stamp_regression_resets_queues_and_notifies() -> None:
    resets: list[str] = []
    sync = TimeSynchronizer(slop_ns=2 * MS, on_reset=resets.append, regression_tolerance_ns=100 * MS)
    first = [k * PERIOD for k in range(30)]
    pairs = run(sync, by_stamp(first, first), flush=False)
    sync.add("left", 30 * PERIOD, "pending")  # waits for a right partner
    assert len(pairs) == 30 and resets == []
    # bag loop: stamps jump back to the start
    assert sync.add("left", 0, "looped") == []
    assert len(resets) == 1 and "left stamp regression" in resets[0]
    st = sync.stats
    assert st.resets == 1 and st.dropped["left"][DropReason.RESET] == 1
    # the new epoch pairs from scratch; the looped frame is not LATE or DUPLICATE
    (pair,) = sync.add("right", 0, "r0")
    assert (pair.left, pair.right) == ("looped", "r0")
    # a backward step within the tolerance is not a regression
    sync.add("left", 60 * MS, "a")
    sync.add("left", 10 * MS, "b")
    assert sync.stats.resets == 1


def test_explicit_reset() -> None:
    reasons: list[str] = []
    sync = TimeSynchronizer(slop_ns=MS, on_reset=reasons.append)
    sync.add("left", 5, None)
    sync.add("left", 9, None)  # both wait for a right partner
    sync.reset("downstream restarted")
    assert reasons == ["downstream restarted"]
    st = sync.stats
    assert st.resets == 1 and st.dropped_total(DropReason.RESET) == 2 and st.queued == {"left": 0, "right": 0}
    assert stamps_of(run(sync, [("left", 1), ("right", 1)])) == [(1, 1)]  # history forgotten


def test_bounded_memory_under_10x_rate_mismatch() -> None:
    fast = [k * PERIOD // 10 for k in range(6000)]  # 600 Hz for 10 s
    slow = [k * PERIOD + 123 for k in range(600)]  # 60 Hz
    sync = TimeSynchronizer(slop_ns=PERIOD // 20, queue_size=40)
    pairs: list[Pair] = []
    peak = 0
    for side, t in by_stamp(fast, slow):
        pairs += sync.add(side, t, t)
        peak = max(peak, *sync.stats.queued.values())
    pairs += sync.flush()
    assert peak <= 12  # unmatched fast frames are settled and dropped every slow period
    assert len(pairs) == len(slow)
    st = sync.stats
    assert st.dropped["left"][DropReason.UNMATCHED] == len(fast) - len(slow)
    assert st.dropped_total(DropReason.OVERFLOW) == 0
    # the same streams with a slow side that lags by 1 s: the bound holds (oldest evicted)
    lagged = TimeSynchronizer(slop_ns=PERIOD // 20, queue_size=40)
    events = [("left", t) for t in fast[:600]] + [("right", t) for t in slow[:60]]
    peak = 0
    for side, t in events:
        lagged.add(side, t, t)
        peak = max(peak, *lagged.stats.queued.values())
    assert peak <= 40 and lagged.stats.dropped["left"][DropReason.OVERFLOW] > 0


# ---------------------------------------------------------------------------------------- callbacks, threads
def test_callbacks_run_outside_the_lock_and_may_call_add() -> None:
    delivered: list[Pair] = []
    sync: TimeSynchronizer

    def on_pair(pair: Pair) -> None:
        delivered.append(pair)
        # another thread must be able to take the lock while the callback runs
        t = threading.Thread(target=lambda: sync.stats)
        t.start()
        t.join(2.0)
        assert not t.is_alive(), "stats blocked: the callback runs under the lock"
        if pair.left_stamp_ns == 0:  # re-entrant producer: emits one more pair from inside the callback
            sync.add("left", 1000, "nested")
            sync.add("right", 1000, "nested")

    sync = TimeSynchronizer(slop_ns=10, on_pair=on_pair)
    result: list[list[Pair]] = []
    worker = threading.Thread(target=lambda: result.append(run(sync, [("left", 0), ("right", 0)], flush=False)))
    worker.start()
    worker.join(5.0)
    assert not worker.is_alive(), "deadlock: add() from inside on_pair never returned"
    assert stamps_of(delivered) == [(0, 0), (1000, 1000)]  # nested pair delivered after the current one
    assert stamps_of(result[0]) == [(0, 0)]  # each add() returns only its own pairs


def test_reset_callback_may_call_add() -> None:
    sync: TimeSynchronizer
    seen: list[str] = []

    def on_reset(reason: str) -> None:
        seen.append(reason)
        sync.add("right", 5, "from callback")

    sync = TimeSynchronizer(slop_ns=10, on_reset=on_reset, regression_tolerance_ns=0)
    sync.add("left", 100, None)
    worker = threading.Thread(target=lambda: sync.add("left", 5, None))
    worker.start()
    worker.join(5.0)
    assert not worker.is_alive()
    assert len(seen) == 1 and sync.stats.pairs == 1


def test_callback_exception_propagates_and_does_not_wedge_delivery() -> None:
    calls: list[Pair] = []

    def on_pair(pair: Pair) -> None:
        calls.append(pair)
        if len(calls) == 1:
            raise RuntimeError("consumer failed")

    sync = TimeSynchronizer(slop_ns=0, on_pair=on_pair)
    sync.add("left", 1, None)
    with pytest.raises(RuntimeError, match="consumer failed"):
        sync.add("right", 1, None)
    sync.add("left", 2, None)
    sync.add("right", 2, None)
    assert [p.left_stamp_ns for p in calls] == [1, 2]


def test_two_producer_threads() -> None:
    n = 1500
    rng = np.random.default_rng(5)
    base = np.arange(n) * PERIOD
    left = (base + rng.integers(0, 2 * MS, n)).tolist()
    right = (base + rng.integers(0, 2 * MS, n)).tolist()
    delivered: list[Pair] = []
    sync = TimeSynchronizer(slop_ns=3 * MS, queue_size=2 * n, on_pair=delivered.append)
    returned: dict[str, list[Pair]] = {"left": [], "right": []}
    barrier = threading.Barrier(2)

    def produce(side: str, stamps: list[int]) -> None:
        barrier.wait()
        for t in stamps:
            returned[side].extend(sync.add(side, t, (side, t)))

    threads = [threading.Thread(target=produce, args=a) for a in (("left", left), ("right", right))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30.0)
    assert not any(t.is_alive() for t in threads)
    tail = sync.flush()
    expected = reference_pairs(left, right, 3 * MS)
    # any interleaving of in-order streams gives the offline result
    assert stamps_of(delivered) == expected
    assert sorted(stamps_of(returned["left"] + returned["right"] + tail)) == expected
    assert_accounted(sync)


# ---------------------------------------------------------------------------------------- config, validation, stats
def test_from_config_and_stats_dict() -> None:
    sync = TimeSynchronizer.from_config(
        {"slop_ms": 5, "queue_size": 7, "regression_tolerance_ms": 250, "reorder_ms": 0.5}
    )
    assert (sync.slop_ns, sync.queue_size, sync.regression_tolerance_ns) == (5 * MS, 7, 250 * MS)
    assert sync.reorder_ns == MS // 2
    run(sync, [("left", 0), ("left", 0), ("right", 1)])
    d = sync.stats.as_dict()
    assert d["pairs"] == 1 and d["dropped"]["left"]["duplicate"] == 1 and d["received"] == {"left": 2, "right": 1}
    json.dumps(d)  # diagnostics-ready
    with pytest.raises(ValueError, match="unknown key.*slop"):
        TimeSynchronizer.from_config({"slop_ms": 5, "slop": 3})
    with pytest.raises(ValueError, match="missing required key 'slop_ms'"):
        TimeSynchronizer.from_config({"queue_size": 3})
    with pytest.raises(ValueError, match="slop_ms"):
        TimeSynchronizer.from_config({"slop_ms": -1})


def test_stats_is_a_copy() -> None:
    sync = TimeSynchronizer(slop_ns=1)
    st = sync.stats
    st.dropped["left"][DropReason.LATE] = 99
    st.received["left"] = 99
    assert sync.stats.dropped["left"][DropReason.LATE] == 0 and sync.stats.received["left"] == 0


def test_input_validation() -> None:
    sync = TimeSynchronizer(slop_ns=1)
    with pytest.raises(ValueError, match="side must be 'left' or 'right', got 'middle'"):
        sync.add("middle", 1, None)
    with pytest.raises(TypeError, match="integer number of nanoseconds"):
        sync.add("left", 1.5, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=">= 0"):
        sync.add("left", -1, None)
    sync.add("left", np.int64(3), None)  # numpy integers are fine
    with pytest.raises(ValueError, match="slop_ns must be >= 0"):
        TimeSynchronizer(slop_ns=-1)
    with pytest.raises(ValueError, match="queue_size must be >= 1"):
        TimeSynchronizer(slop_ns=1, queue_size=0)
    with pytest.raises(ValueError, match="reorder_ns .* must not exceed regression_tolerance_ns"):
        TimeSynchronizer(slop_ns=1, reorder_ns=10, regression_tolerance_ns=5)
    with pytest.raises(TypeError, match="on_pair must be callable"):
        TimeSynchronizer(slop_ns=1, on_pair=3)  # type: ignore[arg-type]


def test_stream_epochs_follow_the_regression_rule() -> None:
    # a step back within the tolerance stays in the epoch and does not lower its newest stamp
    assert stream_epochs([0, 10, 20, 16, 21, 0, 10, 3], regression_tolerance_ns=5).tolist() == [0, 0, 0, 0, 0, 1, 1, 2]
    assert stream_epochs([], regression_tolerance_ns=5).dtype == np.int64


# ----------------------------------------------------------------------------- the stamp gate

T0 = 1_000_000_000_000
HOUR = 3_600_000_000_000


def gate_verdicts(stamps: list[int], **kw) -> list[str]:
    return screen_stamps(np.array(stamps, np.int64), outlier_ns=1000 * MS, regression_tolerance_ns=500 * MS,
                         **kw).tolist()


def test_stamp_gate_drops_single_outliers_and_confirms_new_timelines() -> None:
    t = [T0 + i * PERIOD for i in range(10)]
    ok = [""] * 10
    assert gate_verdicts(t) == ok
    assert gate_verdicts(t[:4] + [0] + t[5:]) == ok[:4] + ["bad_stamp"] + ok[5:]
    assert gate_verdicts(t[:4] + [t[4] + HOUR] + t[5:]) == ok[:4] + ["bad_stamp"] + ok[5:]
    # two jumps that do not continue each other (0, then +1 h): two outliers
    assert gate_verdicts(t[:4] + [0, t[5] + HOUR] + t[6:]) == ok[:4] + ["bad_stamp"] * 2 + ok[6:]
    # a regression of two frames is dropped, three consecutive frames are a new timeline (kept: the synchronizer resets)
    loop = [T0 - 5_000_000_000 + i * PERIOD for i in range(5)]
    assert gate_verdicts(t[:5] + loop[:2] + t[5:]) == ok[:5] + ["bad_stamp"] * 2 + ok[5:]
    assert gate_verdicts(t[:5] + loop) == ok[:5] + [""] * 5
    assert gate_verdicts(t[:5] + loop, confirm_frames=6) == ok[:5] + ["bad_stamp"] * 5  # never confirmed
    # a forward jump (a 2 s stall) is held back, then confirmed: nothing lost
    assert gate_verdicts(t[:5] + [s + 2_000_000_000 for s in t[5:]]) == ok
    # repeated stamps: duplicates, even of a bad stamp (a run of zeros never confirms)
    assert gate_verdicts(t[:3] + [t[2]] + t[3:]) == ok[:3] + ["duplicate"] + ok[3:]
    assert gate_verdicts(t[:4] + [0, 0, 0, 0] + t[4:]) == ok[:4] + ["bad_stamp"] + ["duplicate"] * 3 + ok[4:]
    # a step back within the regression tolerance is the synchronizer's business (late / out of order)
    assert gate_verdicts(t[:5] + [t[3] + 1] + t[5:]) == ok[:5] + [""] + ok[5:]
    # confirm_frames = 1 is the old rule: every stamp passes
    assert gate_verdicts(t[:4] + [0] + t[5:], confirm_frames=1) == ok


def test_stamp_gate_releases_in_order_and_per_side() -> None:
    gate = StampGate(outlier_ns=1000 * MS, regression_tolerance_ns=500 * MS, confirm_frames=2)
    assert gate.offer("left", T0, "a") == ([(T0, "a")], [])
    assert gate.offer("right", 5, "r") == ([(5, "r")], [])  # each side has its own history
    assert gate.offer("left", 7, "b") == ([], [])  # held back
    assert gate.held("left") == 1 and gate.newest("left") == T0
    assert gate.offer("left", 8, "c") == ([(7, "b"), (8, "c")], [])  # confirmed: released in order
    assert gate.newest("left") == 8
    assert gate.offer("left", 8, "d") == ([], [(8, "d", "duplicate")])
    assert gate.offer("left", T0 + HOUR, "e") == ([], [])
    assert gate.flush() == [("left", T0 + HOUR, "e", "bad_stamp")]
    assert gate.offer("left", T0, "f") == ([], [])  # the history stays after a flush
    assert gate.clear() == [("left", T0, "f", "bad_stamp")]
    assert gate.offer("left", T0, "g") == ([(T0, "g")], [])
    with pytest.raises(ValueError, match="confirm_frames must be >= 1"):
        StampGate(confirm_frames=0)
