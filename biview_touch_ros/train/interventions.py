"""Source-context interventions at inference (seed §"Dependence on Contralateral Context").

The target input and the downstream head stay fixed; only the contralateral *source* context of
target hand h changes. Each intervention is planned as an :class:`InterventionPlan` (which window
is the source, which edit applies) so that tests can check it changes only what it claims:

=============================  ====================================================================
``paired``                     the synchronized source (no change)
``cross_session_matched_*``    source = a window of the *source hand* from another session (of the
                               same task if ``same_task``) whose label matches the original
                               source's: ``*_phase`` the source hand's phase, ``*_motion`` the wrist
                               motion class
``cross_session_mismatched_*`` the same with a *different* label
``temporal_shift``             source = the source hand's window of the same session whose end frame
                               is closest to ``shift_frames`` later (earlier if the session ends)
``region_permutation``         the encoded source-region contents are deranged (fixed per window,
                               seeded); geometry stays in place
``zero_source``                the source input is zero in the normalized input space
``no_cross_attention``         the decoder's source pathway of the h <- h' direction is removed
=============================  ====================================================================

Target visibility: ``full``; ``region`` (one functional group of the target hand hidden, seeded per
window); ``hand`` (every target region hidden). Masked target content is hidden from the whole
model (see :func:`~biview_touch_ros.train.features.bimanual_features`).

Shapes: n windows, T frames, C taxels, P patches, K regions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.masking import sample_functional_mask
from biview_touch_ros.train.batches import gather_windows
from biview_touch_ros.train.cachedata import CacheView
from biview_touch_ros.train.features import bimanual_features

__all__ = ["INTERVENTIONS", "VISIBILITIES", "InterventionPlan", "intervened_outputs", "plan_intervention",
           "visibility_mask"]

INTERVENTIONS = (
    "paired",
    "cross_session_matched_phase",
    "cross_session_mismatched_phase",
    "cross_session_matched_motion",
    "cross_session_mismatched_motion",
    "temporal_shift",
    "region_permutation",
    "zero_source",
    "no_cross_attention",
)
VISIBILITIES = ("full", "region", "hand")


@dataclass(frozen=True)
class InterventionPlan:
    """What one intervention does to windows ``index`` for target hand ``target_hand``.

    Attributes:
        name: intervention name (see module docstring).
        target_hand: 0 (left) or 1 (right); the source hand is the other one.
        index: (n,) cache windows; the target input always comes from these.
        source_index: (n,) cache windows whose *source-hand* side is the source input.
        zero_source: source input replaced by zeros (normalized space).
        perm: (n, K) source-region derangements, or None.
        cross_attention: False removes the source pathway (h <- h').
        donor_found: (n,) bool; False where no donor met the matching rule and the nearest
            acceptable fallback was used (cross-session: any other session; shift: farthest window).
        shift_frames: (n,) achieved |frame shift| for ``temporal_shift`` (else zeros).
        same_task: (n,) bool, the source window is from the target window's task (always True
            except for cross-session donors that had to come from another task).
    """

    name: str
    target_hand: int
    index: np.ndarray
    source_index: np.ndarray
    zero_source: bool
    perm: np.ndarray | None
    cross_attention: bool
    donor_found: np.ndarray
    shift_frames: np.ndarray
    same_task: np.ndarray

    @property
    def source_hand(self) -> int:
        """The contralateral hand."""
        return 1 - self.target_hand


def visibility_mask(visibility: str, layout: HandLayout, n: int, num_patches: int, seed: int) -> torch.Tensor | None:
    """(n, P, K) bool target mask for ``full`` (None), ``region`` (one functional group) or ``hand`` (all)."""
    if visibility == "full":
        return None
    if visibility == "hand":
        return torch.ones(n, num_patches, layout.num_regions, dtype=torch.bool)
    if visibility == "region":
        gen = torch.Generator().manual_seed(int(seed))
        return sample_functional_mask(layout, n, num_patches, gen, p_distractor=0.0).primary
    raise ValueError(f"unknown target visibility {visibility!r}; choose from {', '.join(VISIBILITIES)}")


def _donors(view: CacheView, index: np.ndarray, pool: np.ndarray, key: np.ndarray, matched: bool,
            same_task: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cross-session donor per window, uniformly among the first non-empty candidate set of:

    1. other sessions of the same task (if ``same_task``) whose key obeys the rule (equal for
       ``matched``, different otherwise; labelled only);
    2. other sessions of any task obeying the rule;
    3. any other session's window (rule not met: ``found`` False).

    Returns:
        ((n,) donors, (n,) found = rule met, (n,) same-task donor).
    """
    sess, task = view.session_code, view.task_code
    out = np.empty_like(index)
    found = np.ones(index.shape, dtype=bool)
    task_ok = np.zeros(index.shape, dtype=bool)
    for r, i in enumerate(index):
        other = pool[sess[pool] != sess[i]]
        if other.size == 0:
            other = pool[pool != i]
        rule = other[(key[other] >= 0) & ((key[other] == key[i]) == matched)] if key[i] >= 0 else other[:0]
        tiers = ([rule[task[rule] == task[i]]] if same_task else []) + [rule, other]
        t = next((k for k, c in enumerate(tiers) if c.size), len(tiers) - 1)
        cand = tiers[t]
        out[r] = cand[rng.integers(cand.size)]
        found[r] = t < len(tiers) - 1
        task_ok[r] = task[out[r]] == task[i]
    return out, found, task_ok


def _shifted(view: CacheView, index: np.ndarray, shift: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Same-session window whose end frame is closest to ``shift`` frames later or earlier.

    Of the two candidates (closest to +shift, closest to -shift) the one whose achieved |shift| is
    nearer ``shift`` wins, provided it is at least ``shift / 2``; otherwise the farthest window of
    the session is used and flagged as not found.

    Returns:
        ((n,) source windows, (n,) achieved |shift| in frames, (n,) found flags).
    """
    out = np.empty_like(index)
    achieved = np.zeros(index.shape, dtype=np.int64)
    found = np.ones(index.shape, dtype=bool)
    for r, i in enumerate(index):
        members = np.flatnonzero(view.session_code == view.session_code[i])
        d = view.frame_end[members] - view.frame_end[i]  # signed frame offsets
        cands = [int(np.argmin(np.abs(d - shift))), int(np.argmin(np.abs(d + shift)))]
        cands = [j for j in cands if abs(d[j]) >= shift / 2]
        if cands:
            j = min(cands, key=lambda c: abs(abs(d[c]) - shift))
        else:
            j, found[r] = int(np.argmax(np.abs(d))), False
        out[r], achieved[r] = members[j], abs(int(d[j]))
    return out, achieved, found


def plan_intervention(view: CacheView, index: np.ndarray, target_hand: int, name: str, pool: np.ndarray,
                      seed: int, num_regions: int, same_task: bool = True, shift_frames: int = 120) -> InterventionPlan:
    """Plan intervention ``name`` for windows ``index`` (donors drawn from ``pool``, e.g. the eval split).

    Raises:
        ValueError: unknown intervention or target hand.
    """
    if name not in INTERVENTIONS:
        raise ValueError(f"unknown intervention {name!r}; choose from {', '.join(INTERVENTIONS)}")
    if target_hand not in (0, 1):
        raise ValueError(f"target_hand must be 0 or 1, got {target_hand!r}")
    index = np.asarray(index, dtype=np.int64)
    n = index.size
    rng = np.random.default_rng([int(seed), target_hand, INTERVENTIONS.index(name)])
    source_index, found, shift = index.copy(), np.ones(n, dtype=bool), np.zeros(n, dtype=np.int64)
    same = np.ones(n, dtype=bool)
    perm = None
    if name.startswith("cross_session_"):
        labels = view.labels(np.arange(len(view)))
        key = labels["phase"][:, 1 - target_hand] if name.endswith("_phase") else labels["wrist"]
        source_index, found, same = _donors(view, index, np.asarray(pool, dtype=np.int64), key,
                                            matched="_matched_" in name, same_task=same_task, rng=rng)
    elif name == "temporal_shift":
        source_index, shift, found = _shifted(view, index, int(shift_frames))
    elif name == "region_permutation":
        ident = np.arange(num_regions)
        perm = np.empty((n, num_regions), dtype=np.int64)
        for r in range(n):
            p = rng.permutation(num_regions)
            while (p == ident).any():
                p = rng.permutation(num_regions)
            perm[r] = p
    return InterventionPlan(name=name, target_hand=int(target_hand), index=index, source_index=source_index,
                            zero_source=name == "zero_source", perm=perm,
                            cross_attention=name != "no_cross_attention", donor_found=found, shift_frames=shift,
                            same_task=same)


@torch.no_grad()
def intervened_outputs(model: nn.Module, heads: Sequence[nn.Module], view: CacheView, plan: InterventionPlan,
                       target_mask: torch.Tensor | None, batch_size: int = 32,
                       dtype: torch.dtype = torch.float32) -> list[dict[str, np.ndarray]]:
    """Readout probabilities (force in newtons) of each head for ``plan`` under ``target_mask``.

    The backbone features are computed once per batch and shared by all heads (e.g. the head seeds).

    Args:
        model: frozen backbone.
        heads: readouts (``forward(r_lr, r_rl)``), all applied to the same features.
        view: window cache.
        plan: the intervention.
        target_mask: (n, P, K) bool hidden target tokens, or None (full visibility).

    Returns:
        one dict per head: task -> (n, ...) float32 (both hands' outputs; the caller scores the
        target hand's).
    """
    from biview_touch_ros.train.readouts import probe_probabilities as probabilities

    model.eval()
    for hd in heads:
        hd.eval()
    dev = next(model.parameters()).device
    h, s = plan.target_hand, plan.source_hand
    sides = (view.left, view.right)
    parts: list[dict[str, list[np.ndarray]]] = [{} for _ in heads]
    for i in range(0, plan.index.size, batch_size):
        sl = slice(i, i + batch_size)
        x_t = model.normalize(torch.from_numpy(gather_windows(sides[h], plan.index[sl])).to(dev))
        x_s = model.normalize(torch.from_numpy(gather_windows(sides[s], plan.source_index[sl])).to(dev))
        if plan.zero_source:
            x_s = torch.zeros_like(x_s)
        left_n, right_n = (x_t, x_s) if h == 0 else (x_s, x_t)
        mask = None if target_mask is None else target_mask[sl].to(dev)
        perm = None if plan.perm is None else torch.from_numpy(plan.perm[sl]).to(dev)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            r_lr, r_rl = bimanual_features(model, left_n, right_n, target_hand=h, target_mask=mask,
                                           source_perm=perm, cross_attention=plan.cross_attention)
        r_lr, r_rl = r_lr.float(), r_rl.float()
        for hd, acc in zip(heads, parts, strict=True):
            for k, v in probabilities(hd(r_lr, r_rl)).items():
                acc.setdefault(k, []).append(v.float().cpu().numpy())
    return [{k: np.concatenate(v) for k, v in acc.items()} for acc in parts]
