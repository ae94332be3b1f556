"""Embed a reference window into an existing checkpoint file (``biview-touch reference``).

The window comes from a window cache (default: :func:`~biview_touch_ros.serving.reference.default_window_index`)
or is derived from the checkpoint's input statistics; its eager fp32 outputs are computed now and the
checkpoint is rewritten atomically with weights and every other entry unchanged. No ROS.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path

import torch

from biview_touch_ros.data.cache_reader import WindowCache
from biview_touch_ros.serving.checkpoint import CheckpointError, load_checkpoint
from biview_touch_ros.serving.frozen import FrozenBiView
from biview_touch_ros.serving.frozen_checkpoint import frozen_from_checkpoint
from biview_touch_ros.serving.reference import Reference, compute_reference, default_window_index, derived_reference

__all__ = ["embed_reference", "reference_for"]


def reference_for(frozen: FrozenBiView, cache: str | os.PathLike | None = None, index: int | None = None) -> Reference:
    """The reference of ``frozen``: window ``index`` of ``cache`` (default :func:`default_window_index`),
    or without a cache the window derived from its input statistics (recorded as stored).

    Raises:
        ValueError: ``index`` outside the cache; WindowsError: an unreadable cache.
    """
    if cache is None:
        ref = derived_reference(frozen)
        return Reference(ref.left, ref.right, ref.outputs, ref.source, stored=True, torch_version=ref.torch_version)
    wc = WindowCache(cache)
    if index is None:
        index = default_window_index(wc, frozen)
    if not 0 <= index < len(wc):
        raise ValueError(f"--index {index} is outside the cache {wc.path} (0..{len(wc) - 1})")
    return compute_reference(frozen, wc.left[index], wc.right[index], f"window {index} of cache {wc.path}")


def embed_reference(path: str | os.PathLike, out: str | os.PathLike | None = None, *,
                    cache: str | os.PathLike | None = None, index: int | None = None) -> Reference:
    """Embed a reference window into an existing checkpoint (weights and every other entry unchanged).

    Args:
        path: the checkpoint (with readout heads).
        out: where to write (default: ``path`` itself, atomically).
        cache: a window cache to take the window from (default: the derived window).
        index: the cache window (default: :func:`default_window_index`).

    Returns:
        the reference as read back from the written file.

    Raises:
        CheckpointError: the checkpoint cannot be used; ValueError: a bad cache window.
    """
    p = Path(path)
    ref = reference_for(frozen_from_checkpoint(load_checkpoint(p)), cache, index)
    blob = torch.load(p, map_location="cpu", weights_only=True)
    blob["reference"] = ref.to_blob()
    blob["reference"]["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    dest = Path(out) if out is not None else p
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, dest)
    back = load_checkpoint(dest)  # the file reads back with a valid reference
    if back.reference is None:
        raise CheckpointError(f"{dest}: the reference did not survive the round trip")
    return back.reference
