"""The live view's HTTP server (stdlib, no ROS): the page, ``GET /state``, ``GET /layout`` and server-sent events.

Routes: ``/`` (``index.html``) and the other files of ``view_assets/`` (shipped in the package, no
internet), ``/layout`` (the static geometry, JSON), ``/state`` (the current state, JSON, built on
request), ``/events`` (``text/event-stream``: one ``data:`` line of state JSON per push).

Pushing never waits on a browser: one broadcaster thread serializes the state ``push_rate_hz``
times a second and puts it into each client's :class:`LatestSlot`, which holds only the newest
message (an older one not yet sent is replaced: bounded, drop-old). Each client's own handler
thread takes from its slot and writes; a client whose socket takes no data for ``send_timeout_s``
(a tab that never reads, a closed one) is disconnected and counted (``dropped_clients``; messages
replaced unsent: ``replaced``). Each stream's kernel send buffer is small (:data:`SEND_BUFFER_BYTES`). At most
``max_clients`` streams at once (more: 503). The ROS callbacks only update the state; no write
happens on the ROS thread.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

ASSETS = Path(__file__).with_name("view_assets")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml", ".png": "image/png"}
SEND_BUFFER_BYTES = 65536  # per event stream (the kernel may double it)
KEEPALIVE_S = 1.0  # an event-stream comment at least this often (detects closed tabs)


class ViewServerError(RuntimeError):
    """The server cannot start (port in use, bad host); the message says what to change."""


class LatestSlot:
    """One client's mailbox: holds the newest message only; :meth:`put` never blocks."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._data: bytes | None = None
        self._version = 0
        self.replaced = 0  # messages overwritten before the client took them
        self.closed = False

    def put(self, data: bytes) -> None:
        with self._cond:
            if self._data is not None:
                self.replaced += 1
            self._data = data
            self._version += 1
            self._cond.notify_all()

    def take(self, timeout: float) -> bytes | None:
        """The newest message not yet taken, waiting up to ``timeout`` s; None if none came (or closed)."""
        with self._cond:
            if self._data is None and not self.closed:
                self._cond.wait(timeout)
            data, self._data = self._data, None
            return data

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


def load_assets(folder: Path = ASSETS) -> dict[str, tuple[bytes, str]]:
    """``{"/index.html": (bytes, content type), ...}`` of the shipped page files."""
    if not (folder / "index.html").is_file():
        raise ViewServerError(f"the view's page is missing: {folder / 'index.html'} (the package's view_assets/ "
                              "are not installed; reinstall the package)")
    return {f"/{p.name}": (p.read_bytes(), _TYPES.get(p.suffix, "application/octet-stream"))
            for p in sorted(folder.iterdir()) if p.is_file()}


class ViewServer:
    """The server; see the module docstring.

    Args:
        host, port: where to listen (port 0: any free one; :attr:`port` is the one taken).
        state: builds the current state (a JSON-able dict); called from server threads.
        layout: the static geometry (``/layout``).
        push_rate_hz: pushes per second; send_timeout_s: a client blocked this long is dropped;
        max_clients: concurrent event streams.
    """

    def __init__(self, host: str, port: int, state: Callable[[], dict[str, Any]], layout: dict[str, Any], *,
                 push_rate_hz: float, send_timeout_s: float, max_clients: int) -> None:
        self._state = state
        self._layout = json.dumps(layout).encode()
        self._assets = load_assets()
        self.period_s = 1.0 / float(push_rate_hz)
        self.send_timeout_s = float(send_timeout_s)
        self.max_clients = int(max_clients)
        self._clients: set[LatestSlot] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.stats = {"pushes": 0, "clients": 0, "clients_total": 0, "dropped_clients": 0, "refused_clients": 0,
                      "replaced": 0, "push_ms_max": 0.0}
        try:
            self.httpd = ThreadingHTTPServer((host, int(port)), _handler(self))
        except OSError as exc:
            raise ViewServerError(f"cannot serve the view on {host}:{port}: {exc.strerror or exc} "
                                  "(choose another --port, or 0 for any free one)") from None
        self.httpd.daemon_threads = True
        self.host, self.port = self.httpd.server_address[:2]
        self._threads = [threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                          name="view-http", daemon=True),
                         threading.Thread(target=self._broadcast, name="view-push", daemon=True)]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self) -> ViewServer:
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        """Stop pushing, disconnect every client, close the socket."""
        self._stop.set()
        with self._lock:
            for slot in self._clients:
                slot.close()
        self.httpd.shutdown()
        self.httpd.server_close()
        for t in self._threads:
            t.join(2.0)

    # ------------------------------------------------------------------ pushing
    def state_json(self) -> bytes:
        """The current state with the server's counters, serialized."""
        doc = self._state()
        with self._lock:
            doc["server"] = dict(self.stats, clients=len(self._clients),
                                 replaced=self.stats["replaced"] + sum(c.replaced for c in self._clients))
        return json.dumps(doc, allow_nan=False, default=str).encode()

    def _broadcast(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            t0 = time.monotonic()
            with self._lock:
                slots = list(self._clients)
            if slots:
                data = self.state_json()
                for slot in slots:
                    slot.put(data)
                with self._lock:
                    self.stats["pushes"] += 1
                    self.stats["push_ms_max"] = max(self.stats["push_ms_max"], (time.monotonic() - t0) * 1e3)
            next_t = max(next_t + self.period_s, time.monotonic())
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def register(self) -> LatestSlot | None:
        """A new event-stream client's slot, or None when ``max_clients`` are connected."""
        with self._lock:
            if len(self._clients) >= self.max_clients:
                self.stats["refused_clients"] += 1
                return None
            slot = LatestSlot()
            self._clients.add(slot)
            self.stats["clients_total"] += 1
            return slot

    def unregister(self, slot: LatestSlot, dropped: bool) -> None:
        with self._lock:
            self._clients.discard(slot)
            self.stats["replaced"] += slot.replaced
            self.stats["dropped_clients"] += int(dropped)

    def stream(self, slot: LatestSlot, wfile: Any, conn: socket.socket) -> None:
        """Serve one event-stream client (its :meth:`register`-ed slot) until it goes away or blocks past
        ``send_timeout_s``."""
        dropped = False
        conn.settimeout(self.send_timeout_s)
        # a small kernel send buffer: a stalled tab pins little memory and blocks (then is dropped) within seconds
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        try:
            wfile.write(b"retry: 1000\n\n")
            while not self._stop.is_set() and not slot.closed:
                data = slot.take(KEEPALIVE_S)
                wfile.write(b"data: " + data + b"\n\n" if data is not None else b": keepalive\n\n")
                wfile.flush()
        except TimeoutError:
            dropped = True  # the client took no data for send_timeout_s
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass  # the client went away
        finally:
            self.unregister(slot, dropped)

    def get(self, path: str) -> tuple[int, bytes, str]:
        """``(status, body, content type)`` of a plain GET."""
        route = path.split("?", 1)[0]
        if route == "/state":
            return 200, self.state_json(), "application/json"
        if route == "/layout":
            return 200, self._layout, "application/json"
        asset = self._assets.get("/index.html" if route == "/" else route)
        if asset is None:
            return 404, f"not found: {route} (the view serves /, /state, /layout, /events)".encode(), "text/plain"
        return 200, asset[0], asset[1]


def _handler(server: ViewServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt: str, *args: Any) -> None:  # quiet: the node logs what matters
            pass

        def do_GET(self) -> None:  # noqa: N802 - the http.server API
            if self.path.split("?", 1)[0] == "/events":
                self._events()
                return
            status, body, ctype = server.get(self.path)
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            try:
                self.wfile.write(body)
            except OSError:
                pass

        def _events(self) -> None:
            self.close_connection = True
            slot = server.register()
            if slot is None:
                body = f"too many event streams (max_clients {server.max_clients})".encode()
                self.send_response(503)
                self.send_header("Content-Type", "text/plain")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            try:
                self.send_response(200)
                self.send_header("Content-Type", "text/event-stream")
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
            except OSError:
                server.unregister(slot, dropped=False)
                return
            server.stream(slot, self.wfile, self.connection)

    return Handler
