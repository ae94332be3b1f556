"""Run bookkeeping shared by the tools: JSONL metrics log, JSON files, provenance.

The JSONL log has one JSON object per line; metric lines carry ``"step"``, event lines carry
``"event"`` (e.g. ``collapse_warning``) and the step they happened at. Reopening a log to resume at
step ``s`` drops every line with a step > ``s`` so the log of a resumed run equals the log of an
uninterrupted one.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = ["MetricsLog", "git_revision", "provenance", "read_jsonl", "write_json"]


def _clean(v: Any) -> Any:
    """JSON-safe value: NaN / inf -> None, numpy scalars -> Python numbers, tuples -> lists."""
    if isinstance(v, str):
        return str(v)  # plain str (e.g. torch's TorchVersion is a str subclass that weights_only rejects)
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        try:
            v = v.item()
        except (ValueError, AttributeError):
            v = v.tolist() if hasattr(v, "tolist") else str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (tmp file + rename); NaN/inf become null."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(_clean(obj), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, p)
    return p


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """All records of a JSONL file (missing file -> empty list)."""
    p = Path(path)
    if not p.exists():
        return []
    out = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{p}:{n}: not a JSON line: {exc}") from exc
    return out


class MetricsLog:
    """Append-only JSONL metrics log.

    Args:
        path: the ``.jsonl`` file.
        resume_step: when resuming at this step, existing lines with a larger step are dropped;
            ``None`` starts a fresh log (an existing file is truncated).
        enabled: ``False`` turns every call into a no-op (non-main DDP ranks).
    """

    def __init__(self, path: str | os.PathLike, resume_step: int | None = None, enabled: bool = True) -> None:
        self.path = Path(path)
        self.enabled = enabled
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old = read_jsonl(self.path) if resume_step is not None else []
        kept = [r for r in old if int(r.get("step", -1)) <= resume_step]
        with self.path.open("w") as fh:
            for r in kept:
                fh.write(json.dumps(r) + "\n")

    def write(self, record: dict[str, Any]) -> None:
        """Append one record (NaN/inf written as null)."""
        if not self.enabled:
            return
        with self.path.open("a") as fh:
            fh.write(json.dumps(_clean(record)) + "\n")


def git_revision(cwd: str | os.PathLike | None = None) -> str | None:
    """``git describe --always --dirty`` of the source tree, or None outside a git checkout."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=cwd or Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=10, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def provenance(**extra: Any) -> dict[str, Any]:
    """Who/when/what: UTC time, command line, git revision, python and torch versions, plus ``extra``."""
    import torch

    info: dict[str, Any] = {
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(["biview-touch", *sys.argv[1:]]) if sys.argv and "biview-touch" in sys.argv[0]
        else " ".join(sys.argv),
        "git": git_revision(),
        "python": sys.version.split()[0],
        "torch": str(torch.__version__),
    }
    info.update(_clean(extra))
    return info
