"""Staging folders of the runtime cache and of ``biview-touch export``, named after their owner process,
and the clean-up of the ones whose owner is gone (killed with SIGKILL, crashed, machine rebooted).

A staging folder is ``<parent>/.tmp-<what>-<host>-<pid>.<start>-<nonce>``: ``host`` 8 hex digits of
a hash of the host name, ``pid`` the owner's process id, ``start`` its kernel start time
(``/proc/<pid>/stat`` field 22; ``x`` where unknown), ``nonce`` 8 random hex digits.
:func:`remove_stale` deletes a parent's staging folders whose owner on this host no longer runs: no
such pid, a zombie, or the pid now belongs to a process with another start time. A live owner's
folder, another host's (a shared cache root) and one whose owner cannot be judged are kept.
Staging folders of the previous naming (``.tmp-<digest>-<pid>-<nonce>``, no host) are judged by pid.
No ROS.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import socket
import uuid
from pathlib import Path

from biview_touch_ros.core.process_owner import process_alive, process_start_time

__all__ = ["STAGING_PREFIX", "owner_alive", "remove_stale", "staging_path"]

log = logging.getLogger("biview_touch.runtimes")

STAGING_PREFIX = ".tmp-"
#: hex digits of the host-name hash in a staging folder's name
HOST_DIGITS = 8
_NAME = re.compile(r"^\.tmp-(?P<what>.+)-(?P<host>[0-9a-f]{8})-(?P<pid>\d+)\.(?P<start>\d+|x)-[0-9a-f]{8}$")
_LEGACY = re.compile(r"^\.tmp-(?P<what>[0-9a-f]+)-(?P<pid>\d+)-[0-9a-f]{8}$")


def _host() -> str:
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:HOST_DIGITS]


_start_time = process_start_time  # the staging name's start field


def staging_path(parent: Path, what: str) -> Path:
    """A fresh staging folder name for ``what`` under ``parent`` (not created), owned by this process."""
    pid = os.getpid()
    return parent / f"{STAGING_PREFIX}{what}-{_host()}-{pid}.{_start_time(pid) or 'x'}-{uuid.uuid4().hex[:8]}"


owner_alive = process_alive  # a staging folder's owner: pid + start time (core.process_owner)


def _stale(name: str) -> bool:
    m = _NAME.match(name)
    if m is not None:
        if m["host"] != _host():
            return False  # another machine's, on a shared cache root: cannot judge
        return owner_alive(int(m["pid"]), None if m["start"] == "x" else m["start"]) is False
    m = _LEGACY.match(name)
    return m is not None and owner_alive(int(m["pid"])) is False


def remove_stale(parent: Path) -> list[Path]:
    """Delete the staging folders under ``parent`` whose owner process is gone (logged); returns them."""
    removed: list[Path] = []
    try:
        children = list(parent.iterdir())
    except OSError:
        return removed
    for p in children:
        if not p.name.startswith(STAGING_PREFIX) or not p.is_dir() or p.is_symlink() or not _stale(p.name):
            continue
        shutil.rmtree(p, ignore_errors=True)
        if not p.exists():
            removed.append(p)
            log.warning("removed %s: a staging folder left by process %s, which no longer runs (killed or "
                        "crashed mid-write)", p, (_NAME.match(p.name) or _LEGACY.match(p.name))["pid"])
    return removed
