"""Start and stop the package's ROS processes (demo, benchmarks, tests): environment, executables, cleanup.

* :func:`ros_env`: a child environment on one ``ROS_DOMAIN_ID``, discovery limited to this host,
  logs under ``ROS_HOME`` (never the user's ``~/.ros`` unless they set it so).
* :func:`executable`: the console script (``inference_node`` ...) next to this Python, or
  ``python -m <module>`` when the scripts are not installed.
* :class:`ManagedProcess`: a child in its own session with its output in a log file; ``stop()``
  sends SIGINT, then SIGTERM, then SIGKILL, each after a grace period, and always reaps it.
* :func:`pick_free_domain`: a ``ROS_DOMAIN_ID`` where no other participant is seen.
"""

from __future__ import annotations

import ctypes
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

MODULES = {
    "inference_node": "biview_touch_ros.commands.node",
    "glove_sim_node": "biview_touch_ros.commands.sim_glove",
    "bag_player": "biview_touch_ros.commands.play",
    "view_node": "biview_touch_ros.commands.view",
}
# Fast DDS maps domain d to UDP ports 7400 + 250 d + ...; ids above 232 overflow the port range
MAX_DOMAIN_ID = 232


def ros_env(domain_id: int, base: Mapping[str, str] | None = None, ros_home: str | os.PathLike | None = None) -> dict:
    """Environment for a child on ``domain_id`` (localhost discovery, unbuffered output)."""
    if not 0 <= int(domain_id) <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS_DOMAIN_ID must be in 0..{MAX_DOMAIN_ID}, got {domain_id}")
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["PYTHONUNBUFFERED"] = "1"
    if ros_home is not None:
        env["ROS_HOME"] = str(ros_home)
        env["ROS_LOG_DIR"] = str(Path(ros_home) / "log")
    return env


def executable(name: str) -> list[str]:
    """Command prefix that runs the package executable ``name``."""
    if name not in MODULES:
        raise ValueError(f"unknown executable {name!r}; expected one of {sorted(MODULES)}")
    script = Path(sys.executable).parent / name
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", MODULES[name]]


def stoppable_child() -> None:
    """``preexec_fn`` of a child that :meth:`ManagedProcess.stop` (or Ctrl-C) must reach: SIGINT and SIGTERM back to
    their defaults and unblocked. A child inherits an ignored or blocked signal from its parent (a shell's
    background job, a worker process that ignores SIGINT); Python then installs no KeyboardInterrupt handler and
    the graceful stop is lost."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    _terminate_with_parent()


#: ``prctl`` option: the signal a process gets when its parent dies (Linux)
PR_SET_PDEATHSIG = 1


def _terminate_with_parent() -> None:
    """Linux: SIGTERM this (child) process when its parent dies, so a parent killed with SIGKILL (a hung demo a
    test had to kill) leaves no node running on its own; a no-op where ``prctl`` is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


class ManagedProcess:
    """A child process with its output in ``log_path`` and a reliable :meth:`stop`.

    Args:
        cmd: the command line.
        env: its environment.
        log_path: file receiving stdout + stderr.
        name: short name for messages.
    """

    def __init__(self, cmd: Sequence[str], env: Mapping[str, str], log_path: str | os.PathLike, name: str) -> None:
        self.name = name
        self.cmd = list(cmd)
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            self.cmd, env=dict(env), stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, preexec_fn=stoppable_child,
        )
        self.pid = self.proc.pid

    def poll(self) -> int | None:
        """Exit code, or None while running."""
        return self.proc.poll()

    def output(self) -> str:
        """Everything the process wrote so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def wait(self, timeout: float) -> int | None:
        """Wait up to ``timeout`` s for the exit; the exit code or None."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, grace_s: float = 5.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL (each after ``grace_s``); returns the exit code."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            if self.wait(grace_s) is not None:
                break
        rc = self.proc.wait()
        if not self._log.closed:
            self._log.close()
        return rc

    def __enter__(self) -> ManagedProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def domain_is_free(domain_id: int, probe_s: float) -> bool:
    """True if no ROS node is discovered on ``domain_id`` within ``probe_s`` seconds."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(domain_id))
    try:
        node = rclpy.create_node(f"biview_domain_probe_{os.getpid()}", context=ctx, start_parameter_services=False)
        try:
            deadline = time.monotonic() + probe_s
            while time.monotonic() < deadline:
                others = [n for n in node.get_node_names() if n != node.get_name()]
                if others:
                    return False
                time.sleep(0.05)
            return True
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def pick_free_domain(low: int, high: int, probe_s: float, attempts: int, seed: int | None = None) -> int:
    """A random ``ROS_DOMAIN_ID`` in ``[low, high]`` on which no other node is seen.

    Raises:
        RuntimeError: every tried id was in use.
    """
    if not 0 <= low <= high <= MAX_DOMAIN_ID:
        raise ValueError(f"domain range must satisfy 0 <= low <= high <= {MAX_DOMAIN_ID}, got {low}..{high}")
    rng = random.Random(seed if seed is not None else os.getpid() ^ time.time_ns())
    ids = list(range(low, high + 1))
    rng.shuffle(ids)
    tried = ids[: max(1, attempts)]
    for d in tried:
        if domain_is_free(d, probe_s):
            return d
    raise RuntimeError(f"no free ROS_DOMAIN_ID among {tried} (each had other nodes); set one with --domain-id")
