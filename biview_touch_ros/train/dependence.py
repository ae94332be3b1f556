"""Per-region cross-hand dependence maps and their comparison with the corpus's ground truth
(seed appendix "Region-Selective Dependence Across BVT-20 Tasks").

For target hand h and each window: mask target region i (all patches), then remove source region j
and measure the increase of the latent completion error over the full source,

    D[i, j] = E(i | source without j) - E(i | full source),     E = mean_{tokens of i} (2 - 2 zhat . z_T)

with z_T the EMA-teacher targets of the complete target hand (no downstream head). *Removing* source
region j replaces its encoded tokens U^s[:, :, j] (every patch) by the encoder's response to a zero
input, E(0)[:, :, j] — the same "no signal" reference the teacher targets subtract — so the
region carries no information while the decoder still sees a token there.

Post-processing of the K x K map (rows = target region, columns = source region):

1. **normalize** by the source region's taxel count: D[:, j] /= |I_j|;
2. **adjust**: remove additive target / source effects (double centering: subtract row and column
   means, add back the grand mean), then regress the centered map on the identically processed
   maps of ``controls`` randomly initialised models (least squares, jointly) and keep the residual.

Signed entries are deviations from this fitted baseline, not absolute degradation. Agreement with
the ground-truth coupling matrix M is the Spearman rho over all K*K entries against |M| (the map
measures how much a target region *depends* on a source region, whatever the sign of the force
transfer: in a handover the receiving hand loads while the giving hand unloads, M < 0), and
against the double-centered |M|. Reproducibility: ``repeats`` random splits of the group's
sessions into two disjoint halves (or of its windows into two halves when it has a single
session), each half adjusted with its own controls, Spearman rho between the halves; reported as
mean and 2.5 / 97.5 percentiles (a spread over repeated splits, not a confidence interval).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from biview_touch_ros.model.losses import branch_error
from biview_touch_ros.train.batches import gather_windows
from biview_touch_ros.train.cachedata import CacheView
from biview_touch_ros.train.metrics import spearman

__all__ = ["DependenceMap", "adjust_map", "completion_increase", "dependence_map", "double_center",
           "split_half_reproducibility"]


def double_center(m: np.ndarray) -> np.ndarray:
    """Remove additive row and column effects: m - row means - column means + grand mean."""
    m = np.asarray(m, dtype=np.float64)
    return m - m.mean(axis=1, keepdims=True) - m.mean(axis=0, keepdims=True) + m.mean()


def adjust_map(D: np.ndarray, controls: Sequence[np.ndarray], source_sizes: np.ndarray) -> np.ndarray:
    """Normalize by source-region size, double-center, and remove what the control maps explain.

    Args:
        D: (K, K) mean completion-error increase (target x source).
        controls: (K, K) maps of randomly initialised models, computed identically.
        source_sizes: (K,) taxels per region.

    Returns:
        (K, K) residual map.
    """
    sizes = np.asarray(source_sizes, dtype=np.float64)[None, :]
    A = double_center(np.asarray(D, dtype=np.float64) / sizes)
    if not controls:
        return A
    X = np.stack([double_center(np.asarray(c, dtype=np.float64) / sizes).ravel() for c in controls], axis=1)
    beta, *_ = np.linalg.lstsq(X, A.ravel(), rcond=None)
    return A - (X @ beta).reshape(A.shape)


@torch.no_grad()
def completion_increase(model: nn.Module, teacher: nn.Module, left: np.ndarray, right: np.ndarray,
                        index: np.ndarray, target_hand: int, batch_size: int = 8) -> np.ndarray:
    """Per-window D (n, K, K) for windows ``index`` with ``target_hand`` as the target (see module doc).

    Args:
        model: BiViewTouch with a cross-hand decoder (``cross`` or ``dense``).
        teacher: EMATeacher of that model (``targets(x_n)``).
        left, right: (N, T, C) raw windows.
        index: (n,) windows.
        target_hand: 0 = left (direction L<-R), 1 = right (R<-L).
    """
    if model.cfg.decoder == "within":
        raise ValueError("dependence maps need a cross-hand decoder; the within-hand model has no source input")
    model.eval()
    dev = next(model.parameters()).device
    K, P = model.num_regions, model.num_patches
    sides = (left, right)
    out = np.zeros((len(index), K, K), dtype=np.float64)
    zero = torch.zeros(1, model.cfg.window, model.num_taxels, device=dev)
    u0 = model.encode(zero)  # (1, P, K, d_e): the encoder's response to "no signal"
    for b0 in range(0, len(index), batch_size):
        idx = index[b0:b0 + batch_size]
        n = len(idx)
        x_t = model.normalize(torch.from_numpy(gather_windows(sides[target_hand], idx)).to(dev))
        x_s = model.normalize(torch.from_numpy(gather_windows(sides[1 - target_hand], idx)).to(dev))
        z_t = teacher.targets(x_t)
        u_s = model.encode(x_s)
        variants = [u_s]
        for j in range(K):
            v = u_s.clone()
            v[:, :, j] = u0[:, :, j]
            variants.append(v)
        u_src = torch.cat(variants)  # ((K + 1) n, P, K, d_e)
        hand = torch.full(((K + 1) * n,), target_hand, dtype=torch.long, device=dev)
        for i in range(K):
            mask = torch.zeros(n, P, K, dtype=torch.bool, device=dev)
            mask[:, :, i] = True
            u_t = model.encode(x_t, mask)
            reps = K + 1
            r = model.decode(u_t.repeat(reps, 1, 1, 1), u_src, hand, mask=mask.repeat(reps, 1, 1))
            err = branch_error(model.predict_latent(r), z_t.repeat(reps, 1, 1, 1), mask.repeat(reps, 1, 1))
            err = err.view(reps, n).double().cpu().numpy()
            out[b0:b0 + n, i, :] = (err[1:] - err[0]).T
    return out


@dataclass
class DependenceMap:
    """One (group, direction) result.

    Attributes:
        group: ``task|active`` group key; direction: ``"L<-R"`` or ``"R<-L"``.
        raw: (K, K) mean completion-error increase (before normalization).
        adjusted: (K, K) normalized + adjusted map.
        truth: (K, K) ground-truth coupling.
        rho: Spearman(adjusted, |truth|); rho_centered: against the double-centered |truth|.
        split_half: {"mean", "p2.5", "p97.5", "repeats", "mode"} reproducibility.
        windows, sessions: how much data went in.
    """

    group: str
    direction: str
    raw: np.ndarray
    adjusted: np.ndarray
    truth: np.ndarray
    rho: float
    rho_centered: float
    split_half: dict
    windows: int
    sessions: int

    def to_dict(self) -> dict:
        """JSON-friendly record."""
        return {"group": self.group, "direction": self.direction, "raw": self.raw.tolist(),
                "adjusted": self.adjusted.tolist(), "truth": self.truth.tolist(), "rho": self.rho,
                "rho_centered": self.rho_centered, "split_half": self.split_half, "windows": self.windows,
                "sessions": self.sessions}


def split_half_reproducibility(per_window: np.ndarray, controls: Sequence[np.ndarray], session: np.ndarray,
                               sizes: np.ndarray, repeats: int, seed: int) -> dict:
    """Spearman rho between maps of two disjoint halves (sessions if >= 2, else windows), repeated.

    Args:
        per_window: (n, K, K) D of the trained model; controls: list of (n, K, K) control D's.
        session: (n,) session code per window.
        sizes: (K,) source-region taxel counts.
        repeats: number of random splits; seed: their RNG seed.
    """
    rng = np.random.default_rng(seed)
    uniq = np.unique(session)
    mode = "sessions" if uniq.size >= 2 else "windows"
    rhos = []
    n = per_window.shape[0]
    if n < 2:
        return {"mean": float("nan"), "p2.5": float("nan"), "p97.5": float("nan"), "repeats": 0, "mode": mode}
    for _ in range(repeats):
        if mode == "sessions":
            perm = rng.permutation(uniq)
            half = perm[: uniq.size // 2]
            a = np.isin(session, half)
        else:
            a = np.zeros(n, dtype=bool)
            a[rng.permutation(n)[: n // 2]] = True
        b = ~a
        maps = []
        for sel in (a, b):
            maps.append(adjust_map(per_window[sel].mean(0), [c[sel].mean(0) for c in controls], sizes))
        rhos.append(spearman(maps[0], maps[1]))
    r = np.asarray([x for x in rhos if np.isfinite(x)])
    if r.size == 0:
        return {"mean": float("nan"), "p2.5": float("nan"), "p97.5": float("nan"), "repeats": repeats, "mode": mode}
    return {"mean": float(r.mean()), "p2.5": float(np.percentile(r, 2.5)), "p97.5": float(np.percentile(r, 97.5)),
            "repeats": int(r.size), "mode": mode}


def dependence_map(model: nn.Module, teacher: nn.Module, view: CacheView, layout, group: str, index: np.ndarray,
                   truth: dict[str, np.ndarray], controls: int, repeats: int, seed: int,
                   batch_size: int = 8) -> list[DependenceMap]:
    """Both directions' maps for one (task, active) group of windows ``index``.

    Args:
        model, teacher: trained backbone and its EMA teacher.
        view: the window cache; layout: its HandLayout (region sizes, control models).
        group: group key; index: the group's windows; truth: {"L<-R": (K, K), "R<-L": (K, K)}.
        controls: number of random-initialisation controls; repeats: split-half repeats.
    """
    from biview_touch_ros.model.biview import BiViewTouch

    sizes = np.asarray(layout.region_sizes(), dtype=np.float64)
    ctrls = []
    for c in range(controls):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(seed) + 1000 + c)
            ctrl = BiViewTouch(model.cfg, layout).to(next(model.parameters()).device).eval()
        ctrl.set_input_stats(model.input_mean.clone(), model.input_std.clone())
        t = copy.deepcopy(teacher)
        t.encoder.load_state_dict(ctrl.encoder.state_dict())
        ctrls.append((ctrl, t))
    session = view.session_code[index]
    results = []
    for hand, direction in ((0, "L<-R"), (1, "R<-L")):
        D = completion_increase(model, teacher, view.left, view.right, index, hand, batch_size)
        C = [completion_increase(cm, ct, view.left, view.right, index, hand, batch_size) for cm, ct in ctrls]
        adjusted = adjust_map(D.mean(0), [c.mean(0) for c in C], sizes)
        G = np.asarray(truth[direction], dtype=np.float64)
        results.append(DependenceMap(
            group=group, direction=direction, raw=D.mean(0), adjusted=adjusted, truth=G,
            rho=spearman(adjusted, np.abs(G)), rho_centered=spearman(adjusted, double_center(np.abs(G))),
            split_half=split_half_reproducibility(D, C, session, sizes, repeats, seed + hand),
            windows=int(len(index)), sessions=int(np.unique(session).size),
        ))
    return results

