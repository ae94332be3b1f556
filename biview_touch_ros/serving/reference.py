"""A checkpoint's reference window: fixed raw inputs and the eager fp32 outputs on them.

Every inference runtime (:mod:`biview_touch_ros.serving.runtimes`) and every exported model
(``biview-touch export``) is checked against it: run the window, compare each output's max abs
difference with the tolerance in ``config/runtimes.yaml``.

In a checkpoint file (key ``reference``, written by ``probe --export`` and by
``biview-touch reference``; checked on load, a bad one is a ``CheckpointError``)::

    reference: {
        version: 1,
        left, right: (1, T, C) float32 tensors, raw readings,
        outputs: {phase (1,2,6), contact (1,2), transition (1,2,H), force (1,2), wrist (1,4)} float32,
                 eager fp32 outputs of the checkpoint on (left, right),
        source: str (where the window came from), torch_version: str (that computed the outputs),
    }

A checkpoint without one (older files) gets a deterministic window derived from its input
statistics at load time (:func:`derived_reference`, logged as such): ``mean + std * z`` per taxel,
z standard normal from a fixed seed. From a window cache the default window is the least saturated
one of 64 validation windows (:func:`default_window_index`), where a numerical error shows most in
the probabilities; :mod:`biview_touch_ros.serving.reference_embedding` writes one into a checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from biview_touch_ros.serving.frozen import OUTPUT_NAMES, output_shapes

if TYPE_CHECKING:
    from biview_touch_ros.serving.frozen import FrozenBiView

__all__ = ["REFERENCE_POOL", "REFERENCE_SEED", "REFERENCE_VERSION", "Reference", "compute_reference",
           "default_window_index", "derived_reference", "max_abs_diff", "output_sensitivity", "reference_from_blob"]

REFERENCE_VERSION = 1
#: seed of the derived reference window's standard-normal draws (left: this seed, right: seed + 1)
REFERENCE_SEED = 20240611
#: a probability output may exceed [0, 1] by at most this (float32 rounding of softmax / sigmoid)
PROB_SLACK = 1e-5


@dataclass(frozen=True)
class Reference:
    """Raw reference window and the eager fp32 outputs on it.

    Attributes:
        left, right: (1, T, C) float32 raw readings.
        outputs: :data:`~biview_touch_ros.serving.frozen.OUTPUT_NAMES` -> (1, *shape) float32 eager fp32 outputs.
        source: where the window came from (a cache window, or "derived from input statistics ...").
        stored: True when read from the checkpoint (or export), False when derived at load time.
        torch_version: torch version that computed ``outputs``.
    """

    left: Tensor
    right: Tensor
    outputs: Mapping[str, Tensor]
    source: str
    stored: bool = True
    torch_version: str = ""

    def to_blob(self) -> dict[str, Any]:
        """The checkpoint's ``reference`` entry (plain tensors and strings: safe to ``torch.load``)."""
        return {
            "version": REFERENCE_VERSION,
            "left": self.left.detach().cpu().float().contiguous().clone(),
            "right": self.right.detach().cpu().float().contiguous().clone(),
            "outputs": {k: self.outputs[k].detach().cpu().float().contiguous().clone() for k in OUTPUT_NAMES},
            "source": str(self.source),
            "torch_version": str(self.torch_version or torch.__version__),
        }

    def describe(self) -> str:
        """One line: where the window came from and whether the file stored it."""
        return f"{self.source} ({'stored' if self.stored else 'at load time: the file has none'})"


def _tensor(value: Any, key: str, shape: tuple[int, ...]) -> Tensor:
    if not isinstance(value, Tensor):
        raise ValueError(f"{key}: expected a float32 tensor of shape {shape}, got {type(value).__name__}")
    if value.dtype != torch.float32 or tuple(value.shape) != shape:
        raise ValueError(f"{key}: expected a float32 tensor of shape {shape}, got {value.dtype} {tuple(value.shape)}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{key}: {int((~torch.isfinite(value)).sum())} non-finite value(s); expected finite values")
    return value


def reference_from_blob(blob: Any, window: int, num_taxels: int, num_horizons: int) -> Reference:
    """Validate a checkpoint's ``reference`` entry against the model it belongs to.

    Args:
        blob: the entry (see the module docstring).
        window, num_taxels: T and C of the model.
        num_horizons: H, the transition horizons of the heads.

    Raises:
        ValueError: ``reference.<key>: <what was wrong>, expected <...>``.
    """
    if not isinstance(blob, Mapping):
        raise ValueError(f"reference: expected a mapping with keys version, left, right, outputs, source, "
                         f"got {type(blob).__name__}")
    missing = [k for k in ("version", "left", "right", "outputs", "source") if k not in blob]
    if missing:
        raise ValueError(f"reference: missing key(s) {missing}")
    if blob["version"] != REFERENCE_VERSION:
        raise ValueError(f"reference.version: {blob['version']!r}, this package reads {REFERENCE_VERSION}")
    shape = (1, int(window), int(num_taxels))
    left = _tensor(blob["left"], "reference.left", shape)
    right = _tensor(blob["right"], "reference.right", shape)
    outs = blob["outputs"]
    if not isinstance(outs, Mapping) or set(outs) != set(OUTPUT_NAMES):
        got = sorted(outs) if isinstance(outs, Mapping) else type(outs).__name__
        raise ValueError(f"reference.outputs: expected exactly the outputs {list(OUTPUT_NAMES)}, got {got}")
    outputs: dict[str, Tensor] = {}
    for name, per_window in output_shapes(num_horizons).items():
        t = _tensor(outs[name], f"reference.outputs.{name}", (1, *per_window))
        if name != "force" and not bool(((t >= -PROB_SLACK) & (t <= 1 + PROB_SLACK)).all()):
            raise ValueError(f"reference.outputs.{name}: probabilities outside [0, 1] "
                             f"(min {float(t.min()):g}, max {float(t.max()):g})")
        outputs[name] = t
    if not isinstance(blob["source"], str):
        raise ValueError(f"reference.source: expected a string, got {type(blob['source']).__name__}")
    return Reference(left, right, outputs, blob["source"], stored=True,
                     torch_version=str(blob.get("torch_version", "")))


def _as_float_tensor(x: Any) -> Tensor:
    """A float32 CPU copy of a numpy array (read-only / memory-mapped ones too) or tensor."""
    if isinstance(x, Tensor):
        return x.detach().to("cpu", torch.float32).clone()
    return torch.from_numpy(np.array(x, dtype=np.float32))


def compute_reference(frozen: FrozenBiView, left: Any, right: Any, source: str, stored: bool = True) -> Reference:
    """The eager fp32 outputs of ``frozen`` on one raw window.

    Args:
        left, right: (T, C) or (1, T, C) raw readings (numpy or torch), finite.
        source: where the window came from (recorded).

    Raises:
        ValueError: wrong shape or non-finite values.
    """
    shape = (1, frozen.window, frozen.num_taxels)
    lt, rt = (_as_float_tensor(x).reshape(-1, *shape[1:]) for x in (left, right))
    for name, t in (("left", lt), ("right", rt)):
        _tensor(t, f"reference window {name}", shape)
    outputs = dict(zip(OUTPUT_NAMES, frozen.eager_fp32(lt, rt), strict=True))
    return Reference(lt, rt, outputs, source, stored=stored, torch_version=torch.__version__)


def derived_reference(frozen: FrozenBiView) -> Reference:
    """The deterministic window of a checkpoint without one: ``mean + std * z`` per taxel (raw units).

    z is standard normal from :data:`REFERENCE_SEED` (left) and ``REFERENCE_SEED + 1`` (right); mean /
    std are the model's input statistics, so the window lies where the training inputs did.
    """
    mean = frozen.model.input_mean.detach().float().cpu()
    std = frozen.model.input_std.detach().float().cpu()
    shape = (1, frozen.window, frozen.num_taxels)
    sides = []
    for offset in range(2):
        g = torch.Generator().manual_seed(REFERENCE_SEED + offset)
        sides.append(mean + std * torch.randn(shape, generator=g))
    source = f"derived from the input statistics (mean + std * N(0, 1), seed {REFERENCE_SEED})"
    return compute_reference(frozen, sides[0], sides[1], source, stored=False)


def max_abs_diff(outputs: Mapping[str, Tensor], reference: Reference) -> dict[str, float]:
    """Per output: max |outputs - reference.outputs| (inf when shapes differ or a value is not finite)."""
    diffs: dict[str, float] = {}
    for name in OUTPUT_NAMES:
        got, want = outputs[name].detach().float().cpu(), reference.outputs[name]
        if tuple(got.shape) != tuple(want.shape) or not bool(torch.isfinite(got).all()):
            diffs[name] = math.inf
        else:
            diffs[name] = float((got - want).abs().max())
    return diffs


# ---------------------------------------------------------------------------------------- window choice
#: validation windows (evenly spaced) the default reference window is chosen among
REFERENCE_POOL = 64


def output_sensitivity(outputs: Mapping[str, Tensor]) -> Tensor:
    """(B,) how far each window's probabilities are from saturation: sum of p (1 - p) over the sigmoid
    outputs plus 1 - sum p^2 over each softmax; a numerical error shows most where this is large."""
    score = torch.zeros(outputs["phase"].shape[0])
    for name, p in outputs.items():
        if name == "force":
            continue
        p = p.float().flatten(1) if name in ("contact", "transition") else p.float()
        if name in ("contact", "transition"):
            score += (p * (1 - p)).sum(1)
        else:
            score += (1 - (p * p).sum(-1)).reshape(p.shape[0], -1).sum(1)
    return score


def default_window_index(cache: Any, frozen: FrozenBiView) -> int:
    """The reference window of a cache: among :data:`REFERENCE_POOL` evenly spaced windows of its
    validation split (all windows when it has none), the one whose outputs are least saturated
    (:func:`output_sensitivity`)."""
    try:
        pool = np.asarray(cache.split_indices("val"))
    except Exception:  # noqa: BLE001 - no validation split: every window
        pool = np.arange(len(cache))
    if pool.size == 0:
        pool = np.arange(len(cache))
    pool = np.unique(pool[np.linspace(0, pool.size - 1, min(REFERENCE_POOL, pool.size)).round().astype(int)])
    left = torch.from_numpy(np.array(cache.left[pool], dtype=np.float32))
    right = torch.from_numpy(np.array(cache.right[pool], dtype=np.float32))
    outputs = dict(zip(OUTPUT_NAMES, frozen.eager_fp32(left, right), strict=True))
    return int(pool[int(torch.argmax(output_sensitivity(outputs)))])
