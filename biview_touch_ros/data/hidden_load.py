"""The probe target that needs the other hand: the load of the target hand's HIDDEN regions.

One implementation, used by ``biview-touch probe`` (the labels its ``hidden_load`` heads are fitted
on) and ``biview-touch evaluate`` (the labels they are scored against). It is a *probe-only* target:
it is defined by a visibility mask, so it never enters the shipped heads, the Predictor, the node
or calibration.

Definition. For one sample = (raw window ``x`` of the target hand, (T, C), in the cache's raw sensor
reading units; visibility mask ``m``, (P, K) bool, True = region-time token hidden; ``region_of_taxel``
(C,) region id of each taxel; patch length L frames, T = P * L), the hidden cells are the
taxel-time cells (t, c) with ``m[t // L, region_of_taxel[c]]``, i.e. the frames of patch p times
the taxels of region k for every hidden token (p, k); the target is the mean raw reading over them::

    hidden_load = sum_{t,c} hide[t, c] * x[t, c] / sum_{t,c} hide[t, c]      (raw reading units)

A sample with no hidden cell (``full`` visibility, an all-False mask, or hidden regions without
taxels) has no target: NaN. The probe therefore fits and scores this task only under the masked
visibilities (``region``, ``hand``).

Why the mean over all hidden cells and not the last patch only: the probe's masks hide whole-window
regions (``region``: a functional group over all P patches; ``hand``: everything), so all P patches
are hidden and the all-cells mean averages P times more frames (a less noisy target); the
corpus's cross-hand coupling acts with lags of up to 0.43 s (26 frames at 60 Hz; the corpus table of
``models/MODEL_CARD.md``), more than the 10-frame last patch of the small config, which the window mean keeps inside the
window on both hands instead of cutting it at the patch boundary; and the mean is defined for any
mask pattern, whereas a last-patch target is undefined for masks that leave the last patch visible.
Under ``hand`` visibility it is the hand's mean reading over the window, i.e. the whole hand's load
that only the other hand can reveal.
"""

from __future__ import annotations

import numpy as np

__all__ = ["HiddenLoadError", "hidden_load"]


class HiddenLoadError(ValueError):
    """Malformed input to :func:`hidden_load` (the message names the argument and the expected shape)."""


def hidden_load(windows: np.ndarray, masks: np.ndarray, region_of_taxel: np.ndarray, patch_len: int,
                chunk: int = 256) -> np.ndarray | float:
    """Mean raw reading over the hidden taxel-time cells of each sample (see the module docstring).

    Args:
        windows: (T, C) one raw target-hand window, or (M, T, C) a batch (raw sensor reading units).
        masks: (P, K) bool, or (M, P, K) bool for a batch: True = token (patch p, region k) hidden.
        region_of_taxel: (C,) int region id of each taxel, in [0, K).
        patch_len: L frames per patch; T must equal P * L.
        chunk: samples per vectorized step (memory bound only; the result does not depend on it).

    Returns:
        a float for one sample, else (M,) float64; NaN where a sample has no hidden cell.

    Raises:
        HiddenLoadError: wrong dimensions, T != P * L, C != len(region_of_taxel), a region id outside
            [0, K), a non-boolean mask, a non-finite reading or a batch-size mismatch.
    """
    single = np.ndim(windows) == 2
    x, m, region = _checked(windows, masks, region_of_taxel, patch_len)
    M, T, C = x.shape
    P, K = m.shape[1:]
    L = int(patch_len)
    onehot = np.zeros((C, K), dtype=np.float64)
    onehot[np.arange(C), region] = 1.0
    cells_per_token = L * onehot.sum(0)  # (K,) taxel-frames of one (patch, region) token
    out = np.empty(M, dtype=np.float64)
    for i in range(0, M, max(1, int(chunk))):
        xs = x[i:i + chunk].astype(np.float64)
        if not np.isfinite(xs).all():
            bad = np.argwhere(~np.isfinite(xs))[0]
            raise HiddenLoadError(f"hidden_load: window {i + int(bad[0])} has a non-finite reading at frame"
                                  f" {int(bad[1])}, taxel {int(bad[2])}")
        ms = m[i:i + chunk].astype(np.float64)  # (b, P, K)
        token_sum = xs.reshape(-1, P, L, C).sum(2) @ onehot  # (b, P, K) sum of each token's cells
        num = (ms * token_sum).sum((1, 2))
        den = (ms * cells_per_token).sum((1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            out[i:i + chunk] = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return float(out[0]) if single else out


def _checked(windows: np.ndarray, masks: np.ndarray, region_of_taxel: np.ndarray,
             patch_len: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, T, C) windows, (M, P, K) masks and (C,) region ids, checked against each other."""
    x = np.asarray(windows)
    m = np.asarray(masks)
    single = x.ndim == 2
    if x.ndim not in (2, 3):
        raise HiddenLoadError(f"hidden_load: windows must be (T, C) or (M, T, C), got shape {x.shape}")
    if m.ndim != x.ndim:
        raise HiddenLoadError(f"hidden_load: masks must be {'(P, K)' if single else '(M, P, K)'} to match windows of"
                              f" shape {x.shape}, got shape {m.shape}")
    if m.dtype != bool:
        raise HiddenLoadError(f"hidden_load: masks must be bool (True = hidden token), got dtype {m.dtype}")
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)) or x.dtype == bool:
        raise HiddenLoadError(f"hidden_load: windows must be real raw readings, got dtype {x.dtype}")
    if single:
        x, m = x[None], m[None]
    if x.shape[0] != m.shape[0]:
        raise HiddenLoadError(f"hidden_load: {x.shape[0]} windows but {m.shape[0]} masks")
    M, T, C = x.shape
    P, K = m.shape[1:]
    L = patch_len
    if isinstance(L, bool) or not isinstance(L, (int, np.integer)) or L < 1:
        raise HiddenLoadError(f"hidden_load: patch_len must be a positive integer, got {patch_len!r}")
    if P * int(L) != T:
        raise HiddenLoadError(f"hidden_load: a window of T={T} frames is not P={P} patches of patch_len={L} frames")
    region = np.asarray(region_of_taxel)
    if region.shape != (C,) or not np.issubdtype(region.dtype, np.integer):
        raise HiddenLoadError(f"hidden_load: region_of_taxel must be ({C},) integer region ids (one per taxel of the"
                              f" windows), got shape {region.shape} dtype {region.dtype}")
    if C and (region.min() < 0 or region.max() >= K):
        raise HiddenLoadError(f"hidden_load: region_of_taxel has ids in [{region.min()}, {region.max()}], the masks"
                              f" have K={K} regions (expected ids in [0, {K}))")
    return x, m, region
