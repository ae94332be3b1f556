"""A loaded checkpoint as the frozen inference module, with the reference window it is checked on.

:func:`frozen_from_checkpoint` builds the :class:`~biview_touch_ros.serving.frozen.FrozenBiView` of a
:class:`~biview_touch_ros.serving.checkpoint.Checkpoint`; :func:`checkpoint_reference` is its stored
reference window, or one derived from its input statistics (:mod:`biview_touch_ros.serving.reference`).
Used by the Predictor, ``biview-touch export`` and ``biview-touch reference``. No ROS.
"""

from __future__ import annotations

import logging

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.serving.checkpoint import Checkpoint, build_heads, build_model
from biview_touch_ros.serving.frozen import FrozenBiView
from biview_touch_ros.serving.reference import Reference, derived_reference

__all__ = ["checkpoint_reference", "frozen_from_checkpoint"]

log = logging.getLogger("biview_touch.inference")


def frozen_from_checkpoint(ckpt: Checkpoint, layout: HandLayout | None = None) -> FrozenBiView:
    """The checkpoint's backbone + readout heads as one :class:`FrozenBiView` (CPU, fp32, eval).

    Raises:
        CheckpointError: a layout mismatch, weights that do not fit, no readout heads.
    """
    lay = layout or HandLayout.default()
    return FrozenBiView(build_model(ckpt, lay), build_heads(ckpt))


def checkpoint_reference(ckpt: Checkpoint, frozen: FrozenBiView) -> Reference:
    """The checkpoint's stored reference window, else one derived from its input statistics (logged)."""
    if ckpt.reference is not None:
        return ckpt.reference
    ref = derived_reference(frozen)
    log.info("%s has no reference window; using one %s", ckpt.path, ref.source)
    return ref
