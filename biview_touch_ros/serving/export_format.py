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
  fingerprint, horizons, phase / wrist class names, dtype, the model config, the export check, and
  ``files``: relative path -> ``{"sha256", "bytes"}`` of every file it references (the model file,
  an IR's ``.bin``, the reference).

The facts (:data:`FACT_FIELDS`: model id, checkpoint sha256, weights hash, frame rate, horizons,
window, taxels, layout fingerprint, class names, sha256 of the model config) are also embedded in
the model file (OpenVINO IR ``rt_info`` :data:`FACTS_RT_INFO`; ONNX ``metadata_props``
:data:`FACTS_ONNX_KEY`) and in the reference (array ``facts``), as JSON.

:func:`load_export` verifies such a directory before anything is served: every referenced file lies
inside the directory (symlinks resolved) and matches its recorded sha256 and size; the sidecar's
facts equal the ones the model file and the reference carry; the class names are this package's;
a layout fingerprint is refused like a checkpoint's. Each refusal is an :class:`ExportError` naming
the file, the field, and expected vs found. :meth:`ExportedModel.prepare` compiles it on the
openvino runtime, checked against its reference outputs. The hashes detect corruption, mixed or
edited files, not a forger who rewrites every record consistently. No ROS.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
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
    read_ov_model,
    resolve_runtime_dtype,
)
from biview_touch_ros.serving.verify import inside, record_problem

__all__ = ["EXPORT_FORMAT", "EXPORT_VERSION", "FACTS_ONNX_KEY", "FACTS_RT_INFO", "FACT_FIELDS", "FORMATS",
           "MODEL_FILES", "REFERENCE_FILE", "SIDECAR", "ExportError", "ExportedModel", "load_export",
           "sidecar_facts"]

EXPORT_FORMAT = "biview_touch_export"
#: 2: content hashes of every referenced file (``files``), facts embedded in the model and the reference
EXPORT_VERSION = 2
SIDECAR = "biview_export.json"
REFERENCE_FILE = "reference.npz"
FORMATS: tuple[str, ...] = ("openvino", "onnx")
MODEL_FILES = {"openvino": "model.xml", "onnx": "model.onnx"}
#: keys every sidecar has
SIDECAR_KEYS = ("model_format", "model_file", "layout", "model_config", "model_id", "frame_rate_hz", "window",
                "num_taxels", "inputs", "outputs", "reference", "files", "checkpoint", "weights_sha256",
                "horizons_ms", "phase_classes", "wrist_classes")
#: the facts a sidecar states that the model file and the reference carry too (sidecar key paths)
FACT_FIELDS = ("model_id", "checkpoint.sha256", "weights_sha256", "frame_rate_hz", "horizons_ms", "window",
               "num_taxels", "layout.fingerprint", "phase_classes", "wrist_classes", "model_config")
#: where an OpenVINO IR carries the facts (rt_info path); an ONNX file: metadata_props key
FACTS_RT_INFO = ["biview_touch", "facts"]
FACTS_ONNX_KEY = "biview_touch.facts"
#: the reference npz's array of the facts (a JSON string)
FACTS_ARRAY = "facts"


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
    """Read and verify an export directory against ``layout`` (default: the shipped one).

    Raises:
        ExportError: no such directory / sidecar, a malformed sidecar, a referenced file missing,
            outside the directory or unlike its recorded hash, a sidecar fact unlike what the model
            file or the reference carries, a layout whose fingerprint differs (the checkpoint's
            refusal message).
    """
    root = Path(path)
    doc = read_sidecar(root)
    side = root / SIDECAR
    model_file = _contained(root, doc["model_file"], "model_file", side)
    if not model_file.is_file():
        raise _fail(root, f"model file {doc['model_file']} is missing")
    ref_info = doc["reference"]
    ref_rel = ref_info.get("file", REFERENCE_FILE) if isinstance(ref_info, dict) else REFERENCE_FILE
    ref_path = _contained(root, ref_rel, "reference.file", side)
    if not ref_path.is_file():
        raise _fail(root, f"reference file {ref_rel} is missing")
    _check_files(root, doc, side, [str(doc["model_file"]), str(ref_rel)])
    lay = layout or HandLayout.default()
    cfg = _check_model(doc, side, lay)
    facts = sidecar_facts(doc)
    _check_facts(side, facts, _model_facts(model_file, doc["model_format"]), f"{doc['model_file']} "
                 f"({'rt_info ' + '/'.join(FACTS_RT_INFO) if doc['model_format'] == 'openvino' else 'metadata_props'})")
    _check_facts(side, facts, _reference_facts(ref_path), f"{ref_rel} (array '{FACTS_ARRAY}')")
    for field, ours in (("phase_classes", PHASE_CLASSES), ("wrist_classes", WRIST_CLASSES)):
        if doc[field] != list(ours):
            raise _fail(side, f"{field}: expected this package's {list(ours)}, found {doc[field]!r}")
    reference = _read_reference(ref_path, ref_info, cfg, lay)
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
        raise _fail(side, f"format_version {doc.get('format_version')!r}, this package reads {EXPORT_VERSION} "
                    "(version 2 records content hashes of its files); re-export it with `biview-touch export`")
    if "files" not in doc:
        raise _fail(side, "records no content hashes ('files'); re-export it with `biview-touch export`")
    for key in SIDECAR_KEYS:
        if key not in doc:
            raise _fail(side, f"lacks '{key}'")
    if doc["model_format"] not in FORMATS:
        raise _fail(side, f"model_format {doc['model_format']!r}, expected one of {list(FORMATS)}")
    return doc


def sidecar_facts(doc: dict[str, Any]) -> dict[str, Any]:
    """The :data:`FACT_FIELDS` of a sidecar (``model_config``: the sha256 of its canonical JSON)."""
    out: dict[str, Any] = {}
    for field in FACT_FIELDS:
        value: Any = doc
        for part in field.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        out[field] = value
    out["model_config"] = hashlib.sha256(json.dumps(doc.get("model_config"), sort_keys=True).encode()).hexdigest()
    return out


def _contained(root: Path, rel: Any, field: str, side: Path) -> Path:
    """``root / rel`` resolved, refused when it lies outside ``root``."""
    path = inside(root, rel) if isinstance(rel, str) else None
    if path is None:
        where = (root / str(rel)).resolve() if isinstance(rel, str) else None
        raise _fail(side, f"{field}: {rel!r} resolves to {where}, outside the export directory {root.resolve()}")
    return path


def _check_files(root: Path, doc: dict[str, Any], side: Path, referenced: list[str]) -> None:
    """Every referenced file (an IR's ``.bin`` too) recorded, inside ``root`` and matching its record."""
    files = doc["files"]
    if not isinstance(files, dict) or not files:
        raise _fail(side, "records no content hashes ('files'); re-export it with `biview-touch export`")
    if doc["model_format"] == "openvino":
        referenced.append(str(Path(doc["model_file"]).with_suffix(".bin")))
    for rel in referenced:
        if rel not in files:
            raise _fail(side, f"files: expected a record of {rel} (a file it references), found none")
    for rel, rec in files.items():
        path = _contained(root, rel, f"files.{rel}", side)
        problem = record_problem(path, rec)
        if problem:
            raise _fail(root / rel, f"{problem} (recorded in {SIDECAR} files.{rel})")


def _check_facts(side: Path, facts: dict[str, Any], carried: dict[str, Any] | None, source: str) -> None:
    """Each sidecar fact equal to what ``source`` carries."""
    if carried is None:
        raise _fail(side, f"{source} carries no facts to check the sidecar against (an export written before "
                    "they were embedded, or another file); re-export it with `biview-touch export`")
    for field in FACT_FIELDS:
        if carried.get(field) != facts[field]:
            raise _fail(side, f"{field}: expected {carried.get(field)!r} (what {source} records), found "
                        f"{facts[field]!r}")


def _parse_facts(text: Any) -> dict[str, Any] | None:
    try:
        facts = json.loads(str(text))
    except (TypeError, ValueError):
        return None
    return facts if isinstance(facts, dict) else None


def _model_facts(model_file: Path, fmt: str) -> dict[str, Any] | None:
    """The facts embedded in the model file (None: none)."""
    try:
        model = read_ov_model(model_file)
    except Exception as exc:  # noqa: BLE001 - whatever OpenVINO raises on a bad file, in words
        raise _fail(model_file, f"OpenVINO cannot read it: {type(exc).__name__}: "
                    f"{' / '.join(str(exc).strip().splitlines()[:3])}") from None
    keys = FACTS_RT_INFO if fmt == "openvino" else ["framework", FACTS_ONNX_KEY]
    return _parse_facts(model.get_rt_info(keys).astype(str)) if model.has_rt_info(keys) else None


def _reference_facts(ref_path: Path) -> dict[str, Any] | None:
    """The facts stored in the reference npz (None: none)."""
    try:
        with np.load(ref_path, allow_pickle=False) as z:
            return _parse_facts(z[FACTS_ARRAY].item()) if FACTS_ARRAY in z.files else None
    except (ValueError, OSError) as exc:
        raise _fail(ref_path, f"invalid reference: {exc}") from None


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


def _read_reference(ref_path: Path, ref_info: Any, cfg: ModelConfig, lay: HandLayout) -> Reference:
    """The reference window and outputs stored next to the model (the sidecar's ``reference`` entry)."""
    try:
        with np.load(ref_path, allow_pickle=False) as z:
            blob = {"version": REFERENCE_VERSION, "left": torch.from_numpy(z["left"]),
                    "right": torch.from_numpy(z["right"]),
                    "outputs": {n: torch.from_numpy(z[f"output_{n}"]) for n in OUTPUT_NAMES},
                    "source": str(ref_info.get("source", "")) if isinstance(ref_info, dict) else ""}
        return reference_from_blob(blob, cfg.window, lay.num_taxels, len(cfg.heads.horizons_ms))
    except (ValueError, KeyError, OSError) as exc:
        raise _fail(ref_path, f"invalid reference: {exc}") from None
