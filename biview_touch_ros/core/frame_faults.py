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
``out_of_range``    a reading the glove cannot report: a raw count outside the calibration's
                    ``adc.min_count..max_count``, a calibrated reading outside ``input.reading_min..
                    reading_max`` (``config/node.yaml``), or one that is not a finite float32
``resampled_away``  (``resample: true``) a frame no grid frame depends on beyond those the rate
                    ratio explains (bursts of frames stamped on arrival), or one stamped before its
                    predecessor within the regression tolerance
``downsampled``     (``resample: true``) a frame the grid skips because the glove is faster than the
                    model's rate: expected, counted, never a fault (:data:`EXPECTED_REASONS`)
``lost``            frames missing in a gap of a sample-stamped glove's stamps (DDS or glove losses:
                    more than 1.5 of the side's usual spacing); never received, so not in its count
                    (frames received but dropped for another reason are not counted again)
``oversized``       a message with more values than ``oversize_factor`` x a frame's (the layout's C,
                    or the calibration's wiring width): dropped before any conversion
``ignored_channel`` (bags) messages of a wanted topic in a channel that is not read: another message
                    type than the one the topic's role reads, or an MCAP channel ``metadata.yaml``
                    does not list
=================  ==================================================================

The pipeline reasons ``resampled_away``, ``downsampled`` and ``lost`` describe frames other than the
one just offered (the resampler judges a frame when the next one arrives; ``lost`` frames never
arrived): :data:`PIPELINE_LATER_REASONS`.

:class:`FrameError` carries the reason; :class:`DropCounts` counts drops per topic (or side) and
reason, for the node's diagnostics and the offline tools' JSON summaries and one-line reports.
No ROS import here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

__all__ = ["DROP_TEXT", "EXPECTED_REASONS", "FRAME_DROP_REASONS", "PIPELINE_LATER_REASONS", "DropCounts",
           "FrameError"]

FRAME_DROP_REASONS: tuple[str, ...] = ("wrong_encoding", "wrong_shape", "wrong_width", "truncated", "non_finite",
                                       "bad_stamp", "duplicate", "undecodable", "out_of_range", "resampled_away",
                                       "downsampled", "lost", "oversized", "ignored_channel")
#: reasons counted but never a fault (not part of a drop fraction that WARNs)
EXPECTED_REASONS: tuple[str, ...] = ("downsampled",)
#: pipeline reasons about frames other than the one just offered (see the module docstring)
PIPELINE_LATER_REASONS: tuple[str, ...] = ("resampled_away", "downsampled", "lost")
#: what each reason means, for logs (one clause)
DROP_TEXT: dict[str, str] = {
    "non_finite": "it holds NaN / inf",
    "bad_stamp": "its stamp cannot be a sample time (0, or far from the glove's other stamps)",
    "duplicate": "its stamp equals the previous one",
    "out_of_range": "it holds a reading outside what the glove can report (input.reading_min..reading_max)",
    "resampled_away": "frames the resampling grid never used (bursts of frames stamped on arrival, or out of order)",
    "downsampled": "frames the grid skips because the glove is faster than the model's rate",
    "oversized": "it carries far more values than a frame has (oversize_factor)",
    "lost": "frames missing in a gap of the glove's sample stamps (lost in transport or by the glove)",
}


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
