"""The frozen inference module: raw windows in, calibrated probabilities out, as one ``nn.Module``.

:class:`FrozenBiView` is backbone (input normalisation with the checkpoint's statistics, encoder,
decoder; :meth:`~biview_touch_ros.model.biview.BiViewTouch.features`) + readout heads (with their
calibrated temperatures and force de-normalisation) + :func:`~biview_touch_ros.model.heads.probabilities`:
exactly what the :class:`~biview_touch_ros.serving.inference.Predictor` computes, and the one module every
runtime runs (eager, ``torch.compile``, OpenVINO) and ``biview-touch export`` writes.

Inputs (names :data:`INPUT_NAMES`): ``left``, ``right`` raw readings (B, T, C) float32 in the
layout's canonical taxel order. Outputs (names and order :data:`OUTPUT_NAMES`), float32:

    phase       (B, 2, 6)  softmax over PHASE_CLASSES, hand axis (left, right)
    contact     (B, 2)     sigmoid
    transition  (B, 2, H)  sigmoid per horizon (``cfg.heads.horizons_ms``)
    force       (B, 2)     newtons (regression)
    wrist       (B, 4)     softmax over WRIST_CLASSES

No ROS.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.model.heads import HANDS, TASK_KINDS, probabilities

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "FrozenBiView", "output_kind", "output_shapes"]

INPUT_NAMES: tuple[str, ...] = ("left", "right")
OUTPUT_NAMES: tuple[str, ...] = ("phase", "contact", "transition", "force", "wrist")


def output_shapes(num_horizons: int) -> dict[str, tuple[int, ...]]:
    """Per-window output shapes (no batch axis) in :data:`OUTPUT_NAMES` order, for H = ``num_horizons``."""
    hands = len(HANDS)
    return {
        "phase": (hands, len(PHASE_CLASSES)),
        "contact": (hands,),
        "transition": (hands, int(num_horizons)),
        "force": (hands,),
        "wrist": (len(WRIST_CLASSES),),
    }


def output_kind(name: str) -> str:
    """``"force_n"`` for the force regression (newtons), ``"probability"`` for every other output."""
    return "force_n" if TASK_KINDS[name] == "regression" else "probability"


class FrozenBiView(nn.Module):
    """Backbone + readout heads + probabilities, frozen (eval mode, no gradients).

    Args:
        model: a :class:`~biview_touch_ros.model.biview.BiViewTouch` (its ``input_mean`` / ``input_std``
            buffers normalise the raw input).
        heads: :class:`~biview_touch_ros.model.heads.ReadoutHeads` with all five tasks.

    Raises:
        ValueError: the heads lack a task.
    """

    def __init__(self, model: nn.Module, heads: nn.Module) -> None:
        super().__init__()
        missing = sorted(set(OUTPUT_NAMES) - set(heads.task_names))
        if missing:
            raise ValueError(f"readout heads lack task(s) {missing}; the Predictor needs all five")
        self.model = model.eval()
        self.heads = heads.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        self.cfg = model.cfg
        self.window = int(model.cfg.window)
        self.num_taxels = int(model.num_taxels)
        self.horizons_ms: tuple[int, ...] = tuple(int(h) for h in model.cfg.heads.horizons_ms)

    def output_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-window output shapes (no batch axis), :data:`OUTPUT_NAMES` order."""
        return output_shapes(len(self.horizons_ms))

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        """left, right (B, T, C) raw float32 -> (phase (B,2,6), contact (B,2), transition (B,2,H),
        force (B,2) N, wrist (B,4)), float32."""
        r_lr, r_rl = self.model.features(left, right)
        probs = probabilities(self.heads(r_lr, r_rl))
        return tuple(probs[name].float() for name in OUTPUT_NAMES)

    def as_dict(self, outputs: Sequence[Tensor]) -> dict[str, Tensor]:
        """The forward's tuple as ``{name: tensor}``."""
        return dict(zip(OUTPUT_NAMES, outputs, strict=True))

    @torch.inference_mode()
    def eager_fp32(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        """The reference computation: eager, float32, no autocast, outputs on the CPU."""
        p = next(self.parameters())
        with torch.autocast(p.device.type, enabled=False):
            out = self(left.to(p.device, torch.float32), right.to(p.device, torch.float32))
        return tuple(o.detach().float().cpu() for o in out)
