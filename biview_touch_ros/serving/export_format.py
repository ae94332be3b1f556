"""The export directory format (written by ``biview-touch export``) and its reader.

A directory holds:

- the frozen module (:class:`~biview_touch_ros.serving.frozen.FrozenBiView`) as OpenVINO IR
  (``model.xml`` + ``model.bin``, fp32 weights) or ONNX (``model.onnx``): inputs ``left``, ``right``
  (batch, T, C) float32 raw readings; outputs :data:`~biview_touch_ros.serving.frozen.OUTPUT_NAMES`;
  dynamic batch axis.
- :data:`REFERENCE_FILE`: the checkpoint's reference window and its eager fp32 outputs
  (:mod:`biview_touch_ros.serving.reference`).
- :data:`SIDECAR` (JSON): format version, layout (name, fingerprint, taxels, regions), window T,
  taxels C, frame rate, input / output names and shapes, model id, checkpoint sha256, weights
  fingerprint, horizons, phase / wrist class names, dtype, the model config, and the export check.

:func:`load_export` validates such a directory (a layout fingerprint is refused like a checkpoint's);
:meth:`ExportedModel.prepare` compiles it on the openvino runtime, checked against its reference
outputs. No ROS.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.config import ConfigError, ModelConfig
from biview_touch_ros.serving.checkpoint import CheckpointError, check_layout
from biview_touch_ros.serving.frozen import INPUT_NAMES, OUTPUT_NAMES
from biview_touch_ros.serving.reference import REFERENCE_VERSION, Reference, reference_from_blob
from biview_touch_ros.serving.runtime_settings import RuntimeSettings
from biview_touch_ros.serving.runtimes import (
    CandidateResult,
    OpenVINORuntime,
    RuntimeCheckError,
    Selection,
    check_runtime,
    load_runtime_settings,
    resolve_runtime_dtype,
)

__all__ = ["EXPORT_FORMAT", "EXPORT_VERSION", "FORMATS", "MODEL_FILES", "REFERENCE_FILE", "SIDECAR", "ExportError",
           "ExportedModel", "load_export"]

EXPORT_FORMAT = "biview_touch_export"
EXPORT_VERSION = 1
SIDECAR = "biview_export.json"
REFERENCE_FILE = "reference.npz"
FORMATS: tuple[str, ...] = ("openvino", "onnx")
MODEL_FILES = {"openvino": "model.xml", "onnx": "model.onnx"}
#: keys every sidecar has
SIDECAR_KEYS = ("model_format", "model_file", "layout", "model_config", "model_id", "frame_rate_hz", "window",
                "num_taxels", "inputs", "outputs", "reference")


class ExportError(CheckpointError):
    """An export directory (or its sidecar) is missing, malformed or for another layout."""


@dataclass
class ExportedModel:
    """A validated export directory (see :func:`load_export`)."""

    path: Path
    sidecar: dict[str, Any]
    model_file: Path
    config: ModelConfig
    reference: Reference

    @property
    def model_id(self) -> str:
        """The checkpoint's model id plus ``(export <format>)``."""
        return f"{self.sidecar['model_id']} (export {self.sidecar['model_format']})"

    @property
    def frame_rate_hz(self) -> float:
        """The checkpoint's training frame rate (Hz)."""
        return float(self.sidecar["frame_rate_hz"])

    def prepare(self, dtype: Any = "auto", runtime: str = "openvino", threads: int | None = None,
                settings: RuntimeSettings | str | os.PathLike | None = None) -> Selection:
        """Compile the exported model on the openvino runtime and check it against the reference outputs.

        Raises:
            ExportError: a runtime other than ``openvino`` / ``auto``; RuntimeCheckError: the check fails.
        """
        if runtime not in ("openvino", "auto"):
            raise ExportError(f"{self.path}: an exported model runs on the 'openvino' runtime (or 'auto'), "
                              f"not {runtime!r}; load the checkpoint for the torch runtimes")
        s = load_runtime_settings(settings)
        d = resolve_runtime_dtype("openvino", dtype)
        threads = int(threads) if threads and threads > 0 else int(torch.get_num_threads())
        rt = OpenVINORuntime.from_file(self.model_file, d, threads)
        check = check_runtime(rt, self.reference, s)
        res = CandidateResult("openvino", d, rt.prepare_seconds, check=check, chosen=True)
        if not check.passed:
            raise RuntimeCheckError(f"{self.path}: " + "; ".join(check.failures()))
        return Selection(runtime, rt, check, [res])


def _fail(path: Path, what: str) -> ExportError:
    return ExportError(f"{path}: {what}")


def load_export(path: str | os.PathLike, layout: HandLayout | None = None) -> ExportedModel:
    """Read and validate an export directory against ``layout`` (default: the shipped one).

    Raises:
        ExportError: no such directory / sidecar, a malformed sidecar, a missing model or reference
            file, a layout whose fingerprint differs (the checkpoint's refusal message).
    """
    root = Path(path)
    doc = read_sidecar(root)
    model_file = root / str(doc["model_file"])
    if not model_file.is_file():
        raise _fail(root, f"model file {doc['model_file']} is missing")
    lay = layout or HandLayout.default()
    cfg = _check_model(doc, root / SIDECAR, lay)
    reference = _read_reference(root, doc["reference"], cfg, lay)
    return ExportedModel(root, doc, model_file, cfg, reference)


def read_sidecar(root: Path) -> dict[str, Any]:
    """The sidecar of export directory ``root``: present, JSON, this format and version, every key there.

    Raises:
        ExportError: what is wrong with the directory or its sidecar.
    """
    side = root / SIDECAR
    if not root.is_dir():
        raise ExportError(f"export directory not found: {root}")
    if not side.is_file():
        raise _fail(root, f"not an export directory: no {SIDECAR} (write one with `biview-touch export CKPT "
                    "--format openvino|onnx --out DIR`)")
    try:
        doc = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _fail(side, f"not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != EXPORT_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise _fail(side, f"not a BiView-Touch export (format {got!r}, expected {EXPORT_FORMAT!r})")
    if doc.get("format_version") != EXPORT_VERSION:
        raise _fail(side, f"format_version {doc.get('format_version')!r}, this package reads {EXPORT_VERSION}")
    for key in SIDECAR_KEYS:
        if key not in doc:
            raise _fail(side, f"lacks '{key}'")
    if doc["model_format"] not in FORMATS:
        raise _fail(side, f"model_format {doc['model_format']!r}, expected one of {list(FORMATS)}")
    return doc


def _check_model(doc: dict[str, Any], side: Path, lay: HandLayout) -> ModelConfig:
    """The sidecar's model config, after checking its layout, window, taxels and input / output names."""
    if not isinstance(doc["layout"], dict):
        raise _fail(side, f"layout: expected a mapping, got {doc['layout']!r}")
    try:
        check_layout(SimpleNamespace(layout=doc["layout"], path=side), lay)  # type: ignore[arg-type]
    except CheckpointError as exc:
        raise ExportError(str(exc)) from None
    try:
        cfg = ModelConfig.from_dict(doc["model_config"])
    except ConfigError as exc:
        raise _fail(side, f"invalid model_config: {exc}") from None
    if doc["window"] != cfg.window or doc["num_taxels"] != lay.num_taxels:
        raise _fail(side, f"window {doc['window']!r} / num_taxels {doc['num_taxels']!r} do not match the model "
                    f"config (T={cfg.window}) and layout (C={lay.num_taxels})")
    names_in = [i.get("name") for i in doc["inputs"]] if isinstance(doc["inputs"], list) else None
    names_out = [o.get("name") for o in doc["outputs"]] if isinstance(doc["outputs"], list) else None
    if names_in != list(INPUT_NAMES) or names_out != list(OUTPUT_NAMES):
        raise _fail(side, f"inputs {names_in} / outputs {names_out}, expected {list(INPUT_NAMES)} / "
                    f"{list(OUTPUT_NAMES)}")
    return cfg


def _read_reference(root: Path, ref_info: Any, cfg: ModelConfig, lay: HandLayout) -> Reference:
    """The reference window and outputs stored next to the model (the sidecar's ``reference`` entry)."""
    ref_path = root / str(ref_info.get("file", REFERENCE_FILE) if isinstance(ref_info, dict) else REFERENCE_FILE)
    if not ref_path.is_file():
        raise _fail(root, f"reference file {ref_path.name} is missing")
    try:
        with np.load(ref_path, allow_pickle=False) as z:
            blob = {"version": REFERENCE_VERSION, "left": torch.from_numpy(z["left"]),
                    "right": torch.from_numpy(z["right"]),
                    "outputs": {n: torch.from_numpy(z[f"output_{n}"]) for n in OUTPUT_NAMES},
                    "source": str(ref_info.get("source", "")) if isinstance(ref_info, dict) else ""}
        return reference_from_blob(blob, cfg.window, lay.num_taxels, len(cfg.heads.horizons_ms))
    except (ValueError, KeyError, OSError) as exc:
        raise _fail(ref_path, f"invalid reference: {exc}") from None
