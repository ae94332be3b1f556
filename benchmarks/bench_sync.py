"""Throughput of the shared TimeSynchronizer, RollingWindow and StreamPipeline (prints numbers; asserts nothing).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sync.py [--seconds 60]``
(seconds of simulated 60 Hz bimanual glove data per case).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from biview_touch_ros.stream.pipeline import StreamPipeline, stream_recording
from biview_touch_ros.stream.sync import TimeSynchronizer
from biview_touch_ros.stream.window import RollingWindow

MS = 1_000_000


def jittered(n: int, period_ns: int, offset_ns: int, jitter_ns: int, rng: np.random.Generator) -> list[int]:
    """(n,) in-order stamps: a fixed-rate clock plus uniform jitter (ns)."""
    return (offset_ns + np.arange(n) * period_ns + rng.integers(0, jitter_ns, n)).tolist()


def merged(left: list[int], right: list[int]) -> list[tuple[str, int]]:
    """Both streams as one arrival sequence in stamp order."""
    events = [("left", t) for t in left] + [("right", t) for t in right]
    events.sort(key=lambda e: e[1])
    return events


def bench_live(name: str, events: list[tuple[str, int]], slop_ns: int, **kwargs: int) -> None:
    """Throughput of add() over ``events``, and how many pairs came out of the add() of their own second frame
    (no wait for a later frame: the rate-aware rule's point)."""
    sync = TimeSynchronizer(slop_ns, **kwargs)
    frame = np.zeros(290, np.float32)
    t0 = time.perf_counter()
    pairs = at_once = 0
    for side, stamp in events:
        out = sync.add(side, stamp, frame)
        pairs += len(out)
        at_once += sum(1 for p in out if stamp == max(p.left_stamp_ns, p.right_stamp_ns))
    pairs += len(sync.flush())
    dt = time.perf_counter() - t0
    st = sync.stats
    print(
        f"{name:<44} {pairs:>8d} pairs  {pairs / dt:>11,.0f} pairs/s  {len(events) / dt:>11,.0f} frames/s"
        f"  on arrival {100 * at_once / max(1, pairs):5.1f} %  dropped={st.dropped_total()}"
        f"  spacing violations={sum(st.spacing_violations.values())}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per case (60 Hz)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    period = 16_666_667
    n = int(args.seconds * 60)
    left = jittered(n, period, 0, 2 * MS, rng)
    right = jittered(n, period, 3 * MS, 2 * MS, rng)
    print(f"TimeSynchronizer / RollingWindow / StreamPipeline, {args.seconds:g} s of 60 Hz glove frames per case")
    bench_live("live add(), 60 Hz + 60 Hz, stamp order", merged(left, right), slop_ns=8 * MS)
    # the jitter above is in [0, 2) ms: consecutive stamps are > period - 2 ms apart
    bench_live("live add(), rate-aware (period - 2 ms)", merged(left, right), slop_ns=8 * MS,
               min_spacing_ns=period - 2 * MS)
    bench_live(
        "live add(), reorder window 1 frame", merged(left, right), slop_ns=8 * MS, reorder_ns=period
    )
    fast = jittered(10 * n, period // 10, 0, MS // 10, rng)
    bench_live("live add(), 600 Hz + 60 Hz (10x)", merged(fast, right), slop_ns=2 * MS)

    frames_l = rng.random((n, 290), dtype=np.float32)
    frames_r = rng.random((n, 290), dtype=np.float32)
    for order in ("arrival", "epochs"):
        pipe = StreamPipeline(290, 60, 10, slop_ns=8 * MS, queue_size=2 * n, keep_pairs=True)
        t0 = time.perf_counter()
        windows = sum(1 for _ in stream_recording(pipe, np.asarray(left), frames_l, np.asarray(right), frames_r,
                                                  order=order))
        dt = time.perf_counter() - t0
        print(f"{f'StreamPipeline T=60 S=10, {order} order':<44} {pipe.pairs_pushed:>8d} pairs  "
              f"{pipe.pairs_pushed / dt:>11,.0f} pairs/s  {2 * n / dt:>11,.0f} frames/s  {windows} windows")

    win = RollingWindow(60, 290, stride=10)
    frames = rng.random((256, 290), dtype=np.float32)
    pushes = 10 * n
    t0 = time.perf_counter()
    due = 0
    for k in range(pushes):
        if win.push(frames[k & 255], k):
            due += int(win.latest().shape[0] == 60)
    dt = time.perf_counter() - t0
    print(f"{'RollingWindow(60, 290, stride 10)':<44} {pushes:>8d} push   {pushes / dt:>11,.0f} push/s   {due} windows")


if __name__ == "__main__":
    main()
