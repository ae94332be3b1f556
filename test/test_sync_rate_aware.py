"""Rate-aware settling of the TimeSynchronizer (``min_spacing_ns``): same pairs, no one-period wait.

The reference is a brute-force mutual-nearest matching written here (not the synchronizer's code):
for streams whose consecutive stamps per side are at least ``min_spacing_ns`` apart, the online
pairs must equal it for every arrival interleaving, and no pair may be released later than under
the old rule (``min_spacing_ns`` = 1). Frames that break the bound are counted and never break
the pair order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.stream.pipeline import ResampleGrid, StreamPipeline
from biview_touch_ros.stream.settings import (
    INFERENCE_NODE,
    NodeSettings,
    StreamSettings,
    frame_spacing_ns,
)
from biview_touch_ros.stream.sync import SIDES, TimeSynchronizer

MS = 1_000_000
PERIOD = 16_666_667  # 60 Hz, ns
SEEDS = 600


def mutual_nearest(left: list[int], right: list[int], slop: int) -> list[tuple[int, int]]:
    """Brute force: (l, r) pairs iff each is the other's nearest (ties: the earlier stamp) and |l - r| <= slop."""

    def nearest(x: int, others: list[int]) -> int | None:
        best = None
        for o in others:
            if best is None or abs(o - x) < abs(best - x) or (abs(o - x) == abs(best - x) and o < best):
                best = o
        return best

    return [(lt, rt) for lt in left if (rt := nearest(lt, right)) is not None
            and nearest(rt, left) == lt and abs(lt - rt) <= slop]


def in_bound_stream(rng: np.random.Generator, n: int, min_spacing: int, t0: int) -> list[int]:
    """(n,) stamps whose consecutive spacing is >= min_spacing: a rate near 60 Hz, jitter within the bound,
    some spacings exactly at the bound, some dropped frames."""
    period = PERIOD * (1.0 + rng.uniform(-0.02, 0.02))
    slack = max(0.0, period - min_spacing)
    spacing = np.maximum(min_spacing, np.round(period + rng.uniform(-slack, slack, n)).astype(np.int64))
    spacing[rng.random(n) < 0.1] = min_spacing
    drops = rng.random(n) < 0.05
    spacing[drops] += np.int64(round(period)) * rng.integers(1, 4, int(drops.sum()))
    return (t0 + np.concatenate([[0], np.cumsum(spacing[:-1])])).tolist()


def arrivals(rng: np.random.Generator, left: list[int], right: list[int], reorder: int) -> list[tuple[str, int]]:
    """In-order streams: a random interleaving of the two; with ``reorder`` > 0 every frame arrives with its own
    delay in [0, reorder) after its stamp (the reorder window's model: never overtaken by more than that)."""
    if reorder:
        timed = [(t + rng.uniform(0, reorder), side, t) for side, ts in (("left", left), ("right", right)) for t in ts]
        return [(side, t) for _, side, t in sorted(timed)]
    out, i, j = [], 0, 0
    while i < len(left) or j < len(right):
        if j >= len(right) or (i < len(left) and rng.random() < 0.5):
            out.append(("left", left[i]))
            i += 1
        else:
            out.append(("right", right[j]))
            j += 1
    return out


def run(sync: TimeSynchronizer, events: list[tuple[str, int]]) -> tuple[list[tuple[int, int]], dict]:
    """Feed, then flush: (pair stamps in emission order, {pair: index of the arrival that released it})."""
    pairs, released = [], {}
    for k, (side, stamp) in enumerate(events):
        for p in sync.add(side, stamp, (side, stamp)):
            pairs.append((p.left_stamp_ns, p.right_stamp_ns))
            released[pairs[-1]] = k
    for p in sync.flush():
        pairs.append((p.left_stamp_ns, p.right_stamp_ns))
        released[pairs[-1]] = len(events)
    return pairs, released


def assert_accounted(sync: TimeSynchronizer) -> None:
    st = sync.stats
    assert 2 * st.pairs + st.dropped_total() == st.received["left"] + st.received["right"]


# ---------------------------------------------------------------------------------------- the property
@pytest.mark.parametrize("coarse", [False, True], ids=["ns", "coarse-grid"])
def test_random_in_bound_streams_pair_exactly_as_offline_and_never_later(coarse: bool) -> None:
    """Random rates near 60 Hz, jitter within the bound, offsets, drops, interleavings and reorder windows:
    the rate-aware pairs are the brute-force mutual-nearest matching. On a coarse 1 ms grid distances tie
    often (ties go to the earlier frame)."""
    released_earlier = 0
    for seed in range(SEEDS):
        rng = np.random.default_rng(seed)
        jitter = int(rng.uniform(0.2, 6.0) * MS)
        min_spacing = (PERIOD - jitter) // MS * MS if coarse else PERIOD - jitter
        t0 = 10**15 + int(rng.integers(0, PERIOD))
        left = in_bound_stream(rng, int(rng.integers(2, 60)), min_spacing, t0)
        right = in_bound_stream(rng, int(rng.integers(2, 60)), min_spacing, t0 + int(rng.integers(-PERIOD, PERIOD)))
        if coarse:
            left = sorted({t // MS * MS for t in left})
            right = sorted({t // MS * MS for t in right})
            left = [t for k, t in enumerate(left) if k == 0 or t - left[k - 1] >= min_spacing]
            right = [t for k, t in enumerate(right) if k == 0 or t - right[k - 1] >= min_spacing]
        slop = int(rng.uniform(0, PERIOD)) // MS * MS if coarse else int(rng.uniform(0, PERIOD))
        reorder = int(rng.choice([0, 0, 0, int(rng.uniform(1, 2 * PERIOD))]))
        events = arrivals(rng, left, right, reorder)
        expected = mutual_nearest(left, right, slop)

        def make(spacing: int, slop: int = slop, reorder: int = reorder) -> TimeSynchronizer:
            return TimeSynchronizer(slop, queue_size=10_000, reorder_ns=reorder, regression_tolerance_ns=10**12,
                                    min_spacing_ns=spacing)

        fast = make(min_spacing)
        pairs, when = run(fast, events)
        assert pairs == expected, (seed, reorder)
        assert fast.stats.spacing_violations == {"left": 0, "right": 0}, seed
        assert fast.stats.min_spacing_ns == {"left": min_spacing, "right": min_spacing}
        assert_accounted(fast)
        old_pairs, old_when = run(make(1), events)
        assert old_pairs == expected, seed
        assert all(when[p] <= old_when[p] for p in pairs), seed  # never later than the old rule
        released_earlier += sum(when[p] < old_when[p] for p in pairs)
    assert released_earlier > SEEDS  # and usually earlier


# ---------------------------------------------------------------------------------------- latency
def test_a_near_simultaneous_pair_is_released_on_its_second_frame() -> None:
    """60 Hz gloves 1 ms apart, jitter bound 2 ms: the pair comes out of the right frame's add(); the old rule
    (min_spacing 1 ns) holds it until the next left frame, one period later."""
    spacing = frame_spacing_ns(60.0, 2.0)
    assert spacing == 16_666_666 - 2 * MS
    t0 = 10**15
    fast = TimeSynchronizer(8 * MS, min_spacing_ns=spacing)
    old = TimeSynchronizer(8 * MS)
    for k in range(5):
        lt, rt = t0 + k * PERIOD, t0 + k * PERIOD + MS
        assert fast.add("left", lt, "L") == []
        (pair,) = fast.add("right", rt, "R")
        assert (pair.left_stamp_ns, pair.right_stamp_ns, pair.stamp_ns) == (lt, rt, rt)
        waited = old.add("left", lt, "L")
        assert [(p.left_stamp_ns, p.right_stamp_ns) for p in waited] == ([] if k == 0 else [(lt - PERIOD, rt - PERIOD)])
        assert old.add("right", rt, "R") == []  # the old rule waits for the next left frame
    # either arrival order: the left frame arriving second releases it just the same
    assert fast.add("right", t0 + 5 * PERIOD + MS, "R") == []
    assert len(fast.add("left", t0 + 5 * PERIOD, "L")) == 1


def test_release_on_arrival_up_to_half_the_spacing_ties_to_the_earlier_frame() -> None:
    """Released at once iff |l - r| <= min_spacing / 2; at exactly half, an unseen frame could only tie, and the
    seen (earlier) one wins the tie; one ns more and it must wait for the next frame."""
    m = 12 * MS
    for dt, at_once in ((m // 2, True), (m // 2 + 1, False), (m // 2 - 1, True)):
        sync = TimeSynchronizer(8 * MS, min_spacing_ns=m)
        sync.add("left", 0, None)
        assert len(sync.add("right", dt, None)) == int(at_once), dt
        if not at_once:
            (pair,) = sync.add("left", 2 * m, None)  # the next left frame settles it
            assert (pair.left_stamp_ns, pair.right_stamp_ns) == (0, dt)


# ---------------------------------------------------------------------------------------- violations
def test_violating_frames_are_counted_and_the_pair_order_holds() -> None:
    m = frame_spacing_ns(60.0, 4.0)
    sync = TimeSynchronizer(8 * MS, min_spacing_ns=m)
    assert sync.add("left", 0, None) == []
    assert len(sync.add("right", MS, None)) == 1  # released at once: no left frame is due before 12.7 ms
    assert sync.add("left", 9 * MS, None) == []  # 9 ms after the previous left frame: breaks the bound
    st = sync.stats
    assert st.spacing_violations == {"left": 1, "right": 0}
    assert st.min_spacing_ns == {"left": 9 * MS, "right": 9 * MS}  # both sides now settle on 9 ms
    assert st.as_dict()["spacing_violations"] == {"left": 1, "right": 0}
    # a right frame could now come at 10 ms: the left frame waits for it instead of being dropped
    (pair,) = sync.add("right", 19 * MS // 2, None)  # 8.5 ms after its predecessor: a violation too
    assert (pair.left_stamp_ns, pair.right_stamp_ns) == (9 * MS, 19 * MS // 2)
    assert sync.stats.spacing_violations == {"left": 1, "right": 1}
    assert sync.stats.min_spacing_ns == {"left": 17 * MS // 2, "right": 17 * MS // 2}
    # a frame that lands next to a released pair's frame is dropped, never paired across it
    assert sync.add("left", 10 * MS, None) == []
    pairs = [(p.left_stamp_ns, p.right_stamp_ns) for p in sync.add("right", PERIOD, None)]
    pairs += [(p.left_stamp_ns, p.right_stamp_ns) for p in sync.add("left", PERIOD, None)]
    pairs += [(p.left_stamp_ns, p.right_stamp_ns) for p in sync.flush()]
    assert pairs == [(PERIOD, PERIOD)]
    st = sync.stats
    assert st.pairs == 3 and st.dropped_total() == 1 and st.spacing_violations == {"left": 2, "right": 1}
    assert_accounted(sync)


def test_random_out_of_bound_streams_never_cross_or_crash() -> None:
    """Gloves faster than declared, bursts of nearly equal stamps, random interleavings: every violation is
    counted, pairs stay strictly increasing in both stamps and within slop, each frame is used at most once."""
    m = frame_spacing_ns(60.0, 2.0)
    total_violations = 0
    for seed in range(SEEDS):
        rng = np.random.default_rng(1000 + seed)
        streams = []
        for _ in SIDES:
            n = int(rng.integers(2, 60))
            spacing = rng.choice([rng.integers(1, m), rng.integers(m, 2 * PERIOD)], n).astype(np.int64)
            spacing[rng.random(n) < 0.2] = int(rng.integers(1, MS))  # bursts
            streams.append((10**15 + int(rng.integers(0, PERIOD)) + np.concatenate([[0], np.cumsum(spacing[:-1])]))
                           .tolist())
        left, right = streams
        slop = int(rng.uniform(0, PERIOD))
        sync = TimeSynchronizer(slop, queue_size=10_000, min_spacing_ns=m)
        pairs, _ = run(sync, arrivals(rng, left, right, 0))
        for (l0, r0), (l1, r1) in zip(pairs, pairs[1:], strict=False):
            assert l0 < l1 and r0 < r1, seed
        assert all(abs(lt - rt) <= slop for lt, rt in pairs)
        assert len({lt for lt, _ in pairs}) == len(pairs) == len({rt for _, rt in pairs})
        st = sync.stats
        gaps = {s: int(np.min(np.diff(ts))) if len(ts) > 1 else m for s, ts in zip(SIDES, streams, strict=True)}
        if min(gaps.values()) < m:
            assert sum(st.spacing_violations.values()) >= 1, seed
            assert st.min_spacing_ns["left"] == st.min_spacing_ns["right"] < m
        total_violations += sum(st.spacing_violations.values())
        assert_accounted(sync)
    assert total_violations > SEEDS


def test_a_glove_faster_than_declared_is_learnt_after_one_violation() -> None:
    """100 Hz stamps against a 60 Hz bound: one violation, then the bound is the stamps' own spacing and the
    rest pairs exactly as offline."""
    left = [10**15 + k * 10 * MS for k in range(50)]
    right = [t + MS for t in left]
    sync = TimeSynchronizer(8 * MS, min_spacing_ns=frame_spacing_ns(60.0, 4.0))
    pairs, _ = run(sync, arrivals(np.random.default_rng(0), left, right, 0))
    assert pairs == mutual_nearest(left, right, 8 * MS) == list(zip(left, right, strict=True))
    assert sum(sync.stats.spacing_violations.values()) == 1
    assert sync.stats.min_spacing_ns == {"left": 10 * MS, "right": 10 * MS}


def test_min_spacing_is_validated_and_read_from_config() -> None:
    with pytest.raises(ValueError, match="min_spacing_ns must be >= 1"):
        TimeSynchronizer(1, min_spacing_ns=0)
    with pytest.raises(TypeError, match="min_spacing_ns must be an integer"):
        TimeSynchronizer(1, min_spacing_ns=1.5)  # type: ignore[arg-type]
    sync = TimeSynchronizer.from_config({"slop_ms": 8, "min_spacing_ms": 12.5})
    assert sync.min_spacing_ns == 12_500_000 and sync.stats.min_spacing_ns == {"left": 12_500_000, "right": 12_500_000}
    assert TimeSynchronizer.from_config({"slop_ms": 8, "min_spacing_ms": 0}).min_spacing_ns == 1
    assert TimeSynchronizer(1).stats.as_dict()["min_spacing_ns"] == {"left": 1, "right": 1}


# ---------------------------------------------------------------------------------------- settings
def node_yaml(path: Path, **sync: object) -> Path:
    """The shipped config/node.yaml with some ``sync.*`` keys of the inference node changed, written to ``path``."""
    doc = yaml.safe_load(config_path("node.yaml").read_text())
    doc[INFERENCE_NODE]["ros__parameters"]["sync"].update(sync)
    path.write_text(yaml.safe_dump(doc))
    return path


def test_node_yaml_gives_the_rate_aware_spacing() -> None:
    s = StreamSettings.from_node_config()
    params = NodeSettings.load().parameters(INFERENCE_NODE)
    assert params["sync.rate_aware"] is True and params["frame_rate_hz"] == 60.0
    assert s.min_spacing_ns == 16_666_666 - round(params["sync.jitter_ms"] * MS) == frame_spacing_ns(
        60.0, params["sync.jitter_ms"])
    pipe = StreamPipeline.from_settings(s, 4)
    assert pipe.sync.min_spacing_ns == s.min_spacing_ns
    # resampled, the synchronizer sees the grid: exactly periodic, its own spacing
    grid = StreamPipeline.from_settings(s.replace("test", resample=True), 4, model_rate_hz=100.0)
    assert grid.sync.min_spacing_ns == ResampleGrid(100.0).min_spacing_ns == 10 * MS
    assert ResampleGrid(60.0).min_spacing_ns == 16_666_666 == min(
        np.diff([ResampleGrid(60.0).stamp(k) for k in range(100)]))
    off = StreamSettings.from_params({**params, "sync.rate_aware": False})
    assert off.min_spacing_ns == 1 and StreamPipeline.from_settings(off.replace("t", resample=True), 4,
                                                                    model_rate_hz=60.0).sync.min_spacing_ns == 1
    # frames stamped on arrival have no spacing bound: the old rule
    assert StreamSettings.from_params({**params, "input_type": "float32_multiarray"}).min_spacing_ns == 1
    assert StreamSettings.from_params({**params, "input_type": "uint16_multiarray"}).min_spacing_ns == 1


def test_a_jitter_bound_not_below_the_period_is_refused_naming_the_key(tmp_path: Path) -> None:
    params = NodeSettings.load().parameters(INFERENCE_NODE)
    with pytest.raises(ConfigError, match=r"sync\.jitter_ms = 16\.7 ms is not below the frame period 16\.667 ms "
                                          r"of frame_rate_hz = 60 Hz"):
        StreamSettings.from_params({**params, "sync.jitter_ms": 16.7})
    with pytest.raises(ConfigError, match=r"sync\.jitter_ms = 5 ms .* frame_rate_hz = 250 Hz"):
        StreamSettings.from_params({**params, "sync.jitter_ms": 5.0, "frame_rate_hz": 250.0})
    # not rate-aware: the bound is unused and not checked
    assert StreamSettings.from_params({**params, "sync.jitter_ms": 50.0, "sync.rate_aware": False}).min_spacing_ns == 1
    # a node.yaml with it fails to load, naming the file and the key
    with pytest.raises(ConfigError, match=r"jitter20\.yaml.*sync\.jitter_ms = 20 ms is not below the frame period"):
        NodeSettings.load(node_yaml(tmp_path / "jitter20.yaml", jitter_ms=20.0))
    with pytest.raises(ConfigError, match=r"sync\.jitter_ms"):
        NodeSettings.load(node_yaml(tmp_path / "negative.yaml", jitter_ms=-1.0))
    good = NodeSettings.load(node_yaml(tmp_path / "good.yaml", jitter_ms=1.0, rate_aware=True))
    assert good.stream().min_spacing_ns == 16_666_666 - MS
