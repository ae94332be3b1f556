"""The inference node's threads, kept free of ROS: a latest-only slot, the inference worker, the model loader.

* :class:`LatestSlot` holds at most one pending item. ``put`` replaces an item that was not taken
  yet (the replaced one is counted as dropped), so a burst of input can never grow a queue: the
  worker always runs on the newest window and the oldest work is the work that is dropped.
* :class:`InferenceWorker` is one daemon thread that takes items from the slot and runs a handler
  on each (the node's handler runs the Predictor and publishes). Inference never runs inside a ROS
  callback.
* :class:`ModelLoader` is one daemon thread that builds a new model off the hot path and hands it
  to a callback; requests arriving while a load runs are coalesced (the newest one wins).
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A one-item, overwrite-on-put hand-over between threads."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._closed = False
        self.put_count = 0
        self.dropped = 0

    def put(self, item: T) -> T | None:
        """Offer ``item``; returns the item it replaced (dropped: nobody had taken it), else None."""
        with self._cond:
            replaced = self._item
            self._item = item
            self.put_count += 1
            if replaced is not None:
                self.dropped += 1
            self._cond.notify()
            return replaced

    def take(self, timeout: float | None = None) -> T | None:
        """Wait up to ``timeout`` s for an item and remove it; None on timeout or when closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def clear(self) -> int:
        """Drop a pending item (e.g. after a reset); returns 1 if one was dropped, else 0."""
        with self._cond:
            had = self._item is not None
            self._item = None
            if had:
                self.dropped += 1
            return int(had)

    @property
    def pending(self) -> bool:
        """Whether an item waits."""
        with self._cond:
            return self._item is not None

    def close(self) -> None:
        """Wake every waiter; ``take`` returns None from now on once empty."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class InferenceWorker:
    """One thread running ``handler(item)`` on the newest item of a :class:`LatestSlot`.

    Args:
        handler: called with each item, on the worker thread.
        on_error: called with (item, exception, formatted traceback) when the handler raises; the
            worker keeps running.
        name: thread name.
    """

    def __init__(
        self,
        handler: Callable[[Any], None],
        on_error: Callable[[Any, BaseException, str], None],
        name: str = "biview-inference",
    ) -> None:
        self.slot: LatestSlot[Any] = LatestSlot()
        self._handler = handler
        self._on_error = on_error
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self.processed = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Any) -> bool:
        """Hand over ``item``; True if an older pending item was dropped to make room."""
        return self.slot.put(item) is not None

    def _run(self) -> None:
        while not self._stop.is_set():
            item = self.slot.take(timeout=0.2)
            if item is None:
                continue
            self._idle.clear()
            try:
                self._handler(item)
                self.processed += 1
            except Exception as exc:  # noqa: BLE001 - the worker must survive any handler failure
                self.failed += 1
                self._on_error(item, exc, traceback.format_exc())
            finally:
                self._idle.set()

    def wait_idle(self, timeout: float) -> bool:
        """Block until no item is pending or running (or ``timeout`` s); True if idle."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.slot.pending and self._idle.wait(timeout=0.01) and not self.slot.pending:
                return True
        return False

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread (the item being processed finishes first)."""
        self._stop.set()
        self.slot.close()
        self._thread.join(timeout)


@dataclass(frozen=True)
class LoadRequest:
    """What to load: checkpoint path ('' = shipped), device, dtype; ``token`` identifies the request."""

    path: str
    device: str
    dtype: str
    token: int


class ModelLoader:
    """Loads models on its own thread; ``build(request) -> model`` may be slow, ``done`` gets the outcome.

    Args:
        build: constructs (and warms up) the model for a :class:`LoadRequest`; raises on failure.
        done: called on the loader thread with ``(request, model or None, error message or None)``.
    """

    def __init__(
        self,
        build: Callable[[LoadRequest], Any],
        done: Callable[[LoadRequest, Any | None, str | None], None],
    ) -> None:
        self._build = build
        self._done = done
        self.slot: LatestSlot[LoadRequest] = LatestSlot()
        self._stop = threading.Event()
        self._busy = threading.Event()
        self._token = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="biview-model-loader", daemon=True)
        self._thread.start()

    def request(self, path: str, device: str, dtype: str) -> LoadRequest:
        """Queue a load; a queued request that has not started yet is superseded (``done`` is told so)."""
        with self._lock:
            self._token += 1
            req = LoadRequest(path=path, device=device, dtype=dtype, token=self._token)
        old = self.slot.put(req)
        if old is not None:
            self._done(old, None, f"superseded by a newer load request ({req.path or 'shipped model'})")
        return req

    @property
    def busy(self) -> bool:
        """A load is queued or running."""
        return self._busy.is_set() or self.slot.pending

    def _run(self) -> None:
        while not self._stop.is_set():
            req = self.slot.take(timeout=0.2)
            if req is None:
                continue
            self._busy.set()
            try:
                try:
                    model = self._build(req)
                except Exception as exc:  # noqa: BLE001 - any failure means "refuse this model"
                    self._done(req, None, f"{type(exc).__name__}: {exc}")
                else:
                    self._done(req, model, None)
            finally:
                self._busy.clear()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread (a running load finishes first)."""
        self._stop.set()
        self.slot.close()
        self._thread.join(timeout)
