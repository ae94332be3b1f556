"""The one settings schema: declared fields, one bound convention, one :class:`ConfigError`.

Every settings file of the package (model, train, objective, labels, windows, probe, evaluate,
bench, demo, corpus, node) is described by a *table* -- a mapping of key -> :class:`Field` -- and
read into a frozen dataclass (a :class:`Settings` subclass). Callers only ever see the dataclass:
nested sections become nested frozen records, lists become tuples and free-key mappings become
read-only mappings.

Field kinds:

- ``float`` / ``int`` / ``bool`` / ``str``: scalars. Floats must be finite. Strings are non-empty
  unless ``empty_ok`` (then ``""`` is a value, e.g. "the shipped file"); ``pattern``: a regular
  expression the whole string must match.
- ``range``: ``[lo, hi]`` floats with ``lo <= hi`` (a uniform range); a scalar ``x`` means
  ``[x, x]``. ``int_range``: the same with integers.
- ``vec``: exactly ``n`` floats.
- ``choice``: one of ``choices``.
- ``map``: a nested section validated against ``spec`` (read into ``record`` if given, else into a
  frozen record generated from ``spec``).
- ``str_map``: free keys (strings), each value checked against ``item``.
- ``list``: entries checked against ``item``; ``n`` = exact length, ``min_len`` = least length,
  ``unique`` = no repeats.
- ``any_map``: a mapping passed on unchecked, for a section whose owner validates it later
  (frozen deeply: nested mappings become read-only mappings, lists tuples).

**The bound convention** (one for every file): ``lo`` / ``hi`` are inclusive unless ``lo_open`` /
``hi_open`` make them exclusive, and every message writes them as an interval, ``[0, 1)``.
A key that is missing or ``null`` is an error unless the field is ``optional`` (then ``default``
is used) or ``nullable`` (the key must be written, but ``null`` is a value: ``None``). Every error
names the file, the dotted key path (``glove.drop_rate``, ``budgets[2]``), the value found and what
was expected.
"""

from __future__ import annotations

import contextvars
import dataclasses
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from biview_touch_ros.core.resources import config_path, load_settings, resolve_named_config


class ConfigError(ValueError):
    """A settings file (or a mapping built in code) is malformed.

    The message names the source (file path), the key path, the value and what was expected.
    """


KINDS = ("float", "int", "bool", "str", "range", "int_range", "vec", "choice", "map", "str_map", "list", "any_map")


@dataclass(frozen=True, eq=False)
class Field:
    """Declaration of one settings value (see the module docstring for the kinds and bounds)."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    n: int | None = None
    min_len: int = 0
    unique: bool = False
    choices: tuple[Any, ...] = ()
    spec: Mapping[str, Field] | None = None
    item: Field | None = None
    record: type | None = None
    optional: bool = False
    default: Any = None
    nullable: bool = False
    empty_ok: bool = False
    pattern: str | None = None
    doc: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise AssertionError(f"unknown field kind {self.kind!r} (known: {', '.join(KINDS)})")
        if self.kind == "map" and self.spec is None and self.record is None:
            raise AssertionError("a 'map' field needs a spec or a record")
        if self.kind in ("str_map", "list") and self.item is None:
            raise AssertionError(f"a {self.kind!r} field needs an item field")

    @property
    def table(self) -> Mapping[str, Field]:
        """The nested table of a ``map`` field (its record's ``TABLE`` when only a record is given)."""
        if self.spec is not None:
            return self.spec
        return self.record.TABLE  # type: ignore[union-attr]


def interval(f: Field) -> str:
    """The field's bounds as an interval, ``[0, 1)``, ``(0, inf)``; ``""`` when unbounded."""
    if f.lo is None and f.hi is None:
        return ""
    lo = "-inf" if f.lo is None else f"{f.lo:g}"
    hi = "inf" if f.hi is None else f"{f.hi:g}"
    left = "(" if f.lo_open or f.lo is None else "["
    right = ")" if f.hi_open or f.hi is None else "]"
    return f"{left}{lo}, {hi}{right}"


def in_bounds(v: float, f: Field) -> bool:
    """Whether ``v`` lies inside the field's interval (the one place bounds are compared)."""
    if f.lo is not None and (v <= f.lo if f.lo_open else v < f.lo):
        return False
    if f.hi is not None and (v >= f.hi if f.hi_open else v > f.hi):
        return False
    return True


def _in(f: Field) -> str:
    rng = interval(f)
    return f" in {rng}" if rng else ""


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _bounded(v: float, f: Field, path: str, what: str) -> None:
    if not in_bounds(v, f):
        raise ConfigError(f"{path}: {what} {v!r} out of bounds, expected a value in {interval(f)}")


def _check_float(value: Any, f: Field, path: str) -> float:
    if not _is_number(value) or not math.isfinite(value):
        raise ConfigError(f"{path}: expected a finite number{_in(f)}, got {value!r}")
    _bounded(float(value), f, path, "value")
    return float(value)


def _check_int(value: Any, f: Field, path: str) -> int:
    if not _is_int(value):
        raise ConfigError(f"{path}: expected an integer{_in(f)}, got {value!r}")
    _bounded(value, f, path, "value")
    return int(value)


def _check_bool(value: Any, f: Field, path: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{path}: expected true or false, got {value!r}")
    return value


def _check_str(value: Any, f: Field, path: str) -> str:
    if not isinstance(value, str) or (not value.strip() and not (f.empty_ok and value == "")):
        raise ConfigError(f"{path}: expected a {'' if f.empty_ok else 'non-empty '}string, got {value!r}")
    if f.pattern is not None and not (f.empty_ok and value == "") and re.fullmatch(f.pattern, value) is None:
        raise ConfigError(f"{path}: expected a string matching {f.pattern!r}, got {value!r}")
    return value


def _check_choice(value: Any, f: Field, path: str) -> Any:
    if isinstance(value, bool) or value not in f.choices:
        raise ConfigError(f"{path}: expected one of {list(f.choices)}, got {value!r}")
    return value


def _check_range(value: Any, f: Field, path: str) -> list[Any]:
    integer = f.kind == "int_range"
    ok_item = _is_int if integer else (lambda x: _is_number(x) and math.isfinite(x))
    pair = [value, value] if ok_item(value) else value
    if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not all(ok_item(x) for x in pair):
        kind = "integers" if integer else "numbers"
        raise ConfigError(f"{path}: expected [lo, hi] ({kind}{_in(f)}), got {value!r}")
    lo, hi = (int(x) for x in pair) if integer else (float(x) for x in pair)
    if lo > hi:
        raise ConfigError(f"{path}: range [{lo}, {hi}] runs backwards (expected lo <= hi)")
    _bounded(lo, f, path, "lower end")
    _bounded(hi, f, path, "upper end")
    return [lo, hi]


def _check_vec(value: Any, f: Field, path: str) -> list[float]:
    if (not isinstance(value, (list, tuple)) or len(value) != f.n
            or not all(_is_number(x) and math.isfinite(x) for x in value)):
        raise ConfigError(f"{path}: expected a list of {f.n} finite numbers{_in(f)}, got {value!r}")
    for x in value:
        _bounded(float(x), f, path, "entry")
    return [float(x) for x in value]


def _check_str_map(value: Any, f: Field, path: str) -> dict[str, Any]:
    assert f.item is not None
    if not isinstance(value, dict) or not value:
        raise ConfigError(f"{path}: expected a non-empty mapping, got {value!r}")
    out = {}
    for key, v in value.items():
        if not isinstance(key, str):
            raise ConfigError(f"{path}: keys must be strings, got {key!r}")
        out[key] = check(v, f.item, f"{path}.{key}")
    return out


def _check_list(value: Any, f: Field, path: str) -> list[Any]:
    assert f.item is not None
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{path}: expected a list, got {value!r}")
    if f.n is not None and len(value) != f.n:
        raise ConfigError(f"{path}: expected exactly {f.n} entries, got {len(value)}: {list(value)!r}")
    if len(value) < f.min_len:
        raise ConfigError(f"{path}: expected at least {f.min_len} entr{'y' if f.min_len == 1 else 'ies'},"
                          f" got {len(value)}")
    out_list = [check(v, f.item, f"{path}[{i}]") for i, v in enumerate(value)]
    if f.unique:
        seen: list[Any] = []
        for i, v in enumerate(out_list):
            if v in seen:
                raise ConfigError(f"{path}[{i}]: {v!r} is repeated (expected distinct entries)")
            seen.append(v)
    return out_list


def _check_any_map(value: Any, f: Field, path: str) -> dict[Any, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: expected a mapping, got {value!r}")
    return value


def check(value: Any, f: Field, path: str) -> Any:
    """Validate ``value`` against ``f``; returns the normalized plain value (maps as dicts, lists as lists).

    Raises:
        ConfigError: ``"<path>: <what was wrong>, expected <...>"`` (no source prefix; see :func:`parse`).
    """
    if f.kind == "map":
        return check_map(value, f.table, path)
    checker = _CHECKERS.get(f.kind)
    if checker is None:
        raise AssertionError(f"unknown field kind {f.kind!r} at {path}")
    return checker(value, f, path)


#: field kind -> its checker (``map`` recurses through :func:`check_map`)
_CHECKERS = {
    "float": _check_float, "int": _check_int, "bool": _check_bool, "str": _check_str, "choice": _check_choice,
    "range": _check_range, "int_range": _check_range, "vec": _check_vec, "str_map": _check_str_map,
    "list": _check_list, "any_map": _check_any_map,
}


def check_map(doc: Any, spec: Mapping[str, Field], path: str = "") -> dict[str, Any]:
    """Validate a mapping against a table: every key known, every required key present; plain dict out."""
    where = path or "top level"
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a mapping with keys {sorted(spec)}, got {doc!r}")
    unknown = sorted(str(k) for k in doc if k not in spec)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} (known keys: {', '.join(sorted(spec))})")
    out: dict[str, Any] = {}
    for key, f in spec.items():
        sub = f"{path}.{key}" if path else key
        if key not in doc or doc[key] is None:
            if f.nullable and key in doc:
                out[key] = None
                continue
            if f.optional:
                out[key] = f.default
                continue
            null_ok = "; null is allowed" if f.nullable else ""
            raise ConfigError(f"{sub}: missing required key ({f.doc or f.kind}{null_ok})")
        out[key] = check(doc[key], f, sub)
    return out


# ------------------------------------------------------------------------------------ frozen records
_GENERATED: dict[int, type] = {}


def record_type(spec: Mapping[str, Field], name: str = "Section") -> type:
    """A frozen dataclass with one attribute per key of ``spec`` (generated once per table)."""
    key = id(spec)
    if key not in _GENERATED:
        qual = f"_{name}_{len(_GENERATED)}"  # module-level and unique, so records pickle
        cls = dataclasses.make_dataclass(qual, [(k, Any) for k in spec], frozen=True, bases=(Record,),
                                         namespace={"__module__": __name__})
        cls.TABLE = spec
        globals()[qual] = cls
        _GENERATED[key] = cls
    return _GENERATED[key]


def freeze(value: Any, f: Field, name: str = "Section") -> Any:
    """A checked plain value (from :func:`check`) as its frozen form: records, tuples, read-only maps."""
    if value is None:
        return None
    if f.kind == "map":
        cls = f.record or record_type(f.table, name)
        return cls(**{k: freeze(value[k], sf, _camel(k)) for k, sf in f.table.items()})
    if f.kind == "str_map":
        return FrozenMap({k: freeze(v, f.item, _camel(k)) for k, v in value.items()})  # type: ignore[arg-type]
    if f.kind == "list":
        return tuple(freeze(v, f.item, name) for v in value)  # type: ignore[arg-type]
    if f.kind in ("range", "int_range", "vec"):
        return tuple(value)
    if f.kind == "any_map":
        return freeze_plain(value)
    return value


def freeze_plain(value: Any) -> Any:
    """Unchecked plain data (YAML/JSON) deep-frozen: mappings -> :class:`FrozenMap`, lists -> tuples."""
    if isinstance(value, Mapping):
        return FrozenMap({k: freeze_plain(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(freeze_plain(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """The plain (YAML/JSON-ready) form of a frozen value: records and read-only maps -> dicts, tuples -> lists."""
    if isinstance(value, Record):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [thaw(v) for v in value]
    return value


class FrozenMap(Mapping):
    """A read-only mapping (free-key sections, such as ``loss_weights``); picklable, hashable by content."""

    __slots__ = ("_d",)

    def __init__(self, data: Mapping[str, Any] | None = None) -> None:
        self._d = dict(data or {})

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self):
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Mapping) and dict(self._d) == dict(other)

    def __hash__(self) -> int:
        return hash(tuple(sorted((k, repr(v)) for k, v in self._d.items())))

    def __reduce__(self):
        return (FrozenMap, (self._d,))


def _camel(key: str) -> str:
    return "".join(p.capitalize() for p in key.split("_")) or "Section"


class Record:
    """Base of every frozen settings record (generated sections and :class:`Settings` classes)."""

    TABLE: ClassVar[Mapping[str, Field]] = {}

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping that the table accepts again (round-trips exactly)."""
        return {f.name: thaw(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]


S = TypeVar("S", bound="Settings")

#: set while :meth:`Settings.from_dict` builds its (already checked) values: skips ``CHECK_ON_INIT``
_CHECKED: contextvars.ContextVar[bool] = contextvars.ContextVar("schema_checked", default=False)


class Settings(Record):
    """A settings file's frozen dataclass: subclasses declare ``TABLE`` and the dataclass fields.

    Subclasses are ``@dataclass(frozen=True)`` with one field per ``TABLE`` key (same names) and may
    override :meth:`validate` for cross-field rules; ``PATTERN`` (``"train_{name}.yaml"``) lets
    :meth:`load` take a shipped short name.

    Optional class settings:

    - ``FILE``: the one shipped file of this kind (``"objective.yaml"``): :meth:`load` takes an
      explicit path or ``None`` for the shipped file (no short names); a missing explicit path is
      ``FileNotFoundError``, as :func:`~biview_touch_ros.core.resources.find_share_file` raises.
    - ``SECTIONS``: the file groups values into sections (``TABLE`` is a table of ``map`` fields)
      but the dataclass keeps them as flat attributes: ``{section: {file key: attribute}}``.
      :meth:`from_dict` reads and :meth:`to_dict` writes the file's layout (errors name the file's
      key paths, ``phase.delta``); :meth:`replace` and :meth:`fields` use the attribute names.
    - ``CHECK_ON_INIT``: direct construction (``Cls(...)``, ``dataclasses.replace``) is validated
      like :meth:`from_dict` (source ``"Cls(...)"``; lists become tuples; a nested section must
      already be its record).
    """

    PATTERN: ClassVar[str] = "{name}.yaml"
    WHAT: ClassVar[str] = "settings"
    FILE: ClassVar[str | None] = None
    SECTIONS: ClassVar[Mapping[str, Mapping[str, str]] | None] = None
    CHECK_ON_INIT: ClassVar[bool] = False

    @classmethod
    def attributes(cls) -> dict[str, Field]:
        """Attribute name -> its field (``TABLE`` itself unless ``SECTIONS`` spreads sections over attributes)."""
        if cls.SECTIONS is None:
            return dict(cls.TABLE)
        return {attr: cls.TABLE[sec].table[key] for sec, keys in cls.SECTIONS.items() for key, attr in keys.items()}

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        """Attribute names of the settings in declaration order."""
        return tuple(cls.attributes())

    @classmethod
    def from_dict(cls: type[S], doc: Any, source: str = "<settings>") -> S:
        """Validate ``doc`` against ``TABLE`` and build the frozen settings.

        Raises:
            ConfigError: ``"<source>: <key path>: <problem>, expected <...>"``.
        """
        values = parse(doc, cls.TABLE, source)
        if cls.SECTIONS is not None:
            values = {attr: values[sec][key] for sec, keys in cls.SECTIONS.items() for key, attr in keys.items()}
        fields = cls.attributes()
        token = _CHECKED.set(True)
        try:
            obj = cls(**{k: freeze(v, fields[k], _camel(k)) for k, v in values.items()})
        finally:
            _CHECKED.reset(token)
        obj.validate(source)
        return obj

    @classmethod
    def load(cls: type[S], name_or_path: str | os.PathLike | None = None) -> S:
        """Read a shipped short name (``PATTERN``) or a YAML path; ``extends`` is resolved (every file).

        With ``FILE`` set: an explicit path, or ``None`` / ``""`` for the shipped ``config/<FILE>``.
        """
        if cls.FILE is not None:
            path = config_path(cls.FILE, name_or_path)
        else:
            path = resolve_named_config(name_or_path if name_or_path not in (None, "") else cls.default_name(),
                                        cls.PATTERN, ConfigError, cls.WHAT)
        return cls.from_dict(load_settings(path, ConfigError), str(path))

    def __post_init__(self) -> None:
        """With ``CHECK_ON_INIT``: validate a directly constructed instance (see the class docstring)."""
        if not self.CHECK_ON_INIT or _CHECKED.get():
            return
        source = f"{type(self).__name__}(...)"
        for key, f in self.attributes().items():
            value = getattr(self, key)
            if f.kind == "map" and value is not None:
                want = f.record or Record
                if not isinstance(value, want):
                    raise fail(source, key, f"expected a {want.__name__}, got {type(value).__name__}")
                continue
            try:
                checked = check_map({key: thaw(value)}, {key: f})[key]
            except ConfigError as exc:
                raise ConfigError(f"{source}: {exc}") from None
            object.__setattr__(self, key, freeze(checked, f, _camel(key)))
        self.validate(source)

    @classmethod
    def default_name(cls) -> str:
        """Short name loaded when no file is given (override in subclasses with a default)."""
        raise ConfigError(f"{cls.WHAT}: no settings file given")

    def validate(self, source: str) -> None:
        """Cross-field rules; raise :func:`fail` errors. Default: none."""

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping that :meth:`from_dict` accepts again (round-trips exactly; the file's layout)."""
        return self._layout({k: thaw(getattr(self, k)) for k in self.attributes()})

    @classmethod
    def _layout(cls, flat: dict[str, Any]) -> dict[str, Any]:
        """Attribute values in the file's layout (grouped into ``SECTIONS`` when the class has them)."""
        if cls.SECTIONS is None:
            return flat
        return {sec: {key: flat[attr] for key, attr in keys.items()} for sec, keys in cls.SECTIONS.items()}

    def replace(self: S, source: str = "<settings> (replaced)", **changes: Any) -> S:
        """A copy with some keys (attribute names) changed, validated like :meth:`from_dict`."""
        known = self.attributes()
        unknown = sorted(set(changes) - set(known))
        if unknown:
            raise ConfigError(f"{source}: replace(): unknown key(s) {unknown} (known keys: {', '.join(known)})")
        flat = {k: thaw(getattr(self, k)) for k in known}
        flat.update({k: thaw(v) for k, v in changes.items()})
        return type(self).from_dict(self._layout(flat), source)


def parse(doc: Any, spec: Mapping[str, Field], source: str, path: str = "") -> dict[str, Any]:
    """:func:`check_map` with the source (file) named in front of every error."""
    try:
        return check_map(doc, spec, path)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def fail(source: str, path: str, message: str) -> ConfigError:
    """A cross-field error in the house format (``raise fail(src, "window", "not divisible by ...")``)."""
    return ConfigError(f"{source}: {path}: {message}")


__all__ = ["ConfigError", "Field", "FrozenMap", "Record", "Settings", "check", "check_map", "fail", "freeze",
           "freeze_plain", "in_bounds", "interval", "parse", "record_type", "thaw"]
