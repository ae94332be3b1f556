"""Regenerate ``docs/view.png``: a screenshot of the live browser view during a short ``biview-touch demo --view``.

Starts the demo (simulated gloves + inference node + view_node; the shipped model unless
``--model``), waits until both hands show a predicted phase, ``--settle`` seconds of history and (up to
``--contact-wait`` s) a hand in contact,
takes the screenshot in headless Chromium (``test/headless_chromium.py``; installs the Debian
package ``chromium`` where missing and possible), stops the demo (Ctrl-C) and prints what it saw.

Usage::

    .venv/bin/python benchmarks/view_screenshot.py [--out docs/view.png] [--model PATH] [--port 8790]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the tests' headless Chromium client

from headless_chromium import Browser, ensure_chromium  # noqa: E402


def _state(base: str) -> dict:
    with urllib.request.urlopen(f"{base}/state", timeout=5) as r:
        return json.loads(r.read())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "view.png"))
    ap.add_argument("--model", default=None, help="checkpoint (default: the shipped models/biview_small.pt)")
    ap.add_argument("--port", type=int, default=8790)
    ap.add_argument("--settle", type=float, default=8.0, help="seconds of live data before the screenshot")
    ap.add_argument("--contact-wait", type=float, default=45.0, help="then wait up to this for a hand in contact")
    ap.add_argument("--size", default="1280x860", help="browser window WIDTHxHEIGHT")
    args = ap.parse_args()
    chromium, why = ensure_chromium()
    if chromium is None:
        print(f"view_screenshot: {why}", file=sys.stderr)
        return 1
    cmd = [sys.executable, "-m", "biview_touch_ros.cli", "demo", "--view", str(args.port), "--duration", "120",
           "--no-live", *(["--model", args.model] if args.model else [])]
    demo = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    base = f"http://127.0.0.1:{args.port}"
    try:
        deadline, st = time.monotonic() + 180.0, {}
        while time.monotonic() < deadline and demo.poll() is None:
            try:
                st = _state(base)
                if all(st["hands"][h]["phase"] for h in ("left", "right")):
                    break
            except OSError:
                pass
            time.sleep(0.5)
        else:
            print(f"view_screenshot: the demo showed no predictions (rc {demo.poll()})", file=sys.stderr)
            return 1
        time.sleep(args.settle)
        deadline = time.monotonic() + args.contact_wait
        while time.monotonic() < deadline and max(_state(base)["hands"][h]["contact"] or 0.0
                                                   for h in ("left", "right")) < 0.5:
            time.sleep(0.2)  # a moment with a hand in contact shows more of the heat map
        width, height = (int(v) for v in args.size.split("x"))
        with Browser(chromium, width, height) as browser:
            page = browser.open(base + "/")
            page.wait_for("(document.getElementById('conn') || {}).textContent === 'live' && !['-', undefined]"
                          ".includes((document.getElementById('phase-right') || {}).textContent)", 30.0)
            time.sleep(1.0)
            png = page.screenshot()
            shown = page.evaluate("[document.getElementById('phase-left').textContent, "
                                  "document.getElementById('phase-right').textContent]")
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_bytes(png)
        st = _state(base)
        print(f"wrote {args.out} ({len(png)} bytes): phases left {shown[0]!r}, right {shown[1]!r}; "
              f"model {st['node']['model_id']}, latency p50 {st['node']['latency_ms']['p50']} ms, "
              f"predictions {st['prediction']['rate_hz']:.1f} Hz")
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)
            try:
                demo.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
                demo.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
