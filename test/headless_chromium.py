"""Headless Chromium driven over the DevTools protocol (stdlib only: a minimal WebSocket client).

Used by ``test_view.py`` and ``benchmarks/view_screenshot.py``. ``chromium --dump-dom`` cannot be
used on the live view: its event stream never finishes loading, so ``--virtual-time-budget`` never
expires; the DevTools protocol reads the DOM (``Runtime.evaluate``) and takes screenshots
(``Page.captureScreenshot``) of the page while it runs.

:func:`ensure_chromium` finds the browser or, where it is missing and this runs as root with apt
(CI on a fresh machine), installs the Debian package ``chromium`` once; it returns the path or why not.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

NAMES = ("chromium", "chromium-browser", "google-chrome")
_INSTALL_MARK = Path(tempfile.gettempdir()) / "biview_chromium_install_tried"


def find_chromium() -> str | None:
    """The first Chromium-like browser on PATH."""
    return next((p for p in map(shutil.which, NAMES) if p), None)


def ensure_chromium(timeout_s: float = 900.0) -> tuple[str | None, str]:
    """``(path, "")``, or ``(None, why)`` when Chromium is missing and cannot be installed here.

    Tries ``apt-get install -y chromium`` once per machine (as root, where apt-get exists).
    """
    path = find_chromium()
    if path:
        return path, ""
    if shutil.which("apt-get") is None:
        return None, "chromium is not installed and apt-get is not available (install the Debian package chromium)"
    if os.geteuid() != 0:
        return None, "chromium is not installed and this is not root (run: sudo apt-get install -y chromium)"
    if _INSTALL_MARK.exists():
        return None, f"chromium is not installed; an earlier apt-get install failed (see {_INSTALL_MARK})"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    log = []
    install = ["apt-get", "install", "-y", "chromium"]
    for cmd in (install, ["apt-get", "update"], install):
        if cmd[1] == "update" and find_chromium():
            break
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
        log.append(f"$ {' '.join(cmd)} -> {res.returncode}\n{res.stdout[-2000:]}{res.stderr[-2000:]}")
    path = find_chromium()
    if path:
        return path, ""
    _INSTALL_MARK.write_text("\n".join(log))
    return None, f"chromium could not be installed with apt-get (log: {_INSTALL_MARK})"


class _WebSocket:
    """A client WebSocket (RFC 6455) over a plain TCP socket: text frames out, whole messages in."""

    def __init__(self, url: str, timeout: float) -> None:
        assert url.startswith("ws://"), url
        hostport, _, path = url[5:].partition("/")
        host, _, port = hostport.partition(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the WebSocket handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the WebSocket: {head[:200]!r}")
        self._buf = head.split(b"\r\n\r\n", 1)[1]

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the WebSocket")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def send(self, text: str) -> None:
        data = text.encode()
        head = bytes([0x81])
        n = len(data)
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else \
            bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)
            if b0 & 0x0F in (0x9, 0xA):  # ping / pong: ignore
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def close(self) -> None:
        self.sock.close()


class Page:
    """One browser tab over the DevTools protocol."""

    def __init__(self, ws_url: str, timeout: float) -> None:
        self.ws = _WebSocket(ws_url, timeout)
        self._id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"DevTools {method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-able)."""
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"page raised: {res['exceptionDetails']}")
        return res["result"].get("value")

    def wait_for(self, expression: str, timeout: float, period: float = 0.1) -> Any:
        """Poll ``expression`` until truthy (its value) or ``timeout`` s (its last value)."""
        deadline = time.monotonic() + timeout
        while True:
            value = self.evaluate(expression)
            if value or time.monotonic() > deadline:
                return value
            time.sleep(period)

    def screenshot(self) -> bytes:
        """A PNG of the viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        self.ws.close()


class Browser:
    """``chromium --headless`` with a DevTools port on this machine; a context manager that always kills it."""

    def __init__(self, executable: str, width: int = 1280, height: int = 900, timeout: float = 30.0) -> None:
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="biview-chromium-")
        self.proc = subprocess.Popen(
            [executable, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--no-first-run", "--no-default-browser-check", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile}", f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout
        while not (port_file.exists() and port_file.read_text().strip()):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"chromium did not open its DevTools port within {timeout} s")
            time.sleep(0.05)
        self.port = int(port_file.read_text().split()[0])

    def open(self, url: str) -> Page:
        """A new tab on ``url``."""
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}/json/new?{url}", method="PUT")
        with urllib.request.urlopen(req, timeout=self.timeout) as r:
            target = json.loads(r.read())
        return Page(target["webSocketDebuggerUrl"], self.timeout)

    def close(self) -> None:
        """Kill the browser's process group (it was started in a session of its own) and remove its profile."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
