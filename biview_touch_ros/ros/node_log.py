"""The inference node's logging: one call site per severity, throttling per key, status level transitions.

rclpy refuses a call site whose severity changes between calls, so every message goes through
:meth:`NodeLog.log` (one call per severity). :meth:`NodeLog.throttled` holds back repeats of one
key within ``log_throttle_s`` and counts them in the next message; :meth:`NodeLog.transitions`
logs each ``/diagnostics`` status whose level changed, once per change.
"""

from __future__ import annotations

from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node

from biview_touch_ros.ros.diagnostics import LEVEL_NAMES, KeyedThrottle, level_int


class NodeLog:
    """Logging of ``node`` (its logger is looked up at each call).

    Args:
        node: the node whose logger is used.
        throttle_s: minimum period between two messages of one key (s).
    """

    def __init__(self, node: Node, throttle_s: float) -> None:
        self._node = node
        self.throttle = KeyedThrottle(throttle_s)
        self._levels: dict[str, int] = {}  # status name -> level last published

    def log(self, level: str, text: str) -> None:
        """Log ``text`` at ``level`` (``error``, ``warning``, else info)."""
        logger = self._node.get_logger()
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)

    def throttled(self, key: Any, level: str, text: str) -> None:
        """Log ``text`` unless a message of ``key`` went out less than the throttle period ago (then counted)."""
        held = self.throttle.allow(key)
        if held is None:
            return
        if held:
            text += f" (+{held} more of these since the last such message)"
        self.log(level, text)

    def drop(self, side: str, reason: str, text: str, so_far: int) -> None:
        """A dropped frame of ``side`` (throttled per glove and reason)."""
        self.throttled(("drop", side, reason), "warning",
                       f"dropped a {side} frame ({reason}): {text} [{so_far} {reason} so far]")

    def transitions(self, arr: DiagnosticArray) -> None:
        """Log each status whose level changed since the last publish (once per change)."""
        for st in arr.status:
            level, prev = level_int(st.level), self._levels.get(st.name, 0)
            self._levels[st.name] = level
            if level == prev:
                continue
            name = LEVEL_NAMES.get(level, str(level))
            if level == 0:
                self.log("info", f"{st.name}: back to OK ({st.message})")
            else:
                self.log("error" if level >= 2 else "warning", f"{st.name}: {name}: {st.message}")
