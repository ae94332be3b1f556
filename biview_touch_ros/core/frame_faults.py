"""Why a glove frame was not used, and how many: one vocabulary for the node, ``replay`` and ``windows``.

A frame that cannot be used is dropped and counted under one reason of :data:`FRAME_DROP_REASONS`
(never silently, never aborting a run unless the user asks for ``--strict``):

=================  ==================================================================
``wrong_encoding``  an Image whose encoding is not 32FC1 (or an unreadable byte order)
``wrong_shape``     an Image that is not 1 x C, a step that does not match its width
``wrong_width``     C differs from the layout's taxel count
``truncated``       the payload is shorter than its header says (or the message ends early)
``non_finite``      a NaN / inf reading
``bad_stamp``       a stamp that cannot be a sample time (0, or far from its neighbours: an outlier)
``duplicate``       a stamp equal to the previous one of its side
``undecodable``     any other message that cannot be decoded (the message names why)
=================  ==================================================================

:class:`FrameError` carries the reason; :class:`DropCounts` counts drops per topic (or side) and
reason, for the node's diagnostics and the offline tools' JSON summaries and one-line reports.
No ROS import here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

__all__ = ["FRAME_DROP_REASONS", "DropCounts", "FrameError"]

FRAME_DROP_REASONS: tuple[str, ...] = ("wrong_encoding", "wrong_shape", "wrong_width", "truncated", "non_finite",
                                       "bad_stamp", "duplicate", "undecodable")


class FrameError(ValueError):
    """A glove message that cannot be used as a frame.

    Attributes:
        reason: one of :data:`FRAME_DROP_REASONS` (the drop counter it belongs to).
    """

    def __init__(self, reason: str, message: str) -> None:
        if reason not in FRAME_DROP_REASONS:
            raise ValueError(f"unknown frame drop reason {reason!r}; expected one of {FRAME_DROP_REASONS}")
        self.reason = reason
        super().__init__(message)


class DropCounts:
    """Dropped frames per key (a topic name or a side) and reason.

    ``counts.add("/glove/left/taxels", "wrong_width")``; :meth:`as_dict` gives
    ``{key: {reason: n}}`` with only non-zero entries (JSON-ready, keys in first-seen order);
    :meth:`line` one human line (``"dropped 3 frames: /glove/left/taxels wrong_width 1, non_finite 2"``).
    """

    def __init__(self, keys: Iterable[str] = ()) -> None:
        self._counts: dict[str, dict[str, int]] = {str(k): {} for k in keys}

    def add(self, key: str, reason: str, n: int = 1) -> int:
        """Count ``n`` drops of ``key`` under ``reason``; returns that counter's new value."""
        if reason not in FRAME_DROP_REASONS:
            raise ValueError(f"unknown frame drop reason {reason!r}; expected one of {FRAME_DROP_REASONS}")
        per = self._counts.setdefault(str(key), {})
        per[reason] = per.get(reason, 0) + int(n)
        return per[reason]

    def merge(self, other: DropCounts | Mapping[str, Mapping[str, int]]) -> None:
        """Add another count (a :class:`DropCounts` or its :meth:`as_dict`)."""
        for key, per in (other.as_dict() if isinstance(other, DropCounts) else other).items():
            for reason, n in per.items():
                self.add(key, reason, n)

    def get(self, key: str, reason: str | None = None) -> int:
        """Drops of ``key`` (under ``reason``, or all reasons)."""
        per = self._counts.get(str(key), {})
        return per.get(reason, 0) if reason is not None else sum(per.values())

    def total(self) -> int:
        """All drops."""
        return sum(sum(per.values()) for per in self._counts.values())

    def by_reason(self) -> dict[str, int]:
        """Drops per reason over every key (non-zero only)."""
        out: dict[str, int] = {}
        for per in self._counts.values():
            for reason, n in per.items():
                out[reason] = out.get(reason, 0) + n
        return {r: n for r, n in out.items() if n}

    def as_dict(self) -> dict[str, dict[str, int]]:
        """``{key: {reason: n}}``, non-zero counters only."""
        return {k: {r: n for r, n in per.items() if n} for k, per in self._counts.items() if any(per.values())}

    def line(self) -> str:
        """One line for a terminal or a log: ``"no frame dropped"`` or the counts per key and reason."""
        total = self.total()
        if not total:
            return "no frame dropped"
        parts = [f"{k} " + ", ".join(f"{r} {n}" for r, n in per.items()) for k, per in self.as_dict().items()]
        return f"dropped {total} frame{'s' if total != 1 else ''}: " + "; ".join(parts)

    def __repr__(self) -> str:
        return f"DropCounts({self.as_dict()!r})"
