"""Locate files shipped with the package (``config/``, ``models/``).

Lookup order (DESIGN.md §2): an explicit path first, then the package-relative path (the
source tree, or ``<prefix>/share/biview_touch_ros`` of a pip/colcon install), then
``ament_index_python`` (which only works when ``AMENT_PREFIX_PATH`` is set). An editable
install (``pip install -e .``) does not install data files, so the source-tree path matters.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

PACKAGE_NAME = "biview_touch_ros"
_PACKAGE_DIR = Path(__file__).resolve().parents[1]  # biview_touch_ros/ (this file is core/resources.py)


def share_dirs() -> list[Path]:
    """Candidate share directories in lookup order (existing or not)."""
    candidates = [_PACKAGE_DIR.parent]  # source tree / editable install
    for prefix in (sys.prefix, sys.base_prefix):
        candidates.append(Path(prefix) / "share" / PACKAGE_NAME)
    # <prefix>/lib/pythonX.Y/site-packages/<pkg> -> <prefix>/share/<pkg> (colcon, --prefix installs)
    if len(_PACKAGE_DIR.parents) > 3:
        candidates.append(_PACKAGE_DIR.parents[3] / "share" / PACKAGE_NAME)
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import get_package_share_directory

            candidates.append(Path(get_package_share_directory(PACKAGE_NAME)))
        except Exception:  # noqa: BLE001 - ament_index is optional; any failure means "not found"
            pass
    seen: list[Path] = []
    for c in candidates:
        if c not in seen:
            seen.append(c)
    return seen


def find_share_file(relative: str | os.PathLike, explicit: str | os.PathLike | None = None) -> Path:
    """Resolve a shipped file such as ``config/hand_layout.yaml``.

    Args:
        relative: path relative to the package share root, e.g. ``"models/small.pt"``.
        explicit: a user-given path; if set it must exist and wins over everything else.

    Raises:
        FileNotFoundError: naming every place that was searched.
    """
    if explicit is not None and str(explicit) != "":
        p = Path(explicit).expanduser()
        if p.exists():
            return p
        raise FileNotFoundError(f"file not found: {p} (given explicitly)")
    tried = []
    for root in share_dirs():
        p = root / relative
        tried.append(str(p))
        if p.exists():
            return p
    raise FileNotFoundError(
        f"shipped file {relative!s} not found; searched: {', '.join(tried)}"
        " (pass an explicit path, install the package, or set AMENT_PREFIX_PATH)"
    )


def config_path(name: str, explicit: str | os.PathLike | None = None) -> Path:
    """``config/<name>`` resolved with :func:`find_share_file`."""
    return find_share_file(Path("config") / name, explicit)


def model_path(name: str, explicit: str | os.PathLike | None = None) -> Path:
    """``models/<name>`` resolved with :func:`find_share_file`."""
    return find_share_file(Path("models") / name, explicit)


def parse_yaml(text: str, where: str, error: type[Exception] = ValueError) -> Any:
    """Parse YAML text, the project's one YAML parser: a syntax error becomes ``error("<where>: not valid YAML: ...")``.

    ``where`` names the text's origin (a file, a bag's embedded metadata) for the message.
    """
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise error(f"{where}: not valid YAML: {exc}") from exc


def load_yaml(path: str | os.PathLike, error: type[Exception] = ValueError) -> Any:
    """Parse a UTF-8 YAML file; a syntax error or undecodable bytes become ``error("<path>: not valid YAML: ...")``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not valid YAML: {exc}") from exc
    return parse_yaml(text, str(p), error)


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive merge: mappings merge key by key, everything else in ``over`` replaces ``base``."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_settings(path: str | os.PathLike, error: type[Exception] = ValueError,
                  _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a settings file: a YAML mapping, with ``extends: BASE`` resolved (the one loader of settings).

    ``BASE`` is a file next to ``path`` or a shipped ``config/`` file; it is read first (recursively)
    and this file is deep-merged over it (:func:`deep_merge`: mappings merge key by key, lists and
    scalars replace). An empty file is an empty mapping. Every failure (unreadable YAML, not a
    mapping, unknown base, an ``extends`` cycle) raises ``error`` naming the file.
    """
    p = Path(path).resolve()
    if p in _chain:
        raise error(f"{p}: 'extends' cycle: {' -> '.join(str(c) for c in (*_chain, p))}")
    doc = load_yaml(p, error)
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise error(f"{p}: expected a mapping at top level, got {type(doc).__name__}")
    base = doc.pop("extends", None)
    if base is None:
        return doc
    if not isinstance(base, str) or not base:
        raise error(f"{p}: extends: expected a file name, got {base!r}")
    parent = p.parent / base
    if not parent.is_file():
        try:
            parent = config_path(Path(base).name)
        except FileNotFoundError as exc:
            raise error(f"{p}: extends: base settings {base!r} not found ({exc})") from exc
    return deep_merge(load_settings(parent, error, (*_chain, p)), doc)


def resolve_named_config(name_or_path: str | os.PathLike, pattern: str, error: type[Exception] = ValueError,
                         what: str = "config") -> Path:
    """A shipped config by short name (``"small"`` -> ``config/<pattern with {name}>``) or a YAML path.

    Anything containing a path separator or ending in ``.yaml``/``.yml`` is taken as a path.
    Raises ``error`` naming the unknown name or the missing file.
    """
    s = str(name_or_path)
    is_path = isinstance(name_or_path, os.PathLike) or "/" in s or os.sep in s or s.endswith((".yaml", ".yml"))
    try:
        path = Path(s) if is_path else config_path(pattern.format(name=s))
    except FileNotFoundError as exc:
        raise error(f"unknown {what} '{s}': {exc}") from exc
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    return path
