"""Content records of served files (runtime cache entries, export directories) and their checks.

A file record is ``{"sha256": <64 hex>, "bytes": <size>}``. :func:`record_problem` says in words
what is wrong with a file against its record (missing, not a plain file, truncated / grown, another
content); :func:`inside` resolves a recorded relative path (symlinks too) and refuses one that lands
outside its directory. No ROS.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["HASH_CHUNK", "file_record", "file_sha256", "inside", "record_problem", "tree_records"]

#: bytes read at a time when hashing a file
HASH_CHUNK = 1 << 20


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def file_record(path: str | os.PathLike) -> dict[str, Any]:
    """``{"sha256", "bytes"}`` of a file."""
    return {"sha256": file_sha256(path), "bytes": os.path.getsize(path)}


def tree_records(root: Path, skip: Callable[[str], bool] = lambda rel: False,
                 hash_files: bool = True) -> dict[str, dict[str, Any]]:
    """Records of every file under ``root`` (relative POSIX path -> record; symlinks count as files,
    followed for the record), except ``skip(rel)``; ``hash_files=False``: the paths only (empty records)."""
    out: dict[str, dict[str, Any]] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if (p.is_file() or p.is_symlink()) and not skip(rel):
            out[rel] = file_record(p) if hash_files and p.is_file() else {}
    return out


def inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` with symlinks resolved, or None where it lies outside ``root`` (or ``rel`` is absolute)."""
    if not isinstance(rel, str) or not rel or os.path.isabs(rel):
        return None
    base = root.resolve()
    path = (root / rel).resolve()
    return path if path != base and path.is_relative_to(base) else None


def record_problem(path: Path, record: Any) -> str | None:
    """What is wrong with ``path`` against ``record`` (None: it matches): ``bytes: expected N, found M
    (truncated)``, ``sha256: expected <hex>, found <hex> (content changed)``, ``missing``, ..."""
    if not isinstance(record, Mapping) or not isinstance(record.get("sha256"), str) or \
            not isinstance(record.get("bytes"), int):
        return f"malformed record {record!r} (expected {{'sha256': hex, 'bytes': int}})"
    if not path.exists():
        return "missing"
    if not path.is_file():
        return "not a plain file"
    size = path.stat().st_size
    if size != record["bytes"]:
        return f"bytes: expected {record['bytes']}, found {size} ({'truncated' if size < record['bytes'] else 'grown'})"
    digest = file_sha256(path)
    if digest != record["sha256"]:
        return f"sha256: expected {record['sha256']}, found {digest} (content changed)"
    return None
