"""Every shipped settings file, through the one schema (``biview_touch_ros/core/schema.py``).

Table-driven over ``config/*.yaml``: each file loads into a frozen dataclass; a wrong type, an
out-of-range value and an unknown key (top level and nested) are each refused with one
:class:`ConfigError` whose message names the file and the dotted key path; overlays
(``extends:``) resolve to their base with the overlay's keys applied. A new file in ``config/``
without an entry here fails the coverage test.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml

from biview_touch_ros.core.resources import deep_merge, load_settings, load_yaml
from biview_touch_ros.core.schema import ConfigError, Field, Settings

CONFIG = Path(__file__).resolve().parents[1] / "config"

#: shipped file -> "module:Class" of the Settings class that reads it
LOADERS: dict[str, str] = {
    "bench.yaml": "biview_touch_ros.serving.bench_settings:BenchSettings",
    "calibration_example.yaml": "biview_touch_ros.stream.glove_input:GloveCalibration",
    "corpus_small.yaml": "biview_touch_ros.data.corpus.config:CorpusSettings",
    "corpus_train.yaml": "biview_touch_ros.data.corpus.config:CorpusSettings",
    "demo.yaml": "biview_touch_ros.ros.demo:DemoSettings",
    "evaluate.yaml": "biview_touch_ros.train.evaluate:EvaluateSettings",
    "evaluate_small.yaml": "biview_touch_ros.train.evaluate:EvaluateSettings",
    "evaluate_mask90.yaml": "biview_touch_ros.train.evaluate:EvaluateSettings",
    "evaluate_hidden_load.yaml": "biview_touch_ros.train.evaluate:EvaluateSettings",
    "labels.yaml": "biview_touch_ros.data.labels:LabelConfig",
    "model_paper.yaml": "biview_touch_ros.model.config:ModelConfig",
    "model_small.yaml": "biview_touch_ros.model.config:ModelConfig",
    "model_tiny.yaml": "biview_touch_ros.model.config:ModelConfig",
    "node.yaml": "biview_touch_ros.stream.settings:NodeSettings",
    "objective.yaml": "biview_touch_ros.model.losses:ObjectiveConfig",
    "objective_mask90.yaml": "biview_touch_ros.model.losses:ObjectiveConfig",
    "probe.yaml": "biview_touch_ros.train.probe:ProbeSettings",
    "probe_small.yaml": "biview_touch_ros.train.probe:ProbeSettings",
    "probe_hidden_load.yaml": "biview_touch_ros.train.probe:ProbeSettings",
    "runtimes.yaml": "biview_touch_ros.serving.runtime_settings:RuntimeSettings",
    "train_small.yaml": "biview_touch_ros.train.config:TrainConfig",
    "train_small_mask90.yaml": "biview_touch_ros.train.config:TrainConfig",
    "view.yaml": "biview_touch_ros.ros.view_state:ViewSettings",
    "train_small_partner.yaml": "biview_touch_ros.train.config:TrainConfig",
    "train_tiny.yaml": "biview_touch_ros.train.config:TrainConfig",
    "windows.yaml": "biview_touch_ros.data.windows_config:WindowsConfig",
}

#: shipped YAML files that are data, not settings (with the reason)
NOT_SETTINGS = {
    "hand_layout.yaml": "the glove's geometry (taxel positions, regions), read and checked by layout.py",
}

NUMERIC = ("float", "int")


def settings_class(name: str) -> type[Settings]:
    module, cls = LOADERS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def leaves(table: Mapping[str, Field], prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Field]]:
    """(key path, field) of every leaf of a table, depth first, nested sections included."""
    for key, f in table.items():
        if f.kind == "map":
            yield from leaves(f.table, (*prefix, key))
        else:
            yield (*prefix, key), f


def sections(table: Mapping[str, Field], prefix: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    for key, f in table.items():
        if f.kind == "map":
            yield (*prefix, key)
            yield from sections(f.table, (*prefix, key))


def get(doc: Any, path: tuple[str, ...]) -> Any:
    for k in path:
        if not isinstance(doc, dict) or k not in doc:
            return None
        doc = doc[k]
    return doc


def put(doc: dict, path: tuple[str, ...], value: Any) -> dict:
    out = copy.deepcopy(doc)
    node = out
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return out


def write(tmp_path: Path, name: str, doc: dict) -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def refused(cls: type[Settings], path: Path, *needles: str) -> str:
    with pytest.raises(ConfigError) as exc:
        cls.load(path)
    msg = str(exc.value)
    assert str(path) in msg, f"message does not name the file {path}: {msg}"
    for n in needles:
        assert n in msg, f"message does not name {n!r}: {msg}"
    return msg


SHIPPED = sorted(LOADERS)


def test_every_shipped_yaml_is_covered() -> None:
    files = sorted(p.name for p in CONFIG.glob("*.yaml"))
    assert set(files) == set(LOADERS) | set(NOT_SETTINGS), (
        f"not covered: {sorted(set(files) - set(LOADERS) - set(NOT_SETTINGS))}; "
        f"gone: {sorted(set(LOADERS) - set(files))}")


@pytest.mark.parametrize("name", SHIPPED)
def test_loads_into_a_frozen_dataclass(name: str) -> None:
    cls = settings_class(name)
    s = cls.load(CONFIG / name)
    assert isinstance(s, Settings) and dataclasses.is_dataclass(s)
    first = dataclasses.fields(s)[0].name
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(s, first, getattr(s, first))
    # no raw dict anywhere in the loaded value: sections are records, lists are tuples
    stack = [getattr(s, f.name) for f in dataclasses.fields(s)]
    while stack:
        v = stack.pop()
        assert not isinstance(v, (dict, list)), f"{name}: a raw {type(v).__name__} reached the caller: {v!r}"
        if dataclasses.is_dataclass(v):
            stack.extend(getattr(v, f.name) for f in dataclasses.fields(v))
        elif isinstance(v, tuple):
            stack.extend(v)
        elif isinstance(v, Mapping):
            stack.extend(v.values())
    assert cls.from_dict(s.to_dict(), "round trip") == s


@pytest.mark.parametrize("name", SHIPPED)
def test_wrong_type_is_refused_naming_file_and_key(name: str, tmp_path: Path) -> None:
    cls = settings_class(name)
    doc = load_settings(CONFIG / name)
    path, _ = next((p, f) for p, f in leaves(cls.TABLE) if f.kind in NUMERIC and get(doc, p) is not None)
    refused(cls, write(tmp_path, name, put(doc, path, "not-a-number")), ".".join(path), "not-a-number")


@pytest.mark.parametrize("name", SHIPPED)
def test_out_of_range_is_refused_naming_file_and_key(name: str, tmp_path: Path) -> None:
    cls = settings_class(name)
    doc = load_settings(CONFIG / name)
    found = next((p, f) for p, f in leaves(cls.TABLE)
                 if f.kind in NUMERIC and (f.lo is not None or f.hi is not None) and get(doc, p) is not None)
    path, f = found
    bad = (f.lo if f.lo_open else f.lo - 1) if f.lo is not None else (f.hi if f.hi_open else f.hi + 1)
    bad = int(bad) if f.kind == "int" else float(bad)
    msg = refused(cls, write(tmp_path, name, put(doc, path, bad)), ".".join(path))
    assert "out of bounds" in msg


@pytest.mark.parametrize("name", SHIPPED)
def test_unknown_keys_are_refused_naming_file_and_key(name: str, tmp_path: Path) -> None:
    cls = settings_class(name)
    doc = load_settings(CONFIG / name)
    refused(cls, write(tmp_path, name, {**doc, "bogus_key": 1}), "bogus_key")
    nested = next((p for p in sections(cls.TABLE) if isinstance(get(doc, p), dict)), None)
    if nested is not None:
        inner = {**get(doc, nested), "bogus_nested": 1}
        refused(cls, write(tmp_path, name, put(doc, nested, inner)), ".".join(nested), "bogus_nested")


OVERLAYS = sorted(n for n in SHIPPED if "extends" in (load_yaml(CONFIG / n) or {}))


def test_shipped_overlays_exist() -> None:
    assert {"probe_small.yaml", "evaluate_small.yaml", "corpus_small.yaml"} <= set(OVERLAYS)


@pytest.mark.parametrize("name", OVERLAYS)
def test_overlay_is_its_base_with_its_keys_applied(name: str) -> None:
    cls = settings_class(name)
    raw = dict(load_yaml(CONFIG / name))
    base = cls.load(CONFIG / raw.pop("extends"))
    overlay = cls.load(CONFIG / name)
    assert overlay == cls.from_dict(deep_merge(base.to_dict(), raw), "base + overlay")
    assert overlay != base
    # keys the overlay does not set keep the base's values
    for key in set(cls.TABLE) - set(raw):
        assert getattr(overlay, key) == getattr(base, key), key


def test_an_overlay_may_extend_any_settings_file(tmp_path: Path) -> None:
    (tmp_path / "model_base.yaml").write_text((CONFIG / "model_small.yaml").read_text())
    (tmp_path / "model_mine.yaml").write_text("extends: model_base.yaml\nd_e: 64\n")
    cls = settings_class("model_small.yaml")
    mine = cls.load(tmp_path / "model_mine.yaml")
    assert mine.d_e == 64 and mine == cls.load(CONFIG / "model_small.yaml").replace(d_e=64)
    (tmp_path / "model_bad.yaml").write_text("extends: model_base.yaml\nd_e: 0\n")
    refused(cls, tmp_path / "model_bad.yaml", "d_e")
