"""Whether the process that owns a staging folder still runs: one check for the window cache and the runtime cache.

A staging folder records its owner's pid and kernel start time (``/proc/<pid>/stat`` field 22, clock ticks since
boot), so a pid reused by another process is not mistaken for the owner. Linux procfs; elsewhere the start time
is unknown (None) and only the pid is checked.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["process_alive", "process_start_time"]


def _proc_stat(pid: int) -> list[str] | None:
    """``/proc/<pid>/stat`` from field 3 (state) on; None where unknown (no procfs, no such process)."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rfind(")") + 2:].split()


def process_start_time(pid: int) -> str | None:
    """The kernel's start time of process ``pid`` (``/proc/<pid>/stat`` field 22), None where unknown."""
    fields = _proc_stat(pid)
    return fields[19] if fields is not None and len(fields) > 19 else None


def process_alive(pid: int, start: str | None = None) -> bool | None:
    """Whether process ``pid`` (started at ``start``, when given) still runs on this machine; None: cannot tell.

    False for a missing pid, a zombie (killed, not yet reaped) and a pid now held by a process with another start
    time; True for a live one (also another user's).
    """
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # it exists, owned by another user
    except OSError:
        return None
    fields = _proc_stat(pid)
    if fields is not None and fields[:1] in (["Z"], ["X"]):
        return False
    if start is not None and fields is not None and len(fields) > 19 and fields[19] != start:
        return False
    return True
