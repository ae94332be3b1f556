"""Tiny frozen models for serving tests (``tiny`` config, fixed seed, fixed input statistics)."""

from __future__ import annotations

import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.biview import BiViewTouch
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.frozen import FrozenBiView


def tiny_frozen(layout: HandLayout, seed: int) -> FrozenBiView:
    """A freshly initialized tiny-config FrozenBiView for ``layout`` (input mean 0.2, std 0.5 per taxel)."""
    torch.manual_seed(seed)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.2), torch.full((layout.num_taxels,), 0.5))
    return FrozenBiView(model, ReadoutHeads(cfg, cfg.num_patches, layout.num_regions))
