"""``biview-touch export``: OpenVINO IR and ONNX round trips, the sidecar, the check, refusals
(tiny config, real torch, real OpenVINO; the ONNX file is read back through OpenVINO's ONNX reader)."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from biview_touch_ros import cli
from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.vocab import PHASE_CLASSES
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.checkpoint import CheckpointError, save_checkpoint
from biview_touch_ros.serving.export_format import MODEL_FILES, REFERENCE_FILE, SIDECAR, ExportError, load_export
from biview_touch_ros.serving.frozen import OUTPUT_NAMES
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.serving.reference import compute_reference
from biview_touch_ros.serving.runtime_settings import RuntimeSettings
from biview_touch_ros.serving.runtimes import RuntimeCheckError

pytestmark = pytest.mark.skipif(importlib.util.find_spec("openvino") is None,
                                reason="openvino is not importable in this venv")
FORMATS = ["openvino", "onnx"]
SETTINGS = RuntimeSettings.load()


def _windows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, 60, 290), dtype=np.float32), rng.random((n, 60, 290), dtype=np.float32)


def _run_cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(list(argv))
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, layout: HandLayout) -> Path:
    torch.manual_seed(7)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.3), torch.full((layout.num_taxels,), 0.4))
    heads = ReadoutHeads(cfg, cfg.num_patches, layout.num_regions)
    heads.set_temperatures({"phase": 1.5})
    heads.set_force_normalization(2.0, 3.0)
    from biview_touch_ros.serving.frozen import FrozenBiView

    left, right = _windows(1, seed=8)
    ref = compute_reference(FrozenBiView(model, heads), left[0], right[0], "export test window")
    return save_checkpoint(tmp_path_factory.mktemp("exp_ckpt") / "tiny.pt", model, layout, heads,
                           provenance={"command": "test"}, reference=ref)


@pytest.fixture(scope="module")
def exported(ckpt: Path, tmp_path_factory) -> dict[str, tuple[Path, int, str]]:
    """One export per format through the CLI: directory, exit code, stdout."""
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for fmt in FORMATS:
        rc, stdout, stderr = _run_cli("export", str(ckpt), "--format", fmt, "--out", str(root / fmt))
        out[fmt] = (root / fmt, rc, stdout + stderr)
    return out


@pytest.fixture(scope="module")
def eager(ckpt: Path) -> Predictor:
    return Predictor.from_checkpoint(ckpt)


@pytest.mark.parametrize("fmt", FORMATS)
def test_export_writes_model_sidecar_reference_and_passes_its_check(fmt: str, exported, ckpt: Path,
                                                                     layout: HandLayout) -> None:
    d, rc, text = exported[fmt]
    assert rc == 0, text
    assert (d / MODEL_FILES[fmt]).is_file() and (d / REFERENCE_FILE).is_file() and (d / SIDECAR).is_file()
    if fmt == "openvino":
        assert (d / "model.bin").is_file()
    for name in OUTPUT_NAMES:
        assert f"  {name}" in text and "max abs diff" in text
    side = json.loads((d / SIDECAR).read_text())
    assert side["format"] == "biview_touch_export" and side["format_version"] == 2 and side["model_format"] == fmt
    assert side["layout"]["fingerprint"] == layout.fingerprint()
    assert (side["window"], side["num_taxels"], side["frame_rate_hz"]) == (60, 290, 60.0)
    assert [i["name"] for i in side["inputs"]] == ["left", "right"]
    assert side["inputs"][0]["shape"] == ["batch", 60, 290]
    assert [o["name"] for o in side["outputs"]] == list(OUTPUT_NAMES)
    assert side["outputs"][2]["shape"] == ["batch", 2, 4] and side["outputs"][3]["kind"] == "regression"
    assert side["phase_classes"] == list(PHASE_CLASSES) and side["horizons_ms"] == [100, 250, 500, 1000]
    import hashlib
    assert side["checkpoint"]["sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert side["dtype"] == "float32" and side["model_id"].endswith("tiny.pt")
    assert side["check"]["passed"] and side["check"]["batch_sizes"] == [1, 3]
    assert max(side["check"]["max_abs_diff"].values()) <= 1e-4


@pytest.mark.parametrize("fmt", FORMATS)
def test_predictor_from_the_exported_directory_equals_the_checkpoint(fmt: str, exported, eager: Predictor) -> None:
    d = exported[fmt][0]
    pred = Predictor.from_export(d, dtype="float32")
    assert pred.runtime_name == "openvino" and pred.model is None and pred.runtime_check.passed
    assert (pred.window, pred.num_taxels, pred.horizons_ms, pred.frame_rate_hz) == (
        eager.window, eager.num_taxels, eager.horizons_ms, eager.frame_rate_hz)
    assert "export" in pred.model_id
    tol = SETTINGS.tolerance("openvino", "float32")
    left, right = _windows(3, seed=4)
    a, b = pred.predict_batch(left, right), eager.predict_batch(left, right)
    for field in ("phase_probs", "contact_prob", "transition_probs", "wrist_motion_probs"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), atol=tol.probability)
    np.testing.assert_allclose(a.force, b.force, atol=tol.force_n)
    # from_checkpoint accepts the directory too (default dtype float32, runtime auto -> openvino)
    via = Predictor.from_checkpoint(d, runtime="auto")
    np.testing.assert_allclose(via.predict(left[0], right[0]).values(), pred.predict(left[0], right[0]).values(),
                               atol=1e-6)
    with pytest.raises(ExportError, match="runs on the 'openvino' runtime"):
        Predictor.from_export(d, runtime="torch")


def test_a_tampered_sidecar_fingerprint_or_layout_is_refused(exported, tmp_path: Path) -> None:
    src = exported["openvino"][0]
    d = tmp_path / "tampered"
    shutil.copytree(src, d)
    side = json.loads((d / SIDECAR).read_text())
    side["layout"]["fingerprint"] = "0123456789abcdef"
    (d / SIDECAR).write_text(json.dumps(side))
    with pytest.raises(CheckpointError, match=r"fingerprint 0123456789abcdef .* does not match the layout in use"):
        Predictor.from_export(d)
    doc = yaml.safe_load(config_path("hand_layout.yaml").read_text())
    doc["coordinates"][0] = [0.5, 0.5]
    with pytest.raises(CheckpointError, match="fingerprint .* does not match"):
        Predictor.from_export(src, layout=HandLayout.from_dict(doc, source="moved.yaml"))


def test_bad_export_directories_are_clear_errors(exported, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="export directory not found"):
        load_export(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match=f"not an export directory: no {SIDECAR}"):
        load_export(tmp_path / "empty")
    d = tmp_path / "broken"
    shutil.copytree(exported["openvino"][0], d)
    (d / SIDECAR).write_text("{not json")
    with pytest.raises(ExportError, match="not valid JSON"):
        load_export(d)
    (d / SIDECAR).write_text(json.dumps({"format": "something_else"}))
    with pytest.raises(ExportError, match="not a BiView-Touch export"):
        load_export(d)
    side = json.loads((exported["openvino"][0] / SIDECAR).read_text())
    (d / SIDECAR).write_text(json.dumps(side))
    (d / "model.xml").unlink()
    with pytest.raises(ExportError, match="model file model.xml is missing"):
        load_export(d)
    shutil.copy(exported["openvino"][0] / "model.xml", d / "model.xml")
    with np.load(d / REFERENCE_FILE) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["output_phase"] = arrays["output_phase"] + 0.5  # reference outputs that the model does not reproduce
    np.savez(d / REFERENCE_FILE, **arrays)
    with pytest.raises(ExportError, match=rf"{REFERENCE_FILE}: sha256: expected .* found .*files\.{REFERENCE_FILE}"):
        Predictor.from_export(d, dtype="float32")
    from biview_touch_ros.serving.verify import file_record

    side["files"][REFERENCE_FILE] = file_record(d / REFERENCE_FILE)  # its record rewritten too: the check catches it
    (d / SIDECAR).write_text(json.dumps(side))
    with pytest.raises(RuntimeCheckError, match="output 'phase' differs"):
        Predictor.from_export(d, dtype="float32")


def test_export_beyond_tolerance_exits_2_and_says_why(ckpt: Path, exported, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from biview_touch_ros.serving import export

    def written(frozen, out: Path) -> Path:  # the fixture's conversion of the same checkpoint (saves a conversion)
        for name in ("model.xml", "model.bin"):
            shutil.copy(exported["openvino"][0] / name, out / name)
        return out / "model.xml"

    monkeypatch.setattr(export, "_write_openvino", written)
    doc = yaml.safe_load(config_path("runtimes.yaml").read_text())
    doc["tolerances"]["openvino"]["float32"] = {"probability": 1e-30, "force_n": 1e-30}
    strict = tmp_path / "strict.yaml"
    strict.write_text(yaml.safe_dump(doc))
    rc, out, err = _run_cli("export", str(ckpt), "--format", "openvino", "--out", str(tmp_path / "x"),
                            "--runtimes-config", str(strict))
    assert rc == 2
    assert "BEYOND TOLERANCE" in out and "does not reproduce the reference outputs" in err
    assert "tolerances.openvino.float32" in err
    rc, _, err = _run_cli("export", str(tmp_path / "nope.pt"), "--format", "onnx", "--out", str(tmp_path / "y"))
    assert rc == 2 and "checkpoint not found" in err
