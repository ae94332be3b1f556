"""RollingWindow: a preallocated per-hand ring of the last T frames, read as a zero-copy (T, C) view.

One implementation for the live node and the offline window builder (DESIGN.md §1).

Shapes: T frames per window (``length``), C taxels per frame (``channels``), stride S (frames
between two due windows). Stamps are integer nanoseconds.

Ring layout: a buffer of 2T rows; frame n is written to row ``n % T`` *and* row ``n % T + T``, so
the last T frames are always the contiguous slice ``buf[w + 1 : w + 1 + T]`` (w = row of the newest
frame): :meth:`RollingWindow.latest` is a slice, never a copy, and :meth:`RollingWindow.push` never
allocates.

Resets: :meth:`push` resets the window itself, before storing the new frame, when the stamp goes
backwards (bag loop, clock reset) or, if ``stale_after_ns`` is set, when the gap to the previous
frame exceeds it (a glove that stalled: its old frames must not be glued to the new ones). Each
reset increments :attr:`resets` and sets :attr:`last_reset_reason`; the push then returns False
(the window holds a single frame, so no window is due unless T == 1).
"""

from __future__ import annotations

import numbers

import numpy as np


class RollingWindow:
    """The last T frames of one hand, in time order.

    Args:
        length: T, frames per window (>= 1).
        channels: C, values per frame (>= 1).
        stride: S, frames between two due windows (>= 1). The first window is due when the ring first
            becomes full, then every S frames.
        dtype: storage dtype of the frames (default float32).
        stale_after_ns: if given (> 0), a gap between consecutive stamps larger than this resets the
            window before the new frame is stored.
        allow_nonfinite: store NaN / inf frames instead of rejecting them with ValueError.
    """

    def __init__(
        self,
        length: int,
        channels: int,
        stride: int,
        dtype: np.dtype | type = np.float32,
        stale_after_ns: int | None = None,
        allow_nonfinite: bool = False,
    ) -> None:
        for name, value in (("length", length), ("channels", channels), ("stride", stride)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"RollingWindow: {name} must be an integer >= 1, got {value!r}")
        if stale_after_ns is not None and (
            isinstance(stale_after_ns, bool) or not isinstance(stale_after_ns, numbers.Integral) or stale_after_ns <= 0
        ):
            raise ValueError(
                "RollingWindow: stale_after_ns must be a positive integer (nanoseconds) or None,"
                f" got {stale_after_ns!r}"
            )
        self.dtype = np.dtype(dtype)
        if not np.issubdtype(self.dtype, np.number) or np.issubdtype(self.dtype, np.complexfloating):
            raise ValueError(f"RollingWindow: dtype must be a real numeric dtype, got {self.dtype}")
        self.length = int(length)
        self.channels = int(channels)
        self.stride = int(stride)
        self.stale_after_ns = None if stale_after_ns is None else int(stale_after_ns)
        self.allow_nonfinite = bool(allow_nonfinite)
        self._check_finite = np.issubdtype(self.dtype, np.floating) and not self.allow_nonfinite
        T = self.length
        self._buf = np.zeros((2 * T, self.channels), dtype=self.dtype)
        self._stamps = np.zeros(2 * T, dtype=np.int64)
        self.resets = 0
        self.last_reset_reason: str | None = None
        self.duplicates = 0
        self.reset()
        self.resets = 0  # the initial clear above is not a reset event

    # ------------------------------------------------------------------ state
    def reset(self, reason: str = "reset") -> None:
        """Forget every frame (the buffers are kept, not reallocated)."""
        self._n = 0  # frames pushed since the last reset
        self._w = -1  # ring row of the newest frame
        self._since_due = 0
        self._last_stamp: int | None = None
        self.resets += 1
        self.last_reset_reason = reason

    @property
    def count(self) -> int:
        """Frames currently held, 0..T."""
        return min(self._n, self.length)

    @property
    def frames_since_reset(self) -> int:
        """Frames pushed since the last reset (may exceed T)."""
        return self._n

    @property
    def is_full(self) -> bool:
        """True once T frames are held."""
        return self._n >= self.length

    @property
    def last_stamp_ns(self) -> int | None:
        """Stamp of the newest frame, None when empty."""
        return self._last_stamp

    @property
    def buffer(self) -> np.ndarray:
        """(2T, C) the ring storage itself (what :meth:`latest` views into)."""
        return self._buf

    # ------------------------------------------------------------------ writing
    def _check_frame(self, frame: np.ndarray, stamp_ns: int) -> None:
        """Raise ``ValueError`` for a frame :meth:`push` cannot take (shape, dtype, NaN / inf, stamp type)."""
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, numbers.Integral):
            raise ValueError(f"RollingWindow.push: stamp_ns must be an integer (nanoseconds), got {stamp_ns!r}")
        if not isinstance(frame, np.ndarray):
            raise ValueError(
                f"RollingWindow.push: frame must be a numpy array of shape ({self.channels},),"
                f" got {type(frame).__name__}"
            )
        if frame.shape != (self.channels,):
            raise ValueError(
                f"RollingWindow.push: frame shape {frame.shape} does not match the expected ({self.channels},)"
                f" (one value per channel, C={self.channels})"
            )
        if not np.can_cast(frame.dtype, self.dtype, casting="same_kind"):
            raise ValueError(
                f"RollingWindow.push: frame dtype {frame.dtype} cannot be stored as {self.dtype}"
                " (expected a real numeric array)"
            )
        if (
            self._check_finite
            and np.issubdtype(frame.dtype, np.floating)
            and not np.isfinite(np.add.reduce(frame))
        ):
            # a NaN / inf anywhere makes the (scalar) sum non-finite, so validation allocates no array
            # (a sum that overflows the frame's own float dtype counts as non-finite too)
            raise ValueError(
                f"RollingWindow.push: frame at stamp {int(stamp_ns)} ns contains NaN or inf"
                " (pass allow_nonfinite=True to keep such frames)"
            )

    def push(self, frame: np.ndarray, stamp_ns: int) -> bool:
        """Append one frame; True when a new window is due.

        Args:
            frame: (C,) values of one frame, any real dtype castable to the window dtype.
            stamp_ns: frame time, integer nanoseconds, increasing.

        Returns:
            True when the window is full and S frames arrived since the last due window (the first
            window is due as soon as the ring is full). False otherwise, including after an automatic
            reset (see the module docstring) and for a frame whose stamp equals the previous one
            (ignored and counted in :attr:`duplicates`).

        Raises:
            ValueError: wrong frame shape / dtype, non-finite values, or a non-integer stamp.
        """
        self._check_frame(frame, stamp_ns)
        stamp = int(stamp_ns)
        last = self._last_stamp
        if last is not None:
            if stamp == last:
                self.duplicates += 1
                return False
            if stamp < last:
                self.reset(f"stamp regression: {stamp} < previous {last} ns")
            elif self.stale_after_ns is not None and stamp - last > self.stale_after_ns:
                self.reset(f"stale: gap {stamp - last} ns > stale_after_ns {self.stale_after_ns}")
        T = self.length
        w = (self._w + 1) % T
        row = self._buf[w]
        row[...] = frame
        self._buf[w + T] = row
        self._stamps[w] = stamp
        self._stamps[w + T] = stamp
        self._w = w
        self._n += 1
        self._last_stamp = stamp
        if self._n < T:
            return False
        if self._n == T:
            self._since_due = 0
            return True
        self._since_due += 1
        if self._since_due >= self.stride:
            self._since_due = 0
            return True
        return False

    # ------------------------------------------------------------------ reading
    def _require_full(self, what: str) -> None:
        if self._n < self.length:
            raise RuntimeError(f"RollingWindow.{what}: window not full yet ({self.count}/{self.length} frames)")

    def latest(self) -> np.ndarray:
        """(T, C) the last T frames, oldest first: a read-only view into the ring (no copy).

        The view is valid until the next :meth:`push`; copy it (``np.array(view)``) to keep it.
        """
        self._require_full("latest")
        start = self._w + 1
        view = self._buf[start : start + self.length]
        view.flags.writeable = False
        return view

    def latest_stamps(self) -> np.ndarray:
        """(T,) int64 stamps of :meth:`latest`'s frames (a read-only view, same validity)."""
        self._require_full("latest_stamps")
        start = self._w + 1
        view = self._stamps[start : start + self.length]
        view.flags.writeable = False
        return view
