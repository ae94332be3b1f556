"""``biview-touch export CKPT --format openvino|onnx --out DIR``: the frozen model as a deployable file.

Writes into ``DIR``:

- the frozen module (:class:`~biview_touch_ros.serving.frozen.FrozenBiView`: input normalisation, backbone,
  readout heads, calibrated temperatures, probabilities) as OpenVINO IR (``model.xml`` +
  ``model.bin``, fp32 weights) or ONNX (``model.onnx``, ``torch.onnx.export`` through
  ``torch.export``). Inputs ``left``, ``right`` (batch, T, C) float32 raw readings; outputs
  :data:`~biview_touch_ros.serving.frozen.OUTPUT_NAMES`; the batch axis is dynamic.
- ``reference.npz``: the checkpoint's reference window and its eager fp32 outputs
  (:mod:`biview_touch_ros.serving.reference`; derived from the input statistics when the checkpoint has none).
- ``biview_export.json`` (:data:`SIDECAR`): format version, layout (name, fingerprint, taxels,
  regions), window T, taxels C, frame rate, input / output names and shapes, model id, checkpoint
  sha256, weights fingerprint, horizons, phase / wrist class names, dtype, the model config, and the
  export check.

Then the check: the exported file, read back by OpenVINO (its ONNX reader for ``.onnx``), runs the
reference window at batch 1 and 3 in fp32; every output's max abs difference from the reference
outputs is printed and must stay within the ``openvino`` float32 tolerance of
``config/runtimes.yaml`` (exit 2 otherwise).

:func:`load_export` reads such a directory (layout fingerprint refused like a checkpoint's);
:meth:`biview_touch_ros.serving.inference.Predictor.from_export` serves it on the openvino runtime.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.model.heads import TASK_KINDS
from biview_touch_ros.serving.checkpoint import CheckpointError, check_layout
from biview_touch_ros.serving.frozen import INPUT_NAMES, OUTPUT_NAMES, FrozenBiView
from biview_touch_ros.serving.reference import REFERENCE_VERSION, Reference, reference_from_blob

__all__ = ["CHECK_BATCHES", "EXPORT_FORMAT", "EXPORT_VERSION", "FORMATS", "REFERENCE_FILE", "SIDECAR", "ExportError",
           "ExportResult", "ExportedModel", "export_model", "load_export"]

EXPORT_FORMAT = "biview_touch_export"
EXPORT_VERSION = 1
SIDECAR = "biview_export.json"
REFERENCE_FILE = "reference.npz"
FORMATS: tuple[str, ...] = ("openvino", "onnx")
MODEL_FILES = {"openvino": "model.xml", "onnx": "model.onnx"}
#: the export check runs the reference window repeated to these batch sizes (the batch axis is dynamic)
CHECK_BATCHES: tuple[int, ...] = (1, 3)
#: the exported weights' precision (runtimes may compute in bf16 from them)
STORED_DTYPE = "float32"
#: bytes read at a time when hashing a checkpoint file
HASH_CHUNK = 1 << 20
INPUT_UNITS = "raw glove readings in the layout's canonical taxel order"
OUTPUT_KINDS = {
    "phase": "probabilities over phase_classes (softmax), hand axis (left, right)",
    "contact": "contact probability (sigmoid) per hand",
    "transition": "probability of a phase change within each horizon (sigmoid) per hand",
    "force": "force per hand, newtons (regression)",
    "wrist": "probabilities over wrist_classes (softmax)",
}


class ExportError(CheckpointError):
    """An export directory (or its sidecar) is missing, malformed or for another layout."""


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------ writing
def _write_openvino(frozen: FrozenBiView, out: Path) -> Path:
    import openvino as ov

    from biview_touch_ros.serving.runtimes import convert_to_openvino

    path = out / MODEL_FILES["openvino"]
    ov.save_model(convert_to_openvino(frozen), str(path), compress_to_fp16=False)
    return path


def _write_onnx(frozen: FrozenBiView, out: Path) -> Path:
    from biview_touch_ros.serving.runtimes import TRACE_BATCH

    path = out / MODEL_FILES["onnx"]
    example = tuple(torch.zeros(TRACE_BATCH, frozen.window, frozen.num_taxels) for _ in INPUT_NAMES)
    batch = torch.export.Dim("batch", min=1)
    with torch.no_grad():
        torch.onnx.export(frozen.cpu().eval(), example, str(path), input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), dynamic_shapes={n: {0: batch} for n in INPUT_NAMES},
                          dynamo=True, external_data=False, verbose=False)
    return path


def _shape(dims: tuple[int, ...]) -> list[Any]:
    return ["batch", *dims]


def _sidecar(fmt: str, model_file: Path, ckpt: Any, frozen: FrozenBiView, reference: Reference,
             weights: str) -> dict[str, Any]:
    import openvino as ov

    cfg = frozen.cfg
    shapes = frozen.output_shapes()
    return {
        "format": EXPORT_FORMAT,
        "format_version": EXPORT_VERSION,
        "model_format": fmt,
        "model_file": model_file.name,
        "dtype": STORED_DTYPE,
        "model_id": ckpt.model_id,
        "layout": dict(ckpt.layout),
        "window": frozen.window,
        "num_taxels": frozen.num_taxels,
        "frame_rate_hz": ckpt.frame_rate_hz,
        "horizons_ms": list(frozen.horizons_ms),
        "phase_classes": list(PHASE_CLASSES),
        "wrist_classes": list(WRIST_CLASSES),
        "inputs": [{"name": n, "shape": _shape((frozen.window, frozen.num_taxels)), "dtype": "float32",
                    "units": INPUT_UNITS} for n in INPUT_NAMES],
        "outputs": [{"name": n, "shape": _shape(shapes[n]), "dtype": "float32", "kind": TASK_KINDS[n],
                     "meaning": OUTPUT_KINDS[n]} for n in OUTPUT_NAMES],
        "checkpoint": {"file": ckpt.path.name, "sha256": file_sha256(ckpt.path)},
        "weights_sha256": weights,
        "reference": {"file": REFERENCE_FILE, "source": reference.source, "stored_in_checkpoint": reference.stored},
        "model_config": cfg.to_dict(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "exporter": {"torch": torch.__version__, "openvino": str(ov.get_version())},
    }


def _save_reference(reference: Reference, path: Path) -> None:
    arrays = {"left": reference.left.numpy(), "right": reference.right.numpy()}
    arrays.update({f"output_{n}": reference.outputs[n].numpy() for n in OUTPUT_NAMES})
    np.savez(path, **arrays)


@dataclass
class ExportResult:
    """What :func:`export_model` wrote and how its check went."""

    out_dir: Path
    model_file: Path
    sidecar: dict[str, Any]
    check: Any  # RuntimeCheck
    seconds: float


def export_model(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, fmt: str,
                 layout: HandLayout | None = None, settings: Any = None,
                 log: Callable[[str], None] = print) -> ExportResult:
    """Write the checkpoint's frozen model, reference and sidecar into ``out_dir``; check the written file.

    Args:
        fmt: ``openvino`` | ``onnx``.
        layout: the layout the checkpoint must fit (default: the shipped one).
        settings: ``config/runtimes.yaml`` (tolerances), another file or loaded settings.

    Returns:
        the result; ``result.check.passed`` says whether the exported model reproduces the reference
        outputs within the ``openvino`` float32 tolerance.

    Raises:
        CheckpointError: an unusable checkpoint; ValueError: an unknown format.
    """
    from biview_touch_ros.serving.checkpoint import load_checkpoint
    from biview_touch_ros.serving.inference import checkpoint_reference, frozen_from_checkpoint
    from biview_touch_ros.serving.runtimes import (
        OpenVINORuntime,
        check_runtime,
        load_runtime_settings,
        weights_fingerprint,
    )

    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}: expected one of {list(FORMATS)}")
    t0 = time.perf_counter()
    s = load_runtime_settings(settings)
    ckpt = load_checkpoint(checkpoint)
    frozen = frozen_from_checkpoint(ckpt, layout)
    reference = checkpoint_reference(ckpt, frozen)
    if not reference.stored:
        log(f"note: {ckpt.path} has no reference window; exporting one {reference.source}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_file = (_write_openvino if fmt == "openvino" else _write_onnx)(frozen, out)
    _save_reference(reference, out / REFERENCE_FILE)
    sidecar = _sidecar(fmt, model_file, ckpt, frozen, reference, weights_fingerprint(frozen))
    rt = OpenVINORuntime.from_file(model_file, "float32", threads=torch.get_num_threads())
    check = check_runtime(rt, reference, s, batch_sizes=CHECK_BATCHES)
    sidecar["check"] = {"runtime": "openvino", "dtype": "float32", "batch_sizes": list(CHECK_BATCHES),
                        "max_abs_diff": dict(check.max_abs_diff), "tolerance": dict(check.tolerance),
                        "passed": check.passed}
    tmp = out / (SIDECAR + ".tmp")
    tmp.write_text(json.dumps(sidecar, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / SIDECAR)
    return ExportResult(out, model_file, sidecar, check, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------ reading
@dataclass
class ExportedModel:
    """A validated export directory (see :func:`load_export`)."""

    path: Path
    sidecar: dict[str, Any]
    model_file: Path
    config: Any  # ModelConfig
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
                settings: Any = None) -> Any:
        """Compile the exported model on the openvino runtime and check it against the reference outputs.

        Returns:
            a :class:`~biview_touch_ros.serving.runtimes.Selection`.

        Raises:
            ExportError: a runtime other than ``openvino`` / ``auto``; RuntimeCheckError: the check fails.
        """
        from biview_touch_ros.serving.runtimes import (
            CandidateResult,
            OpenVINORuntime,
            RuntimeCheckError,
            Selection,
            check_runtime,
            load_runtime_settings,
            resolve_runtime_dtype,
        )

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
    from biview_touch_ros.model.config import ConfigError, ModelConfig

    root = Path(path)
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
    for key in ("model_format", "model_file", "layout", "model_config", "model_id", "frame_rate_hz", "window",
                "num_taxels", "inputs", "outputs", "reference"):
        if key not in doc:
            raise _fail(side, f"lacks '{key}'")
    if doc["model_format"] not in FORMATS:
        raise _fail(side, f"model_format {doc['model_format']!r}, expected one of {list(FORMATS)}")
    model_file = root / str(doc["model_file"])
    if not model_file.is_file():
        raise _fail(root, f"model file {doc['model_file']} is missing")
    lay = layout or HandLayout.default()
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
    ref_info = doc["reference"]
    ref_path = root / str(ref_info.get("file", REFERENCE_FILE) if isinstance(ref_info, dict) else REFERENCE_FILE)
    if not ref_path.is_file():
        raise _fail(root, f"reference file {ref_path.name} is missing")
    try:
        with np.load(ref_path, allow_pickle=False) as z:
            blob = {"version": REFERENCE_VERSION, "left": torch.from_numpy(z["left"]),
                    "right": torch.from_numpy(z["right"]),
                    "outputs": {n: torch.from_numpy(z[f"output_{n}"]) for n in OUTPUT_NAMES},
                    "source": str(ref_info.get("source", "")) if isinstance(ref_info, dict) else ""}
        reference = reference_from_blob(blob, cfg.window, lay.num_taxels, len(cfg.heads.horizons_ms))
    except (ValueError, KeyError, OSError) as exc:
        raise _fail(ref_path, f"invalid reference: {exc}") from None
    return ExportedModel(root, doc, model_file, cfg, reference)


# ------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``biview-touch export``."""
    parser.add_argument("checkpoint", help="checkpoint with readout heads (e.g. models/biview_small.pt)")
    parser.add_argument("--format", required=True, choices=FORMATS, dest="fmt", help="openvino (IR .xml/.bin) or onnx")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--layout", default=None, help="hand layout file (default: the shipped one)")
    parser.add_argument("--runtimes-config", default=None, help="tolerances (default: config/runtimes.yaml)")


def main(args: argparse.Namespace) -> int:
    """``biview-touch export``; returns the exit code (2: an error, or the check beyond tolerance)."""
    from biview_touch_ros.core.layout import LayoutError
    from biview_touch_ros.core.schema import ConfigError
    from biview_touch_ros.serving.runtimes import RuntimeBuildError

    try:
        layout = HandLayout.from_file(args.layout) if args.layout else None
        res = export_model(args.checkpoint, args.out, args.fmt, layout=layout, settings=args.runtimes_config)
    except (CheckpointError, ConfigError, LayoutError, RuntimeBuildError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch export: {exc}", file=sys.stderr)
        return 2
    files = sorted(p.name for p in res.out_dir.iterdir() if p.is_file())
    print(f"exported {args.checkpoint} -> {res.out_dir} ({args.fmt}: {', '.join(files)}) in {res.seconds:.1f} s")
    c = res.check
    print(f"check: the exported model on OpenVINO (float32, batch {' and '.join(map(str, CHECK_BATCHES))}) vs "
          f"the reference outputs ({c.reference}):")
    for n in OUTPUT_NAMES:
        ok = "ok" if c.max_abs_diff[n] <= c.tolerance[n] else "BEYOND TOLERANCE"
        print(f"  {n:<10} max abs diff {c.max_abs_diff[n]:.3g} (tolerance {c.tolerance[n]:.3g}) {ok}")
    if not c.passed:
        print("biview-touch export: the exported model does not reproduce the reference outputs: "
              + "; ".join(c.failures()), file=sys.stderr)
        return 2
    return 0
