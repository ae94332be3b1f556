"""Lifecycle requests that cannot kill a node: every ``~/change_state`` request gets an answer.

rclpy's own ``change_state`` handler (rclpy 7.1.6, ``rclpy/lifecycle/node.py``: ``__on_change_state``)
resolves a label against the current state (an unknown one answers ``success: false``) but hands an
*id* straight to ``trigger_transition_by_id``: an id not available in the current state (activate
while active, configure while inactive, an unknown id) raises ``RCLError: Transition is not
registered`` inside the executor, which leaves the request unanswered and the process dead (rclpy
issue 1209). :func:`guard_change_state` replaces that service's callback with one that checks the
request against the transitions available now (the label wins when given, as in rclpy), refuses
an unavailable one with ``success: false`` and a log line naming it and the available ones, and
otherwise runs rclpy's handler (any ``RCLError`` left is answered ``success: false`` too).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from lifecycle_msgs.srv import ChangeState
from rclpy.lifecycle import LifecycleNode

__all__ = ["guard_change_state", "refusal"]


def refusal(tid: int, label: str, state: str, available: list[tuple[int, str]]) -> str | None:
    """Why a request ``(id, label)`` cannot run in ``state`` (``available``: its ``(id, label)`` transitions).

    None when it names an available transition (by label when ``label`` is not empty, else by id).
    """
    offered = ", ".join(f"{lab} ({i})" for i, lab in available) or "none"
    if label:
        if any(lab == label for _, lab in available):
            return None
        return f"transition label {label!r} is not available in state {state} (available: {offered})"
    if any(i == tid for i, _ in available):
        return None
    name = _ID_NAMES.get(tid, "unknown id")
    return f"transition id {tid} ({name}) is not available in state {state} (available: {offered})"


#: the primary transitions' names, for log lines about an id not available in the current state
_ID_NAMES = {0: "create", 1: "configure", 2: "cleanup", 3: "activate", 4: "deactivate", 5: "unconfigured shutdown",
             6: "inactive shutdown", 7: "active shutdown", 8: "destroy"}


def guard_change_state(node: LifecycleNode) -> None:
    """Replace ``node``'s ``~/change_state`` service callback by one that answers every request (see the module)."""
    service = node._service_change_state
    inner: Callable[[Any, Any], Any] = service.callback
    machine = node._state_machine
    logger = node.get_logger()

    def on_change_state(request: ChangeState.Request, response: ChangeState.Response) -> ChangeState.Response:
        tid, label = int(request.transition.id), str(request.transition.label)
        try:
            state = str(machine.current_state[1])
            available = [(int(t[0]), str(t[1])) for t in machine.available_transitions]
        except Exception as exc:  # noqa: BLE001 - an answer whatever the state machine says
            logger.error(f"lifecycle request refused: the state machine cannot be read: {type(exc).__name__}: {exc}")
            response.success = False
            return response
        reason = refusal(tid, label, state, available)
        if reason is not None:
            logger.warning(f"lifecycle request refused: {reason}")
            response.success = False
            return response
        try:
            return inner(request, response)
        except Exception as exc:  # noqa: BLE001 - rclpy's RCLError (or a callback's) must not end the process
            logger.error(f"lifecycle request id {tid} label {label!r} in state {state} failed: "
                         f"{type(exc).__name__}: {exc}")
            response.success = False
            return response

    service.callback = on_change_state
