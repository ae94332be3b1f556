"""The layering contract (``import_contract.py``): floors import only downward, no import cycles, the ML core
imports no ROS, the package root holds only entry points, no function over 100 lines.

The checker is shown to fail: a synthetic package with a lazy upward import, a cross-floor import and a cycle is
reported line by line, as is the real package with one upward import added.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import import_contract as ic
import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "biview_touch_ros"


@pytest.fixture(scope="module")
def graph() -> ic.Graph:
    return ic.read_graph(PACKAGE)


def test_every_floor_is_in_the_contract(graph: ic.Graph) -> None:
    floors = {graph.floor(m) for m in graph.files}
    known = set().union(*ic.LAYERS)
    assert floors <= known, f"floors not in the contract: {sorted(floors - known)}"
    # every floor of the contract exists (a renamed floor must be renamed in the contract too)
    assert known <= floors, f"contract names floors that do not exist: {sorted(known - floors)}"


def test_no_upward_or_cross_floor_import(graph: ic.Graph) -> None:
    bad = ic.layer_violations(graph)
    assert not bad, "imports against the floor order:\n" + "\n".join(bad)


def test_no_import_cycle(graph: ic.Graph) -> None:
    found = ic.cycles(graph)
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_ml_core_imports_no_ros(graph: ic.Graph) -> None:
    bad = ic.ros_in_core(graph)
    assert not bad, "\n".join(bad)


def test_root_holds_only_entry_points() -> None:
    assert ic.root_files(PACKAGE) == [], "modules in the package root: move them to their floor"


def test_no_function_over_100_lines(graph: ic.Graph) -> None:
    bad = ic.long_functions(graph)
    assert not bad, "functions over 100 lines:\n" + "\n".join(bad)


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return root


def test_checker_reports_upward_cross_floor_cycle_and_ros(tmp_path: Path) -> None:
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "",
        "cli.py": "from pkg.commands import run\n",
        "stray.py": "",
        "commands/__init__.py": "",
        "commands/run.py": "import pkg.train.fit\nimport rclpy\n",
        "core/__init__.py": "",
        "core/a.py": "def f():\n    from pkg.serving import b  # lazy upward import\n    return b\n",
        "core/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.serving import b\n",
        "serving/__init__.py": "",
        "serving/b.py": "from pkg.core import c\nfrom pkg.serving import d\n",
        "serving/d.py": "from . import b\nimport rclpy.node\n",
        "train/__init__.py": "",
        "train/fit.py": "from pkg.ros import node\n" + "def long():\n" + "    x = 1\n" * 120,
        "ros/__init__.py": "",
        "ros/node.py": "import rclpy\n",
    })
    g = ic.read_graph(pkg)
    layers = (frozenset({"entry"}), frozenset({"commands"}), frozenset({"train", "ros"}),
              frozenset({"serving"}), frozenset({"core"}))
    assert ic.layer_violations(g, layers) == [
        "pkg.core.a imports pkg.serving.b: upward (core may not import serving)",
        "pkg.train.fit imports pkg.ros.node: across independent floors (train and ros)",
    ]  # core/c.py's TYPE_CHECKING import is not an edge
    assert ic.cycles(g) == [["pkg.serving.b", "pkg.serving.d"]]
    assert ic.ros_in_core(g) == ["pkg.serving.d imports rclpy (ROS) outside ['commands', 'entry', 'ros']"]
    assert ic.root_files(pkg) == ["stray.py"]
    assert ic.long_functions(g) == [f"121 lines: pkg{Path('/').as_posix()}train/fit.py:2 long"]


def test_checker_fails_on_an_upward_import_added_to_the_package(tmp_path: Path) -> None:
    copy = tmp_path / PACKAGE.name
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / "core" / "layout.py"
    target.write_text(target.read_text() + "\n\ndef _added():\n    from biview_touch_ros.stream import pipeline\n"
                      "    return pipeline\n")
    found = ic.layer_violations(ic.read_graph(copy))
    assert "biview_touch_ros.core.layout imports biview_touch_ros.stream.pipeline: upward (core may not import " \
           "stream)" in found
