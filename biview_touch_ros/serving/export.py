"""Write a checkpoint's frozen model as a deployable export directory, and check the written file.

The directory format (model file, ``reference.npz``, sidecar) is :mod:`biview_touch_ros.serving.export_format`.
After writing, the exported file, read back by OpenVINO (its ONNX reader for ``.onnx``), runs the
reference window at batch 1 and 3 in fp32; every output's max abs difference from the reference
outputs must stay within the ``openvino`` float32 tolerance of ``config/runtimes.yaml``
(:attr:`ExportResult.check`).

The sidecar records the sha256 and size of every file it references, and the facts it states are
embedded in the model file and the reference (what :func:`~.export_format.load_export` checks).
The files are written into a staging folder ``OUT/.tmp-export-...`` first and moved into ``OUT``
(the sidecar last, after the old sidecar is removed): a process killed while converting leaves the
previous export whole, and its staging folder is removed by the next export into ``OUT``
(:mod:`~biview_touch_ros.serving.staging`). No ROS.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.model.heads import TASK_KINDS
from biview_touch_ros.serving.checkpoint import Checkpoint, load_checkpoint
from biview_touch_ros.serving.export_format import (
    EXPORT_FORMAT,
    EXPORT_VERSION,
    FACTS_ARRAY,
    FACTS_ONNX_KEY,
    FACTS_RT_INFO,
    FORMATS,
    MODEL_FILES,
    REFERENCE_FILE,
    SIDECAR,
    sidecar_facts,
)
from biview_touch_ros.serving.frozen import INPUT_NAMES, OUTPUT_NAMES, FrozenBiView
from biview_touch_ros.serving.frozen_checkpoint import checkpoint_reference, frozen_from_checkpoint
from biview_touch_ros.serving.reference import Reference
from biview_touch_ros.serving.runtime_settings import RuntimeSettings
from biview_touch_ros.serving.runtimes import (
    TRACE_BATCH,
    OpenVINORuntime,
    RuntimeCheck,
    check_runtime,
    convert_to_openvino,
    load_runtime_settings,
    read_ov_model,
    weights_fingerprint,
)
from biview_touch_ros.serving.staging import remove_stale, staging_path
from biview_touch_ros.serving.verify import file_record, file_sha256

__all__ = ["CHECK_BATCHES", "ExportResult", "check_export", "export_model", "file_sha256"]

#: the export check runs the reference window repeated to these batch sizes (the batch axis is dynamic)
CHECK_BATCHES: tuple[int, ...] = (1, 3)
#: the exported weights' precision (runtimes may compute in bf16 from them)
STORED_DTYPE = "float32"
INPUT_UNITS = "raw glove readings in the layout's canonical taxel order"
OUTPUT_KINDS = {
    "phase": "probabilities over phase_classes (softmax), hand axis (left, right)",
    "contact": "contact probability (sigmoid) per hand",
    "transition": "probability of a phase change within each horizon (sigmoid) per hand",
    "force": "force per hand, newtons (regression)",
    "wrist": "probabilities over wrist_classes (softmax)",
}


def _write_openvino(frozen: FrozenBiView, out: Path) -> Path:
    import openvino as ov  # an optional package: imported where a model is written

    path = out / MODEL_FILES["openvino"]
    ov.save_model(convert_to_openvino(frozen), str(path), compress_to_fp16=False)
    return path


def _write_onnx(frozen: FrozenBiView, out: Path) -> Path:
    path = out / MODEL_FILES["onnx"]
    example = tuple(torch.zeros(TRACE_BATCH, frozen.window, frozen.num_taxels) for _ in INPUT_NAMES)
    batch = torch.export.Dim("batch", min=1)
    with torch.no_grad():
        torch.onnx.export(frozen.cpu().eval(), example, str(path), input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), dynamic_shapes={n: {0: batch} for n in INPUT_NAMES},
                          dynamo=True, external_data=False, verbose=False)
    return path


def _embed_facts(model_file: Path, fmt: str, facts: dict[str, Any]) -> None:
    """Write ``facts`` (JSON) into the model file: IR rt_info / ONNX metadata_props."""
    text = json.dumps(facts, sort_keys=True)
    if fmt == "openvino":
        import openvino as ov

        model = read_ov_model(model_file)
        model.set_rt_info(text, FACTS_RT_INFO)
        tmp = model_file.with_name(f"facts-{model_file.name}")
        ov.save_model(model, str(tmp), compress_to_fp16=False)
        del model
        os.replace(tmp.with_suffix(".bin"), model_file.with_suffix(".bin"))
        os.replace(tmp, model_file)
        return
    import onnx

    proto = onnx.load(str(model_file))
    kept = [e for e in proto.metadata_props if e.key != FACTS_ONNX_KEY]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    entry = proto.metadata_props.add()
    entry.key, entry.value = FACTS_ONNX_KEY, text
    onnx.save(proto, str(model_file))


def _shape(dims: tuple[int, ...]) -> list[Any]:
    return ["batch", *dims]


def _sidecar(fmt: str, model_file: str, ckpt: Checkpoint, frozen: FrozenBiView, reference: Reference,
             weights: str) -> dict[str, Any]:
    import openvino as ov

    cfg = frozen.cfg
    shapes = frozen.output_shapes()
    return {
        "format": EXPORT_FORMAT,
        "format_version": EXPORT_VERSION,
        "model_format": fmt,
        "model_file": model_file,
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


def _save_reference(reference: Reference, path: Path, facts: dict[str, Any]) -> None:
    arrays = {"left": reference.left.numpy(), "right": reference.right.numpy()}
    arrays.update({f"output_{n}": reference.outputs[n].numpy() for n in OUTPUT_NAMES})
    arrays[FACTS_ARRAY] = np.array(json.dumps(facts, sort_keys=True))
    np.savez(path, **arrays)


@dataclass
class ExportResult:
    """What :func:`export_model` wrote and how its check went."""

    out_dir: Path
    model_file: Path
    sidecar: dict[str, Any]
    check: RuntimeCheck
    seconds: float


def export_model(checkpoint: str | os.PathLike, out_dir: str | os.PathLike, fmt: str,
                 layout: HandLayout | None = None, settings: RuntimeSettings | str | os.PathLike | None = None,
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
    remove_stale(out)
    stage = staging_path(out, "export")
    stage.mkdir()
    try:
        sidecar = _sidecar(fmt, MODEL_FILES[fmt], ckpt, frozen, reference, weights_fingerprint(frozen))
        facts = sidecar_facts(sidecar)
        staged = (_write_openvino if fmt == "openvino" else _write_onnx)(frozen, stage)
        _embed_facts(staged, fmt, facts)
        _save_reference(reference, stage / REFERENCE_FILE, facts)
        names = [staged.name, *([staged.with_suffix(".bin").name] if fmt == "openvino" else []), REFERENCE_FILE]
        sidecar["files"] = {n: file_record(stage / n) for n in names}
        check = check_export(staged, reference, s)
        sidecar["check"] = {"runtime": "openvino", "dtype": "float32", "batch_sizes": list(CHECK_BATCHES),
                            "max_abs_diff": dict(check.max_abs_diff), "tolerance": dict(check.tolerance),
                            "passed": check.passed}
        _commit(stage, out, names, sidecar)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return ExportResult(out, out / staged.name, sidecar, check, time.perf_counter() - t0)


def _commit(stage: Path, out: Path, names: list[str], sidecar: dict[str, Any]) -> None:
    """Move the staged files into ``out``: old sidecar removed first, new sidecar written last (atomically)."""
    (out / SIDECAR).unlink(missing_ok=True)  # from here until the end, ``out`` is no export (never a mixed one)
    for n in names:
        os.replace(stage / n, out / n)
    tmp = out / (SIDECAR + ".tmp")
    tmp.write_text(json.dumps(sidecar, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, out / SIDECAR)


def check_export(model_file: Path, reference: Reference, settings: RuntimeSettings) -> RuntimeCheck:
    """The written model read back by OpenVINO, fp32, on the reference window at :data:`CHECK_BATCHES`."""
    rt = OpenVINORuntime.from_file(model_file, "float32", threads=torch.get_num_threads())
    return check_runtime(rt, reference, settings, batch_sizes=CHECK_BATCHES)
