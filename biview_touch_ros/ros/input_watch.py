"""Publishers of another message type on the inference node's input topics: named in ``/diagnostics``, logged once.

Logged once per (topic, wrong type) while the node is active -- not again when the graph query
briefly misses the publisher or first reports its node name as unknown (DDS discovery under load);
a failed graph query keeps what was known about that topic.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from biview_touch_ros.ros.messages import INPUT_MSG_TYPES, type_mismatches_by_type

if TYPE_CHECKING:
    from biview_touch_ros.ros.inference_node import InferenceNode


class InputTypeWatch:
    """The wrong-type publishers on ``node``'s subscriptions.

    Attributes:
        mismatches: ``{topic: ["<type> from <node> (expected <type>)", ...]}`` as last seen.
    """

    def __init__(self, node: InferenceNode) -> None:
        self._node = node
        self.mismatches: dict[str, list[str]] = {}
        self._logged: set[tuple[str, str]] = set()  # (topic, wrong type) already logged as an error

    def clear(self) -> None:
        """Forget everything (deactivation)."""
        self.mismatches = {}
        self._logged = set()

    def check(self) -> None:
        """Query the graph for each subscribed topic's publishers and update :attr:`mismatches`."""
        node = self._node
        input_type = node.p.settings.input_type
        expected = INPUT_MSG_TYPES[input_type]
        found: dict[str, list[str]] = {}
        for sub in node._subs:
            topic = sub.topic_name
            try:
                by_type = type_mismatches_by_type(expected, node.get_publishers_info_by_topic(topic))
            except Exception as exc:  # noqa: BLE001 - a graph query failing must not stop diagnostics
                node._log.throttled(("graph", topic), "warning", f"could not list the publishers of {topic}: {exc}")
                if topic in self.mismatches:
                    found[topic] = self.mismatches[topic]  # unknown now: keep what was known
                continue
            if by_type:
                found[topic] = [line for lines in by_type.values() for line in lines]
            for kind, lines in by_type.items():
                if (topic, kind) not in self._logged:
                    self._logged.add((topic, kind))
                    node.get_logger().error(
                        f"type mismatch on {topic}: a publisher sends {lines[0]}; its messages never reach this node "
                        f"(input_type {input_type}): publish {expected} there or set input_type")
        self.mismatches = found
