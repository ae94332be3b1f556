"""A small strict schema checker for the corpus YAML.

Every key of the corpus config is declared here with its kind and bounds; an unknown key, a
missing key or a value of the wrong kind raises :class:`CorpusConfigError` naming the dotted path
(``glove.drop_rate``), what was found and what was expected. Kinds:

- ``float`` / ``int`` / ``bool`` / ``str``: scalars (``lo``/``hi`` bounds inclusive).
- ``range``: ``[lo, hi]`` floats with ``lo <= hi`` inside the bounds (a uniform range); a scalar
  ``x`` is accepted as ``[x, x]``.
- ``int_range``: the same with integers.
- ``vec``: a list of ``n`` floats.
- ``choice``: one of ``choices``.
- ``map``: a nested mapping validated against ``spec``.
- ``str_map``: a mapping of free keys to ``item`` fields.
- ``list``: a list of ``item`` fields (at least ``lo`` entries).
- ``any_map``: a mapping passed through unchecked (validated later by its owner).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


class CorpusConfigError(ValueError):
    """A corpus config (or an override of it) is malformed; the message names the key."""


@dataclass(frozen=True)
class Field:
    """Declaration of one config value (see the module docstring for the kinds)."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    n: int | None = None
    choices: tuple[Any, ...] = ()
    spec: dict[str, Field] | None = None
    item: Field | None = None
    optional: bool = False
    default: Any = None
    doc: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _fmt_bounds(f: Field) -> str:
    if f.lo is not None and f.hi is not None:
        return f" in [{f.lo}, {f.hi}]"
    if f.lo is not None:
        return f" >= {f.lo}"
    if f.hi is not None:
        return f" <= {f.hi}"
    return ""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_bounds(v: float, f: Field, path: str, what: str) -> None:
    if (f.lo is not None and v < f.lo) or (f.hi is not None and v > f.hi):
        raise CorpusConfigError(f"{path}: {what} {v!r} out of bounds, expected a value{_fmt_bounds(f)}")


def check(value: Any, f: Field, path: str) -> Any:
    """Validate ``value`` against ``f``; return the normalized value (lists for ranges)."""
    k = f.kind
    if k == "float":
        if not _is_number(value):
            raise CorpusConfigError(f"{path}: expected a number{_fmt_bounds(f)}, got {value!r}")
        _check_bounds(float(value), f, path, "value")
        return float(value)
    if k == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise CorpusConfigError(f"{path}: expected an integer{_fmt_bounds(f)}, got {value!r}")
        _check_bounds(value, f, path, "value")
        return int(value)
    if k == "bool":
        if not isinstance(value, bool):
            raise CorpusConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if k == "str":
        if not isinstance(value, str) or not value:
            raise CorpusConfigError(f"{path}: expected a non-empty string, got {value!r}")
        return value
    if k == "choice":
        if value not in f.choices:
            raise CorpusConfigError(f"{path}: expected one of {list(f.choices)}, got {value!r}")
        return value
    if k in ("range", "int_range"):
        integer = k == "int_range"
        pair = [value, value] if _is_number(value) else value
        ok_item = (lambda x: isinstance(x, int) and not isinstance(x, bool)) if integer else _is_number
        if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not all(ok_item(x) for x in pair):
            kind = "integers" if integer else "numbers"
            raise CorpusConfigError(f"{path}: expected [lo, hi] ({kind}{_fmt_bounds(f)}), got {value!r}")
        lo, hi = (int(x) for x in pair) if integer else (float(x) for x in pair)
        if lo > hi:
            raise CorpusConfigError(f"{path}: range [{lo}, {hi}] runs backwards (expected lo <= hi)")
        _check_bounds(lo, f, path, "lower end")
        _check_bounds(hi, f, path, "upper end")
        return [lo, hi]
    if k == "vec":
        if (not isinstance(value, (list, tuple)) or len(value) != f.n
                or not all(_is_number(x) for x in value)):
            raise CorpusConfigError(f"{path}: expected a list of {f.n} numbers, got {value!r}")
        for x in value:
            _check_bounds(float(x), f, path, "entry")
        return [float(x) for x in value]
    if k == "map":
        assert f.spec is not None
        return check_map(value, f.spec, path)
    if k == "str_map":
        assert f.item is not None
        if not isinstance(value, dict) or not value:
            raise CorpusConfigError(f"{path}: expected a non-empty mapping, got {value!r}")
        return {str(key): check(v, f.item, f"{path}.{key}") for key, v in value.items()}
    if k == "list":
        assert f.item is not None
        if not isinstance(value, list):
            raise CorpusConfigError(f"{path}: expected a list, got {value!r}")
        if f.lo is not None and len(value) < f.lo:
            raise CorpusConfigError(f"{path}: expected at least {int(f.lo)} entries, got {len(value)}")
        return [check(v, f.item, f"{path}[{i}]") for i, v in enumerate(value)]
    if k == "any_map":
        if not isinstance(value, dict):
            raise CorpusConfigError(f"{path}: expected a mapping, got {value!r}")
        return value
    raise AssertionError(f"unknown field kind {k!r} at {path}")


def check_map(doc: Any, spec: dict[str, Field], path: str) -> dict[str, Any]:
    """Validate a mapping: every key known, every required key present."""
    if not isinstance(doc, dict):
        raise CorpusConfigError(f"{path}: expected a mapping with keys {sorted(spec)}, got {doc!r}")
    unknown = sorted(str(k) for k in doc if k not in spec)
    if unknown:
        raise CorpusConfigError(
            f"{path}: unknown key(s) {unknown} (known keys: {', '.join(sorted(spec))})"
        )
    out: dict[str, Any] = {}
    for key, f in spec.items():
        sub = f"{path}.{key}" if path else key
        if key not in doc or doc[key] is None:
            if f.optional:
                out[key] = f.default
                continue
            raise CorpusConfigError(f"{sub}: missing required key ({f.doc or f.kind})")
        out[key] = check(doc[key], f, sub)
    return out
