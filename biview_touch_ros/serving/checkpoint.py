"""Checkpoint files: one ``torch.save`` file with weights, config, layout fingerprint, heads, provenance.

Loading is safe (``torch.load(weights_only=True)``: no pickled code runs). Every failure mode is a
:class:`CheckpointError` that says what was wrong with which file and what was expected; a file
the safe loader refuses is "not a loadable checkpoint" with the reason (torch's own advice to retry
with unsafe loading is never passed on: a checkpoint of this package never needs it).

File layout (a plain dict of tensors and primitives)::

    format: "biview_touch_checkpoint", format_version: 1
    model_config: ModelConfig.to_dict()
    layout: {name, fingerprint, num_taxels, num_regions}
    model: BiViewTouch.state_dict()
    heads: {tasks: [...], state_dict: ReadoutHeads.state_dict()} | None
           (state_dict includes the scalar ``temperature_<task>`` buffers of the classification
           tasks; files written before those existed load with T = 1)
    provenance: {created, command, git, data, ...}   # free-form, JSON-like
    frame_rate_hz: float   # the frame rate of the windows the backbone was trained on (the cache's
                           # rate_hz); files written before it existed: the model config's heads.rate_hz
    reference: {version, left, right, outputs, source, torch_version}   # optional, needs heads: a raw
                           # (1, T, C) window and the eager fp32 outputs on it, that every inference
                           # runtime and export is checked against (biview_touch_ros/serving/reference.py);
                           # files without one get a window derived from their input statistics
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.config import ConfigError, ModelConfig
from biview_touch_ros.serving.reference import Reference, reference_from_blob

FORMAT_NAME = "biview_touch_checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable, of another kind, or does not match."""


@dataclass
class Checkpoint:
    """A loaded, validated checkpoint (tensors on CPU)."""

    path: Path
    config: ModelConfig
    layout: dict[str, Any]
    model_state: dict[str, torch.Tensor]
    heads: dict[str, Any] | None
    provenance: dict[str, Any]
    #: frame rate (Hz) of the training windows; older files: the model config's ``heads.rate_hz``
    frame_rate_hz: float = 0.0
    #: whether the file recorded :attr:`frame_rate_hz` (False: it is the model config's fallback)
    frame_rate_recorded: bool = False
    #: the stored reference window and its eager fp32 outputs; None: the file has none
    reference: Reference | None = None

    @property
    def model_id(self) -> str:
        """Short human-readable id: config name + layout fingerprint + file name."""
        return f"{self.config.name}:{self.layout.get('fingerprint', '?')}:{self.path.name}"


def save_checkpoint(
    path: str | os.PathLike,
    model: torch.nn.Module,
    layout: HandLayout,
    heads: torch.nn.Module | None = None,
    provenance: dict[str, Any] | None = None,
    frame_rate_hz: float | None = None,
    reference: Reference | None = None,
) -> Path:
    """Write ``model`` (a BiViewTouch) and optional readout ``heads`` to ``path`` atomically.

    Args:
        frame_rate_hz: frame rate (Hz) of the windows the model was trained on (the window cache's
            ``rate_hz``); None leaves it out (readers then use the model config's ``heads.rate_hz``).
        reference: the reference window and the eager fp32 outputs of ``model`` + ``heads`` on it
            (:func:`biview_touch_ros.serving.reference.compute_reference`); shippable checkpoints carry one.

    Raises:
        ValueError: a bad frame rate, a reference without heads or one that does not fit the model.
    """
    if frame_rate_hz is not None:
        frame_rate_hz = _check_rate(frame_rate_hz, f"save_checkpoint({path})")
    ref_blob = None if reference is None else _reference_blob(path, model, layout, heads, reference)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    blob = _checkpoint_blob(model, layout, heads, provenance)
    if frame_rate_hz is not None:
        blob["frame_rate_hz"] = frame_rate_hz
    if ref_blob is not None:
        blob["reference"] = ref_blob
    tmp = p.with_name(p.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, p)
    return p


def _reference_blob(path: str | os.PathLike, model: torch.nn.Module, layout: HandLayout,
                    heads: torch.nn.Module | None, reference: Reference) -> dict[str, Any]:
    """The ``reference`` entry of a checkpoint being saved, validated against the model it belongs to."""
    if heads is None:
        raise ValueError(f"save_checkpoint({path}): a reference window needs readout heads (its outputs are "
                         "the heads' probabilities)")
    ref_blob = reference.to_blob()
    try:
        reference_from_blob(ref_blob, model.cfg.window, layout.num_taxels, len(model.cfg.heads.horizons_ms))
    except ValueError as exc:
        raise ValueError(f"save_checkpoint({path}): {exc}") from None
    return ref_blob


def _checkpoint_blob(model: torch.nn.Module, layout: HandLayout, heads: torch.nn.Module | None,
                     provenance: dict[str, Any] | None) -> dict[str, Any]:
    """Format, model config, layout, weights, heads and provenance (the file layout of the module docstring)."""
    prov = {"created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    prov.update(provenance or {})
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "model_config": model.cfg.to_dict(),
        "layout": {
            "name": layout.name,
            "fingerprint": layout.fingerprint(),
            "num_taxels": layout.num_taxels,
            "num_regions": layout.num_regions,
        },
        "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "heads": None
        if heads is None
        else {
            "tasks": list(heads.task_names),
            "state_dict": {k: v.detach().cpu().clone() for k, v in heads.state_dict().items()},
        },
        "provenance": prov,
    }


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Load and validate a checkpoint file (safe: ``weights_only=True``)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint not found: {p}")
    if p.is_dir():
        raise CheckpointError(f"checkpoint path is a directory, expected a .pt file: {p}")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a truncated file fails anywhere inside the unpickler (even KeyError)
        size = p.stat().st_size
        # `from None`: torch's message (and so a chained traceback) suggests retrying with unsafe loading
        raise CheckpointError(f"{p}: not a loadable checkpoint ({size} bytes): {load_failure(exc)}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT_NAME:
        kind = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise CheckpointError(f"{p}: not a BiView-Touch checkpoint (format {kind!r}, expected {FORMAT_NAME!r})")
    if blob.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format_version {blob.get('format_version')!r}, this package reads {FORMAT_VERSION}"
        )
    for key in ("model_config", "layout", "model"):
        if key not in blob:
            raise CheckpointError(f"{p}: checkpoint lacks '{key}'")
    try:
        cfg = ModelConfig.from_dict(blob["model_config"])
    except ConfigError as exc:
        raise CheckpointError(f"{p}: invalid model config in checkpoint: {exc}") from exc
    recorded = blob.get("frame_rate_hz") is not None
    try:
        rate = _check_rate(blob["frame_rate_hz"] if recorded else cfg.heads.rate_hz, "frame_rate_hz")
    except ValueError as exc:
        raise CheckpointError(f"{p}: invalid checkpoint: {exc}") from exc
    reference = None
    if blob.get("reference") is not None:
        if not blob.get("heads"):
            raise CheckpointError(f"{p}: invalid reference window: the checkpoint has a reference but no readout heads")
        try:
            reference = reference_from_blob(blob["reference"], cfg.window, int(blob["layout"].get("num_taxels", -1)),
                                            len(cfg.heads.horizons_ms))
        except ValueError as exc:
            raise CheckpointError(f"{p}: invalid reference window: {exc}") from None
    return Checkpoint(
        path=p,
        config=cfg,
        layout=dict(blob["layout"]),
        model_state=blob["model"],
        heads=blob.get("heads"),
        provenance=dict(blob.get("provenance") or {}),
        frame_rate_hz=rate,
        frame_rate_recorded=recorded,
        reference=reference,
    )


def _check_rate(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{what}: frame rate must be a finite number of Hz > 0, got {value!r}")
    return float(value)


_GLOBAL = re.compile(r"GLOBAL\s+([\w.]+)")
_OPERAND = re.compile(r"Unsupported operand\s+(\d+)")


def load_failure(exc: BaseException) -> str:
    """Why the safe loader refused a file, in words, without torch's advice to load it unsafely.

    torch's weights-only errors suggest retrying with ``weights_only=False`` (which runs whatever
    code the file carries) or allow-listing its classes; a checkpoint of this package never needs
    either, so the reason is restated instead.
    """
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "weights only load failed" in text.lower():
        m = _GLOBAL.search(text)
        if m:
            return (f"it refers to Python code ({m.group(1)}), which a checkpoint of this package never holds;"
                    " the file may be malicious and was not loaded (nothing in it was run)")
        m = _OPERAND.search(text)
        if m:
            return (f"not a torch checkpoint (pickle opcode {m.group(1)} is not allowed: a corrupt or truncated"
                    " file, or another kind of file)")
        return "the safe loader refused its contents (a corrupt file, or not a checkpoint of this package)"
    first = text.strip().splitlines()[0].split(". ")[0] if text.strip() else type(exc).__name__
    if "weights_only" in first:
        first = "its contents could not be read safely"
    return f"truncated, corrupt or not a torch file ({type(exc).__name__}: {first})"


def check_layout(ckpt: Checkpoint, layout: HandLayout) -> None:
    """Raise :class:`CheckpointError` unless ``ckpt`` was trained for ``layout``."""
    want = ckpt.layout
    if want.get("num_taxels") != layout.num_taxels or want.get("num_regions") != layout.num_regions:
        raise CheckpointError(
            f"{ckpt.path}: checkpoint is for a layout with {want.get('num_taxels')} taxels / "
            f"{want.get('num_regions')} regions ('{want.get('name')}'), but the layout in use "
            f"('{layout.name}', {layout.source}) has {layout.num_taxels} taxels / {layout.num_regions} regions"
        )
    if want.get("fingerprint") != layout.fingerprint():
        raise CheckpointError(
            f"{ckpt.path}: checkpoint layout fingerprint {want.get('fingerprint')} ('{want.get('name')}') does not "
            f"match the layout in use {layout.fingerprint()} ('{layout.name}', {layout.source}): "
            "same sizes but different regions, coordinates or groups"
        )


def build_model(ckpt: Checkpoint, layout: HandLayout) -> torch.nn.Module:
    """Instantiate a BiViewTouch from ``ckpt`` for ``layout`` and load its weights strictly."""
    from biview_touch_ros.model.biview import BiViewTouch

    check_layout(ckpt, layout)
    model = BiViewTouch(ckpt.config, layout)
    _load_strict(model, ckpt.model_state, ckpt.path, "model")
    return model


def build_heads(ckpt: Checkpoint) -> torch.nn.Module:
    """Instantiate the checkpoint's ReadoutHeads and load their weights strictly."""
    from biview_touch_ros.model.heads import ReadoutHeads

    if not ckpt.heads:
        raise CheckpointError(
            f"{ckpt.path}: checkpoint has no readout heads (a pretrain-only checkpoint);"
            " run `biview-touch probe` to fit heads before using it for prediction"
        )
    heads = ReadoutHeads(ckpt.config, ckpt.config.num_patches, int(ckpt.layout["num_regions"]),
                         tasks=tuple(ckpt.heads["tasks"]))
    _load_strict(heads, ckpt.heads["state_dict"], ckpt.path, "heads")
    return heads


def _load_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path, what: str) -> None:
    """Load ``state`` strictly; the only keys a file may lack are the module's ``optional_state_keys()``.

    Those are state added after older files were written (the heads' ``temperature_*`` buffers,
    default 1.0 = uncalibrated); the module fills them with their defaults when they are absent.
    """
    own = module.state_dict()
    optional = set(module.optional_state_keys()) if hasattr(module, "optional_state_keys") else set()
    missing = sorted(set(own) - set(state) - optional)
    unexpected = sorted(set(state) - set(own))
    bad = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or bad:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
        if bad:
            parts.append(f"shape mismatch {bad[:3]}")
        raise CheckpointError(f"{path}: {what} weights do not match the config in the file: " + "; ".join(parts))
    module.load_state_dict(state, strict=True)
