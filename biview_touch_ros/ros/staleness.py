"""Per-glove liveness on the steady clock: live, stale (no frame for the timeout), or waiting (never seen).

No ROS import. The inference node calls :meth:`StaleTracker.arrived` for every valid frame and
:meth:`StaleTracker.check` from a steady-clock timer; both report transitions so the node can
restart its windows and log once per event. Times are ``time.monotonic()`` seconds.
"""

from __future__ import annotations

SIDES = ("left", "right")


class StaleTracker:
    """Tracks when each glove last sent a valid frame.

    Args:
        timeout_s: a glove that sent before but nothing for longer than this is stale.
        now: start of the watch (activation time).
    """

    def __init__(self, timeout_s: float, now: float) -> None:
        if not timeout_s > 0:
            raise ValueError(f"StaleTracker: timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.reset(now)

    def reset(self, now: float) -> None:
        """Forget every arrival (e.g. on activation)."""
        self.watch_since = now
        self.last: dict[str, float | None] = {s: None for s in SIDES}
        self.stale: dict[str, bool] = {s: False for s in SIDES}

    def arrived(self, side: str, now: float) -> bool:
        """Record a frame of ``side``; True if that glove was stale and is live again."""
        self.last[side] = now
        if self.stale[side]:
            self.stale[side] = False
            return True
        return False

    def check(self, now: float) -> list[tuple[str, float]]:
        """Mark gloves silent for longer than the timeout stale; returns ``[(side, silent_s)]`` that just turned."""
        turned = []
        for side in SIDES:
            last = self.last[side]
            if last is None or self.stale[side]:  # never seen: "waiting", nothing to reset
                continue
            silent = now - last
            if silent > self.timeout_s:
                self.stale[side] = True
                turned.append((side, silent))
        return turned

    def waiting(self, now: float) -> dict[str, bool]:
        """Per glove: no frame at all since the watch began, for longer than the timeout."""
        return {s: self.last[s] is None and now - self.watch_since > self.timeout_s for s in SIDES}

    def since_last(self, now: float) -> dict[str, float | None]:
        """Per glove: seconds since its last frame (None if never)."""
        return {s: None if self.last[s] is None else now - self.last[s] for s in SIDES}

    @property
    def any_stale(self) -> bool:
        """Whether any glove is stale now."""
        return any(self.stale.values())
