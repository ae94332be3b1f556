"""Putting a built window cache in place, crash-safe at every step, and finishing what a killed run left.

A cache for ``out`` is built in the staging folder ``.<name>.partial-<pid>`` (with an ``OWNER``
record) beside it. :func:`publish` then, each step one file-system operation of :data:`FS`:

1. removes ``OWNER`` and writes ``meta.json`` atomically (``meta.json.tmp``, fsync, rename): from
   here the staging folder is a complete cache (:func:`~biview_touch_ros.data.cache_format.cache_problem`);
2. under an exclusive ``flock`` of ``out``'s parent folder (one swap at a time; the kernel drops it
   when its holder dies): an existing ``out`` is renamed to ``.<name>.replaced-<pid>``, then the
   staging folder to ``out`` (a failure in between renames the old cache back);
3. removes the replaced cache, ``meta.json`` first (so a half-removed folder is never complete).

A kill between any two operations leaves ``out`` complete (the old or the new cache), or -- between
the two renames of step 2, or after step 1 of a first build -- ``out`` missing and a complete
sibling: readers read that one (:func:`~biview_touch_ros.data.cache_format.locate_cache`), and the
next run renames it to ``out`` (:func:`recover`: the finished new cache before the old one) before it
removes the leftovers of dead runs (:func:`remove_stale_staging`). A complete sibling is removed only
once ``out`` is a complete cache: the only complete copy is never deleted.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from biview_touch_ros.core.process_owner import process_alive, process_start_time
from biview_touch_ros.data.cache_format import (
    META_FILE,
    OWNER_FILE,
    REPLACED_TAG,
    STAGING_TAG,
    WindowsError,
    cache_problem,
    left_caches,
    sibling_dirs,
    staging_dir,
)

__all__ = ["FS", "FsSeam", "check_out", "owner_alive", "publish", "recover", "remove_stale_staging", "start_staging",
           "swap_lock"]


class FsSeam:
    """The file-system operations of publishing and recovering a cache, one call each.

    ``hook(op, path)``, when set, is called after each operation completes (``op``: ``start``,
    ``unlink``, ``write``, ``rename``, ``rmtree``); a test stops the process there (a real SIGKILL)
    to check every intermediate state.
    """

    def __init__(self) -> None:
        self.hook: Callable[[str, Path], None] | None = None

    def _done(self, op: str, path: Path) -> None:
        if self.hook is not None:
            self.hook(op, path)

    def start(self, path: Path) -> None:
        """Mark the start of a publish (a hook point before any change)."""
        self._done("start", path)

    def unlink(self, path: Path) -> None:
        path.unlink()
        self._done("unlink", path)

    def write_atomic(self, path: Path, text: str) -> None:
        """Write ``path`` via ``<path>.tmp`` + fsync + rename: it exists whole or not at all."""
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        self._done("write", tmp)
        self.rename(tmp, path)

    def rename(self, src: Path, dst: Path) -> None:
        """Atomic rename (same folder), the folder's entry synced."""
        src.rename(dst)
        _fsync_dir(dst.parent)
        self._done("rename", src)

    def rmtree(self, path: Path) -> None:
        """Remove a cache folder: ``meta.json`` first (it stops being a complete cache), then the rest."""
        with contextlib.suppress(FileNotFoundError):
            self.unlink(path / META_FILE)
        shutil.rmtree(path, ignore_errors=True)
        self._done("rmtree", path)


FS = FsSeam()


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def swap_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` of ``out``'s parent folder (swaps and recoveries of one folder, one at a time).

    Where the file system has no ``flock`` (some network mounts) it runs unlocked.
    """
    try:
        fd = os.open(out.parent, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        yield
        return
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


# ============================================================================= owners





def _owner_record() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "start": process_start_time(os.getpid()),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def owner_alive(pid: int, owner: dict[str, Any] | None) -> bool | None:
    """Whether the process that made a staging folder still runs (None: cannot tell, another host)."""
    if owner and owner.get("host") not in (None, socket.gethostname()):
        return None
    return process_alive(pid, owner.get("start") if owner else None)


def _owner_of(d: Path) -> dict[str, Any] | None:
    with contextlib.suppress(OSError, ValueError):
        owner = json.loads((d / OWNER_FILE).read_text(encoding="utf-8"))
        return owner if isinstance(owner, dict) else None
    return None


def _dead(d: Path, pid: int) -> bool:
    return pid != os.getpid() and owner_alive(pid, _owner_of(d)) is False


def _tree_bytes(path: Path) -> int:
    total = 0
    for f in path.rglob("*"):
        with contextlib.suppress(OSError):
            if f.is_file():
                total += f.stat().st_size
    return total


# ============================================================================= recovery


def recover(out: str | os.PathLike) -> list[dict[str, Any]]:
    """Put back the cache a killed build or swap left beside a missing ``out`` (call under :func:`swap_lock`).

    The best complete sibling of a dead run (:func:`~biview_touch_ros.data.cache_format.left_caches`:
    a finished new cache before a replaced old one) is renamed to ``out``.

    Returns:
        ``[{"path", "pid", "cache": "new" | "old", "restored_to"}]`` of what was moved (empty: nothing to do).
    """
    out = Path(out)
    for d, pid in left_caches(out):
        if not _dead(d, pid):
            continue
        FS.rename(d, out)
        kind = "new" if d.name.startswith(f".{out.name}.{STAGING_TAG}-") else "old"
        return [{"path": str(d), "pid": pid, "cache": kind, "restored_to": str(out)}]
    return []


def remove_stale_staging(out: str | os.PathLike) -> list[dict[str, Any]]:
    """Remove the staging folders of ``out`` left by runs that no longer run (killed, crashed).

    Looks for ``.<out name>.partial-<pid>`` (and ``.<out name>.replaced-<pid>``, an old cache moved
    aside during ``--overwrite``) beside ``out``; one whose owner process is gone is deleted. A
    folder of a live process, or of another host, is left alone, and so is a complete cache while
    ``out`` is not one (it may be the only copy: :func:`recover` puts it back).

    Returns:
        ``[{"path", "pid", "bytes"}]`` of what was removed.
    """
    out = Path(out)
    removed: list[dict[str, Any]] = []
    out_ok: bool | None = None
    for tag in (STAGING_TAG, REPLACED_TAG):
        for d, pid in sibling_dirs(out, tag):
            if not _dead(d, pid):
                continue
            if out_ok is None:
                out_ok = cache_problem(out) is None
            if not out_ok and cache_problem(d) is None:
                continue  # a complete copy while out is not one: never delete it
            size = _tree_bytes(d)
            FS.rmtree(d)
            if not d.exists():
                removed.append({"path": str(d), "pid": pid, "bytes": size})
    return removed


# ============================================================================= building and publishing


def check_out(out: Path, overwrite: bool) -> None:
    """``out`` is free, or a window cache that ``overwrite`` allows to replace."""
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise WindowsError(f"output {out} exists (pass --overwrite to replace a window cache)")
        if not (out / META_FILE).is_file():
            raise WindowsError(f"output {out} exists and is not a window cache (no {META_FILE}); refusing to replace")


def start_staging(out: Path) -> Path:
    """A fresh staging folder for ``out`` holding this process's ``OWNER`` record."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_dir(out)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    (tmp / OWNER_FILE).write_text(json.dumps(_owner_record()) + "\n", encoding="utf-8")
    return tmp


def publish(tmp: Path, out: Path, meta: dict[str, Any], overwrite: bool) -> None:
    """Write ``meta.json`` into the staging folder ``tmp`` and swap it in as ``out`` (see the module doc)."""
    FS.start(tmp)
    FS.unlink(tmp / OWNER_FILE)
    FS.write_atomic(tmp / META_FILE, json.dumps(meta, indent=1) + "\n")
    old = None
    with swap_lock(out):
        check_out(out, overwrite)  # again: another run may have made out meanwhile
        try:
            if out.exists() or out.is_symlink():
                old = staging_dir(out, tag=REPLACED_TAG)
                if old.exists():  # a dead run's, with our (reused) pid: out is the cache, this is not
                    FS.rmtree(old)
                FS.rename(out, old)
            FS.rename(tmp, out)
        except BaseException:  # an error or a signal between the renames: the old cache goes back
            if old is not None and old.exists() and not out.exists():
                with contextlib.suppress(OSError):
                    old.rename(out)
            raise
    if old is not None:
        FS.rmtree(old)
