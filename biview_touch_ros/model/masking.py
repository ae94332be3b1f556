"""Structured functional masking of the target hand (seed §Method, "Functional Masking and EMA Targets").

For every target-hand window one *primary* functional group (a finger, an adjacent finger pair, a
palm region, a proximal-distal palm pair or a finger-palm combination; the layout's
``functional_groups``) is hidden over the whole temporal window. Additional *distractor* regions
are hidden as well: each region outside the primary group is masked independently with
probability ``p_distractor``, **per region for all P patches** (a distractor, like the primary
group, is a whole-window region mask; the seed's "additional regions masked independently"). Only
the primary tokens are scored by the completion loss; distractors only make the visible target
context sparser.

Guard: at least one region of the target hand always stays visible. A primary group covering every
region is rejected up front (:class:`ValueError`); if the random distractors would hide every
remaining region, the one distractor whose uniform draw was largest (the one closest to being left
visible) is un-masked. With the shipped layout this needs all of >= 9 independent 0.25-draws to
hit (p < 4e-6 per window), so the distractor rate is not measurably changed.

Shapes: B windows, P temporal patches, K regions, G functional groups. Pure torch, no ROS.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from biview_touch_ros.core.layout import HandLayout

__all__ = ["FunctionalMask", "group_weight_vector", "sample_functional_mask"]


@dataclass(frozen=True)
class FunctionalMask:
    """One batch of target-hand masks.

    Attributes:
        primary: (B, P, K) bool, the primary functional group's regions over all P patches; the
            loss tokens (the seed's Omega_b).
        masked: (B, P, K) bool, primary OR distractors; what the encoder and decoder hide.
        group_index: (B,) int64, index of the primary group in ``layout.functional_groups`` order.
    """

    primary: Tensor
    masked: Tensor
    group_index: Tensor

    @property
    def distractor(self) -> Tensor:
        """(B, P, K) bool, hidden but not scored (masked AND NOT primary)."""
        return self.masked & ~self.primary

    @property
    def batch_size(self) -> int:
        """B."""
        return int(self.primary.shape[0])

    def to(self, device: torch.device | str) -> FunctionalMask:
        """The same masks on ``device``."""
        return FunctionalMask(self.primary.to(device), self.masked.to(device), self.group_index.to(device))


def group_weight_vector(
    layout: HandLayout, group_weights: Sequence[float] | Mapping[str, float] | Tensor | None
) -> Tensor:
    """(G,) float64 sampling weights of the primary groups, validated.

    Args:
        layout: the hand layout whose ``functional_groups`` are drawn.
        group_weights: ``None`` (uniform), a length-G sequence/tensor in group order, or a mapping
            group name -> weight (groups not listed get weight 0, i.e. are never drawn).

    Raises:
        ValueError: wrong length, unknown group name, negative/non-finite weight, or all zero.
    """
    names = layout.group_names
    G = len(names)
    if group_weights is None:
        return torch.ones(G, dtype=torch.float64)
    if isinstance(group_weights, Mapping):
        unknown = [n for n in group_weights if n not in names]
        if unknown:
            raise ValueError(
                f"group_weights names unknown functional group(s) {unknown}; layout '{layout.name}'"
                f" has: {', '.join(names)}"
            )
        w = torch.tensor([float(group_weights.get(n, 0.0)) for n in names], dtype=torch.float64)
    else:
        w = torch.as_tensor(group_weights, dtype=torch.float64).flatten()
        if w.numel() != G:
            raise ValueError(
                f"group_weights has {w.numel()} entries, expected one per functional group (G={G})"
                f" of layout '{layout.name}'"
            )
    if not torch.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"group_weights must be finite and >= 0, got {w.tolist()}")
    if float(w.sum()) <= 0.0:
        raise ValueError("group_weights are all zero: at least one functional group must be drawable")
    return w


def sample_functional_mask(
    layout: HandLayout,
    batch: int,
    num_patches: int,
    generator: torch.Generator,
    p_distractor: float = 0.25,
    group_weights: Sequence[float] | Mapping[str, float] | Tensor | None = None,
) -> FunctionalMask:
    """Draw one primary functional group plus independent distractor regions per window.

    Deterministic for a given generator state. Tensors are created on ``generator.device``.

    Args:
        layout: hand layout (K regions, G functional groups).
        batch: B, number of target-hand windows.
        num_patches: P, temporal patches per window; every mask covers all of them.
        generator: the random source (seed it for reproducible masks).
        p_distractor: probability that a region outside the primary group is also hidden.
        group_weights: primary-group sampling weights (see :func:`group_weight_vector`);
            ``None`` = uniform over the G groups.

    Returns:
        :class:`FunctionalMask` with ``primary``/``masked`` (B, P, K) bool and ``group_index`` (B,).

    Raises:
        ValueError: non-positive ``batch``/``num_patches``, ``p_distractor`` outside [0, 1], bad
            ``group_weights``, or a functional group that covers every region of the hand.
        TypeError: ``generator`` is not a :class:`torch.Generator`.
    """
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    if not isinstance(num_patches, int) or num_patches < 1:
        raise ValueError(f"num_patches must be a positive int, got {num_patches!r}")
    p = float(p_distractor)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p_distractor must be a probability in [0, 1], got {p_distractor!r}")
    group_mask_np = layout.group_region_mask()  # (G, K)
    full = group_mask_np.all(axis=1)
    if full.any():
        bad = [layout.group_names[g] for g in full.nonzero()[0]]
        raise ValueError(
            f"functional group(s) {bad} of layout '{layout.name}' cover all {layout.num_regions} regions;"
            " masking them would leave no visible target region"
        )
    device = generator.device
    weights = group_weight_vector(layout, group_weights)
    group_mask = torch.from_numpy(group_mask_np).to(device)

    # multinomial on the generator's device keeps the draw tied to that generator
    group_index = torch.multinomial(weights.to(device), batch, replacement=True, generator=generator)
    primary_k = group_mask[group_index]  # (B, K)
    u = torch.rand((batch, layout.num_regions), generator=generator, device=device)
    distractor_k = (u < p) & ~primary_k
    # guard: if everything would be hidden, un-mask the distractor with the largest draw
    all_hidden = (primary_k | distractor_k).all(dim=1)  # (B,)
    if bool(all_hidden.any()):
        keep = torch.where(distractor_k, u, torch.full_like(u, -1.0)).argmax(dim=1)  # (B,)
        release = torch.zeros_like(distractor_k)
        release[torch.arange(batch, device=device), keep] = True
        distractor_k = distractor_k & ~(release & all_hidden[:, None])
    masked_k = primary_k | distractor_k
    primary = primary_k[:, None, :].expand(batch, num_patches, layout.num_regions).contiguous()
    masked = masked_k[:, None, :].expand(batch, num_patches, layout.num_regions).contiguous()
    return FunctionalMask(primary=primary, masked=masked, group_index=group_index)
