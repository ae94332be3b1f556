"""Frozen decoder features R for probing and evaluation, with optional target masking and source edits.

:func:`bimanual_features` generalizes ``BiViewTouch.features`` to the evaluation protocol. One hand
``h`` is the *target* (its labels are being read out) and the other hand ``h'`` is the *source*:

* ``target_mask`` (B, P, K) hides target regions *everywhere in the model*: the target is encoded
  with the mask (its hidden taxel patches become the learned mask token), decoded with it in the
  direction h <- h', and that same masked encoding is what the direction h' <- h sees as its source.
  So a hidden region can leak through neither direction.
* ``source_n`` replaces the source hand's (normalized) input in both directions (cross-session
  donor, temporal shift, zero source).
* ``source_perm`` permutes the encoded source-region contents in the direction h <- h' only.
* ``cross_attention=False`` removes the decoder's source sub-layer (cross-attention, or the dense
  fusion MLP) in the direction h <- h' only.

With no mask and no edit the result equals ``model.features(left, right)``.
Shapes: B windows, T frames, C taxels, P patches, K regions, d = d_d.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["bimanual_features", "encode_sample_features", "source_pathway_disabled"]


@contextlib.contextmanager
def source_pathway_disabled(model: nn.Module) -> Iterator[None]:
    """Temporarily remove the source sub-layer (cross-attention / dense fusion) of every decoder block.

    Adapter over ``model.decoder.blocks[i].source`` (``DecoderBlock`` skips a ``None`` source
    sub-layer); restored on exit, also after an exception.
    """
    blocks = list(getattr(model.decoder, "blocks", []))
    saved = [b.source for b in blocks]
    try:
        for b in blocks:
            b.source = None
        yield
    finally:
        for b, s in zip(blocks, saved, strict=True):
            b.source = s


def bimanual_features(
    model: nn.Module,
    left_n: Tensor,
    right_n: Tensor,
    target_hand: int | None = None,
    target_mask: Tensor | None = None,
    source_n: Tensor | None = None,
    source_perm: Tensor | None = None,
    cross_attention: bool = True,
) -> tuple[Tensor, Tensor]:
    """(R^{L<-R}, R^{R<-L}) under a target-visibility condition and a source intervention.

    Args:
        model: a BiViewTouch (any decoder kind).
        left_n, right_n: (B, T, C) *normalized* windows.
        target_hand: 0 (left) or 1 (right); required when any other option is set.
        target_mask: (B, P, K) bool hidden target tokens, or None (full visibility).
        source_n: (B, T, C) normalized replacement of the source hand's input, or None.
        source_perm: (B, K) or (K,) long region-content permutation of the source, or None.
        cross_attention: False removes the source pathway of the h <- h' direction.

    Returns:
        (r_lr, r_rl), each (B, P, K, d_d).
    """
    edits = target_mask is not None or source_n is not None or source_perm is not None or not cross_attention
    if target_hand is None:
        if edits:
            raise ValueError("bimanual_features: masking or a source intervention needs target_hand (0 or 1)")
        return model.features(left_n, right_n, normalized=True)
    if target_hand not in (0, 1):
        raise ValueError(f"target_hand must be 0 (left) or 1 (right), got {target_hand!r}")
    B = left_n.shape[0]
    x_t = left_n if target_hand == 0 else right_n
    x_s = (right_n if target_hand == 0 else left_n) if source_n is None else source_n
    if x_s.shape != x_t.shape:
        raise ValueError(f"source window shape {tuple(x_s.shape)} differs from the target's {tuple(x_t.shape)}")
    P, K = model.num_patches, model.num_regions
    no_mask = torch.zeros(B, P, K, dtype=torch.bool, device=x_t.device)
    mask_t = no_mask if target_mask is None else target_mask
    u = model.encode(torch.cat([x_t, x_s]), torch.cat([mask_t, no_mask]))
    u_t, u_s = u[:B], u[B:]
    h = torch.full((B,), target_hand, dtype=torch.long, device=x_t.device)
    within = model.cfg.decoder == "within"
    pathway = contextlib.nullcontext() if cross_attention else source_pathway_disabled(model)
    with pathway:
        r_t = model.decode(u_t, None if within else u_s, h, mask=target_mask,
                           source_perm=None if within else source_perm)
    r_s = model.decode(u_s, None if within else u_t, 1 - h)
    return (r_t, r_s) if target_hand == 0 else (r_s, r_t)


@torch.no_grad()
def encode_sample_features(
    model: nn.Module,
    left: np.ndarray,
    right: np.ndarray,
    windows: np.ndarray,
    targets: np.ndarray,
    masks: np.ndarray | None,
    out: np.ndarray,
    batch_size: int = 32,
    dtype: torch.dtype = torch.float32,
    progress: bool = False,
    desc: str = "features",
) -> np.ndarray:
    """Frozen features of (window, target hand) samples under a target-visibility condition.

    Args:
        model: BiViewTouch in eval mode.
        left, right: (N, T, C) raw windows.
        windows: (M,) window index per sample.
        targets: (M,) target hand per sample: -1 = full visibility (plain ``model.features``),
            0 / 1 = left / right target with ``masks[j]`` hidden (:func:`bimanual_features`).
        masks: (M, P, K) bool hidden target tokens (ignored where ``targets == -1``), or None.
        out: preallocated (M, 2, P, K, d_d) array.
        batch_size: samples per forward (a batch never mixes target hands).
        dtype: ``torch.bfloat16`` runs the forward under CPU autocast.
    """
    from biview_touch_ros.train.batches import gather_windows

    model.eval()
    targets = np.asarray(targets)
    starts = []
    i = 0
    while i < len(windows):  # batches of consecutive samples with one target hand
        j = min(len(windows), i + batch_size)
        same = np.flatnonzero(targets[i:j] != targets[i])
        j = i + int(same[0]) if same.size else j
        starts.append((i, j))
        i = j
    it = starts
    if progress:
        from tqdm import tqdm

        it = tqdm(starts, desc=desc, unit="batch", leave=False)
    dev = next(model.parameters()).device
    for i, j in it:
        idx = windows[i:j]
        xl = torch.from_numpy(gather_windows(left, idx)).to(dev)
        xr = torch.from_numpy(gather_windows(right, idx)).to(dev)
        t = int(targets[i])
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            if t < 0:
                r_lr, r_rl = model.features(xl, xr)
            else:
                m = None if masks is None else torch.from_numpy(np.ascontiguousarray(masks[i:j])).to(dev)
                r_lr, r_rl = bimanual_features(model, model.normalize(xl), model.normalize(xr), target_hand=t,
                                               target_mask=m)
        out[i:j] = torch.stack([r_lr, r_rl], dim=1).float().cpu().numpy().astype(out.dtype)
    return out
