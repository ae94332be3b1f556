"""``bag_player`` / ``biview-touch play BAG``: publish a bag's topics live, with ``/clock``.

Usage::

    biview-touch play BAG [--rate 1.0] [--loop] [--start-offset S] [--duration S] [--topics T ...]
        [--remap /glove/left/taxels:=/left/taxels ...] [--no-clock] [--qos reliable|sensor_data]
        [--wait-for-subscribers N] [--ros-args ...]

Messages go out in log-time order at their recorded spacing divided by ``--rate``; their raw CDR
bytes are republished as they are (``Publisher.publish(bytes)``, no deserialization), so header
stamps keep their recorded values. ``/clock`` carries the bag's log time (the time of the last
published message, and every ``1 / --clock-hz`` s in between), so a node with
``use_sim_time:=true`` sees the recorded time line. ``--loop`` starts over at the end: time jumps
back, which downstream nodes see as a stamp regression. Any bag :func:`~biview_touch_ros.data.bagio.open_bag`
reads works (directory, ``.mcap``, ``.db3``).
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from biview_touch_ros.data.bagio import open_bag
from biview_touch_ros.ros.messages import ns_to_stamp
from biview_touch_ros.ros.params import make_qos


class PlayError(ValueError):
    """Bad player arguments (unknown topic, malformed remap, unknown message type)."""


@dataclass
class PlayStats:
    """What a playback did."""

    published: int = 0
    loops: int = 0
    skipped_offset: int = 0
    wall_s: float = 0.0


def message_class(msgtype: str) -> Any:
    """``pkg/msg/Type`` -> the rclpy message class (raises :class:`PlayError` if not importable)."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise PlayError(f"message type {msgtype!r} is not of the form pkg/msg/Type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as exc:
        raise PlayError(f"message type {msgtype!r} is not available in this Python environment: {exc}") from None


def parse_remaps(items: list[str]) -> dict[str, str]:
    """``["FROM:=TO", ...]`` -> ``{FROM: TO}``."""
    out = {}
    for item in items:
        if ":=" not in item:
            raise PlayError(f"--remap {item!r}: expected FROM:=TO, e.g. /glove/left/taxels:=/left/taxels")
        src, dst = item.split(":=", 1)
        if not src or not dst:
            raise PlayError(f"--remap {item!r}: both topic names must be non-empty")
        out[src] = dst
    return out


class BagPlayer:
    """Publishes one bag's topics; see the module docstring.

    Args:
        node: the rclpy node that owns the publishers.
        bag_path: the bag.
        topics: topics to play (None = every topic of the bag).
        remaps: bag topic -> published topic.
        rate: playback speed factor (> 0).
        start_offset_s: skip the first seconds of the bag.
        loop: start over at the end, forever.
        clock: publish ``/clock``.
        clock_hz: ``/clock`` rate while waiting between messages.
        qos_profile, qos_depth: publisher QoS.
    """

    def __init__(self, node: Node, bag_path: str, topics: list[str] | None, remaps: dict[str, str], rate: float,
                 start_offset_s: float, loop: bool, clock: bool, clock_hz: float, qos_profile: str,
                 qos_depth: int, duration_s: float | None = None) -> None:
        if not rate > 0:
            raise PlayError(f"--rate must be > 0, got {rate}")
        if start_offset_s < 0:
            raise PlayError(f"--start-offset must be >= 0 s, got {start_offset_s}")
        if not clock_hz > 0:
            raise PlayError(f"--clock-hz must be > 0, got {clock_hz}")
        if duration_s is not None and not duration_s > 0:
            raise PlayError(f"--duration must be > 0 s, got {duration_s}")
        self.node = node
        self.bag_path = bag_path
        with open_bag(bag_path) as bag:
            self.info = bag.info
        available = self.info.topics
        chosen = list(available) if not topics else topics
        unknown = [t for t in chosen if t not in available]
        if unknown:
            raise PlayError(f"topic(s) {unknown} not in bag {bag_path}; it holds: {self.info.describe_topics()}")
        bad_remaps = [t for t in remaps if t not in available]
        if bad_remaps:
            raise PlayError(f"--remap of topic(s) {bad_remaps} not in bag {bag_path}")
        qos = make_qos(qos_profile, qos_depth)
        self.topics = chosen
        self.publishers = {
            t: node.create_publisher(message_class(available[t].msgtype), remaps.get(t, t), qos) for t in chosen
        }
        self.clock_pub = node.create_publisher(Clock, "/clock", 10) if clock else None
        self.rate = float(rate)
        self.start_ns = self.info.start_ns + int(round(start_offset_s * 1e9))
        self.end_ns = None if duration_s is None else self.start_ns + int(round(duration_s * 1e9))
        self.loop = bool(loop)
        self.clock_period_s = 1.0 / float(clock_hz)
        self.stats = PlayStats()

    def wait_for_subscribers(self, count: int, timeout_s: float) -> bool:
        """Wait until every played topic has ``count`` subscribers (or ``timeout_s``); True if reached."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() >= count for p in self.publishers.values()):
                return True
            time.sleep(0.05)
        return False

    def _messages(self) -> Iterator[tuple[str, int, bytes]]:
        with open_bag(self.bag_path) as bag:
            for topic, log_ns, data in bag.messages(self.topics):
                if log_ns < self.start_ns:
                    self.stats.skipped_offset += 1
                    continue
                if self.end_ns is not None and log_ns > self.end_ns:
                    return
                yield topic, log_ns, data

    def _publish_clock(self, ns: int) -> None:
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=ns_to_stamp(ns)))

    def _wait_until(self, wall_target: float, bag_ns_at: Any) -> None:
        """Sleep until ``wall_target`` (monotonic s), publishing /clock at clock_hz meanwhile."""
        while True:
            remaining = wall_target - time.monotonic()
            if remaining <= 0:
                return
            step = min(remaining, self.clock_period_s)
            time.sleep(step)
            if step == self.clock_period_s and self.clock_pub is not None:
                self._publish_clock(bag_ns_at(time.monotonic()))

    def play(self) -> PlayStats:
        """Play (until the end, or forever with ``loop``); returns the statistics."""
        t_start = time.monotonic()
        while rclpy.ok(context=self.node.context):
            wall0 = time.monotonic()

            def bag_ns_at(wall: float, wall0: float = wall0) -> int:
                return self.start_ns + int((wall - wall0) * self.rate * 1e9)

            for topic, log_ns, data in self._messages():
                if not rclpy.ok(context=self.node.context):
                    break
                self._wait_until(wall0 + (log_ns - self.start_ns) / 1e9 / self.rate, bag_ns_at)
                self._publish_clock(log_ns)
                self.publishers[topic].publish(bytes(data))
                self.stats.published += 1
            if not self.loop:
                break
            self.stats.loops += 1
        self.stats.wall_s = time.monotonic() - t_start
        return self.stats


@dataclass(frozen=True)
class PlayOptions:
    """What ``bag_player`` / ``biview-touch play`` plays and how (the command line's options).

    Attributes:
        bag: the bag (directory, ``.mcap`` or ``.db3``).
        topics: topics to play (None = all); remaps: ``FROM:=TO`` entries.
        rate: playback speed factor; loop: start over at the end; start_offset_s, duration_s: the part played (s).
        clock: publish ``/clock``; clock_hz: its rate between messages.
        qos, qos_depth: publisher QoS profile and history depth.
        wait_for_subscribers: before playing, wait until every topic has this many subscribers (0: no wait);
        wait_timeout_s: give up after this long (exit code 3).
    """

    bag: str
    topics: list[str] | None = None
    remaps: list[str] = field(default_factory=list)
    rate: float = 1.0
    loop: bool = False
    start_offset_s: float = 0.0
    duration_s: float | None = None
    clock: bool = True
    clock_hz: float = 100.0
    qos: str = "reliable"
    qos_depth: int = 100
    wait_for_subscribers: int = 0
    wait_timeout_s: float = 30.0


class BagPlayerNode(Node):
    """The ``bag_player`` node: a :class:`BagPlayer` of ``options``."""

    def __init__(self, options: PlayOptions) -> None:
        super().__init__("bag_player")
        self.options = options
        o = options
        try:
            self.player = BagPlayer(self, o.bag, o.topics, parse_remaps(o.remaps), o.rate, o.start_offset_s, o.loop,
                                    o.clock, o.clock_hz, o.qos, o.qos_depth, o.duration_s)
        except BaseException:
            self.destroy_node()
            raise

    def run(self) -> int:
        """Wait for subscribers if asked (none in time: exit code 3), then play; exit code 0."""
        o = self.options
        if o.wait_for_subscribers > 0 and not self.player.wait_for_subscribers(o.wait_for_subscribers,
                                                                               o.wait_timeout_s):
            print(f"bag_player: not every topic reached {o.wait_for_subscribers} subscriber(s) within "
                  f"{o.wait_timeout_s:g} s", file=sys.stderr)
            return 3
        stats = self.player.play()
        self.get_logger().info(f"played {stats.published} messages in {stats.wall_s:.2f} s ({stats.loops} loops)")
        return 0
