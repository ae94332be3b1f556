"""Package-level contracts: metadata agrees, shipped files resolve, the ML core imports no ROS, lint."""

from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from biview_touch_ros.cli import COMMANDS
from biview_touch_ros.core import resources

REPO = Path(__file__).resolve().parents[1]


def test_package_xml_and_license_agree() -> None:
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "biview_touch_ros"
    assert root.findtext("license") == "Apache-2.0"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root.findall("depend")}
    assert {"rclpy", "std_msgs", "sensor_msgs", "diagnostic_msgs", "visualization_msgs"} <= deps
    assert "python3-pytest" in {e.text for e in root.findall("test_depend")}
    assert "Apache License" in (REPO / "LICENSE").read_text()[:200]
    assert 'license="Apache-2.0"' in (REPO / "setup.py").read_text()
    assert (REPO / "resource" / "biview_touch_ros").exists()


def test_requirements_are_pinned_exactly() -> None:
    reqs = [ln.strip() for ln in (REPO / "requirements.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]
    assert "torch==2.13.0" in reqs
    for r in reqs:
        assert "==" in r, f"requirement not pinned exactly: {r}"


def test_shipped_files_resolve(tmp_path) -> None:
    assert resources.config_path("hand_layout.yaml").is_file()
    explicit = tmp_path / "x.yaml"
    explicit.write_text("a: 1")
    assert resources.config_path("hand_layout.yaml", explicit) == explicit
    with pytest.raises(FileNotFoundError, match="given explicitly"):
        resources.config_path("hand_layout.yaml", tmp_path / "missing.yaml")
    with pytest.raises(FileNotFoundError, match="searched"):
        resources.config_path("does_not_exist.yaml")


CORE_MODULES = [
    "biview_touch_ros.core.layout",
    "biview_touch_ros.model",
    "biview_touch_ros.serving.checkpoint",
    "biview_touch_ros.serving.inference",
    "biview_touch_ros.stream.sync",
    "biview_touch_ros.stream.window",
    "biview_touch_ros.stream.pipeline",
    "biview_touch_ros.train.replay",
    "biview_touch_ros.core.frame_faults",
    "biview_touch_ros.core.layout_builder",
    "biview_touch_ros.stream.settings",
    "biview_touch_ros.core.schema",
    "biview_touch_ros.train.pretrain",
    "biview_touch_ros.data.windows_config",
    "biview_touch_ros.data.label_alignment",
    "biview_touch_ros.data.cache_writer",
    "biview_touch_ros.data.cache_reader",
    "biview_touch_ros.data.labels",
]


def test_ml_core_imports_no_ros() -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {CORE_MODULES!r}:\n"
        "    importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py', 'sensor_msgs',"
        " 'std_msgs', 'builtin_interfaces', 'rosgraph_msgs'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_every_cli_command_imports_and_has_entry_points() -> None:
    import importlib

    for name, (module, help_) in COMMANDS.items():
        mod = importlib.import_module(module)
        assert callable(getattr(mod, "add_arguments", None)), name
        assert callable(getattr(mod, "main", None)), name
        assert help_


def test_cli_help_and_unknown_command() -> None:
    exe = shutil.which("biview-touch") or str(Path(sys.executable).parent / "biview-touch")
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, check=True).stdout
    for name in COMMANDS:
        assert name in out
    bad = subprocess.run([exe, "no-such-command"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown command 'no-such-command'" in bad.stderr


def test_settings_overlays_extend_a_base_through_the_one_loader(tmp_path):
    """``extends`` works for every settings file through resources.load_settings (deep merge, child wins)."""
    from biview_touch_ros.core.resources import load_settings
    from biview_touch_ros.core.schema import ConfigError
    from biview_touch_ros.train.probe import ProbeSettings

    (tmp_path / "base.yaml").write_text("a: 1\nnested: {x: 1, y: 2}\nlist: [1, 2]\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nnested: {y: 3}\nlist: [9]\n")
    assert load_settings(tmp_path / "child.yaml") == {"a": 1, "nested": {"x": 1, "y": 3}, "list": [9]}
    (tmp_path / "loop.yaml").write_text("extends: loop2.yaml\n")
    (tmp_path / "loop2.yaml").write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="'extends' cycle"):
        load_settings(tmp_path / "loop.yaml", ConfigError)
    (tmp_path / "orphan.yaml").write_text("extends: no_such_base.yaml\n")
    with pytest.raises(ConfigError, match="no_such_base.yaml"):
        load_settings(tmp_path / "orphan.yaml", ConfigError)
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_settings(tmp_path / "list.yaml", ConfigError)
    # a shipped overlay: probe_small.yaml extends probe.yaml
    small, full = ProbeSettings.load("config/probe_small.yaml"), ProbeSettings.load()
    assert small.budgets == (0.05, 0.25) and small.lr_grid == (1e-3, 3e-3)
    assert small.visibilities == full.visibilities and small.baselines == full.baselines
