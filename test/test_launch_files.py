"""``launch/*.launch.py``: what they name exists; with ``launch`` / ``launch_ros`` installed, they build.

``ros2 launch`` is not part of this install (ROS 2 from PyPI wheels): the files are read with
``ast`` and checked against the package itself -- every ``Node(executable=...)`` is a console
script of ``setup.py`` whose target imports and has ``main``; parameter files exist and hold a
section for the node's name; inline parameters are declared parameters of that node; remapped
topics are the real inference node's inputs (its subscriptions, read from a configured node);
``view_node`` arguments are options of ``biview-touch view``; every ``LaunchConfiguration`` is
declared; ``setup.py`` installs the files to ``share/``. Where ``launch_ros`` is installed, each
file's ``generate_launch_description()`` runs against the real API.
"""

from __future__ import annotations

import argparse
import ast
import glob
import importlib
import importlib.util
from pathlib import Path
from typing import Any

import pytest
import yaml
from test_foxglove_layout import published_by_the_node

from biview_touch_ros.ros.params import GLOVE_SIM_NODE, INFERENCE_NODE, node_specs

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILES = sorted((REPO / "launch").glob("*.launch.py"))
SPECS = {INFERENCE_NODE: {s.name for s in node_specs(INFERENCE_NODE)},
         GLOVE_SIM_NODE: {s.name for s in node_specs(GLOVE_SIM_NODE)}}


def _literal(node: ast.AST, consts: dict[str, Any]) -> Any:
    """A constant, a module-level name bound to one, or a list/tuple/dict of those; else the AST node itself."""
    if isinstance(node, ast.Constant):
        return node.value
    if isinstance(node, ast.Name) and node.id in consts:
        return consts[node.id]
    if isinstance(node, (ast.List, ast.Tuple)):
        return [_literal(e, consts) for e in node.elts]
    if isinstance(node, ast.Dict):
        return {_literal(k, consts): _literal(v, consts) for k, v in zip(node.keys, node.values, strict=True)}
    return node


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == name]


def _parse(path: Path) -> tuple[ast.Module, dict[str, Any]]:
    tree = ast.parse(path.read_text(), str(path))
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
              for t in n.targets if isinstance(t, ast.Name)}
    return tree, consts


def _console_scripts() -> dict[str, str]:
    tree, _ = _parse(REPO / "setup.py")
    setup = _calls(tree, "setup")[0]
    entry = _literal(next(k.value for k in setup.keywords if k.arg == "entry_points"), {})
    return dict(line.replace(" ", "").split("=", 1) for line in entry["console_scripts"])


def _share_file(call: Any) -> Path | None:
    """``PathJoinSubstitution([FindPackageShare(pkg), "config", "node.yaml"])`` -> the source tree's file."""
    if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "PathJoinSubstitution":
        parts = call.args[0].elts
        assert getattr(parts[0].func, "id", None) == "FindPackageShare"
        return REPO.joinpath(*[p.value for p in parts[1:]])
    return None


def _node_yaml_vars(tree: ast.Module) -> dict[str, Path]:
    """Local names bound to a share file inside ``generate_launch_description``."""
    out = {}
    for n in ast.walk(tree):
        if isinstance(n, ast.Assign) and len(n.targets) == 1 and isinstance(n.targets[0], ast.Name):
            path = _share_file(n.value)
            if path is not None:
                out[n.targets[0].id] = path
    return out


def _nodes(path: Path) -> list[dict[str, Any]]:
    tree, consts = _parse(path)
    files = _node_yaml_vars(tree)
    defaults = {_literal(c.args[0], {}): next(k.value for k in c.keywords if k.arg == "default_value")
                for c in _calls(tree, "DeclareLaunchArgument")}
    nodes = []
    for call in _calls(tree, "Node"):
        kw = {k.arg: k.value for k in call.keywords}
        params = []
        for p in (kw["parameters"].elts if "parameters" in kw else []):
            if isinstance(p, ast.Call) and getattr(p.func, "id", None) == "LaunchConfiguration":
                p = defaults[_literal(p.args[0], {})]  # a launch argument: its default
            if isinstance(p, ast.Name) and p.id in files:
                params.append(files[p.id])
            elif _share_file(p) is not None:
                params.append(_share_file(p))
            else:
                params.append(_literal(p, consts))
        nodes.append({"package": _literal(kw["package"], consts), "executable": _literal(kw["executable"], consts),
                      "name": _literal(kw["name"], consts), "parameters": params,
                      "remappings": _literal(kw["remappings"], consts) if "remappings" in kw else [],
                      "arguments": _literal(kw["arguments"], consts) if "arguments" in kw else []})
    return nodes


def test_there_are_the_two_launch_files_and_setup_installs_them() -> None:
    assert [p.name for p in LAUNCH_FILES] == ["demo.launch.py", "inference.launch.py"]
    text = (REPO / "setup.py").read_text()
    assert 'f"share/{package_name}/launch"' in text and 'glob("launch/*.launch.py")' in text
    assert sorted(glob.glob(str(REPO / "launch/*.launch.py"))) == [str(p) for p in LAUNCH_FILES]


@pytest.mark.parametrize("path", LAUNCH_FILES, ids=lambda p: p.name)
def test_executables_parameter_files_and_arguments_exist(path: Path) -> None:
    scripts = _console_scripts()
    tree, _ = _parse(path)
    declared = {_literal(c.args[0], {}) for c in _calls(tree, "DeclareLaunchArgument")}
    used = {_literal(c.args[0], {}) for c in _calls(tree, "LaunchConfiguration")}
    assert used <= declared, (used - declared, path.name)
    nodes = _nodes(path)
    assert nodes
    for node in nodes:
        assert node["package"] == "biview_touch_ros"
        target = scripts.get(node["executable"])
        assert target, (node["executable"], sorted(scripts))
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))
        for p in node["parameters"]:
            if isinstance(p, Path):
                doc = yaml.safe_load(p.read_text())
                assert "ros__parameters" in doc[node["name"]], (p, node["name"])
            else:
                assert isinstance(p, dict) and set(p) <= SPECS[node["name"]], (node["name"], p)
        if node["executable"] == "view_node":
            from biview_touch_ros.commands.view import add_arguments

            parser = argparse.ArgumentParser()
            add_arguments(parser)
            options = {o for a in parser._actions for o in a.option_strings}  # noqa: SLF001
            flags = [a for a in node["arguments"] if isinstance(a, str) and a.startswith("--")]
            assert flags and set(flags) <= options, (flags, options)


@pytest.mark.ros
@pytest.mark.parametrize("path", LAUNCH_FILES, ids=lambda p: p.name)
def test_remapped_topics_are_the_nodes_inputs(path: Path) -> None:
    inputs = published_by_the_node()["subscriptions"]
    for node in _nodes(path):
        for src, _ in node["remappings"]:
            assert node["executable"] == "inference_node"
            assert "/" + src.lstrip("/") in inputs, (src, sorted(inputs))
    if path.name == "inference.launch.py":
        assert {src for n in _nodes(path) for src, _ in n["remappings"]} == {t.lstrip("/") for t in inputs}


@pytest.mark.parametrize("path", LAUNCH_FILES, ids=lambda p: p.name)
def test_launch_files_build_with_the_real_launch_api(path: Path) -> None:
    found = [importlib.util.find_spec(m) for m in ("launch", "launch_ros")]
    if any(f is None or f.origin is None for f in found):  # None origin: a namespace package (./launch/ here)
        pytest.skip("the ROS 2 'launch' / 'launch_ros' packages are not installed here (ROS from PyPI wheels); "
                    "the files are checked by parsing them instead")
    from launch import LaunchDescription  # noqa: I001 - the ROS package, not ./launch/
    from launch_ros.actions import Node

    spec = importlib.util.spec_from_file_location(path.stem.replace(".", "_"), path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    desc = mod.generate_launch_description()
    assert isinstance(desc, LaunchDescription)
    assert len([e for e in desc.entities if isinstance(e, Node)]) == len(_nodes(path))
