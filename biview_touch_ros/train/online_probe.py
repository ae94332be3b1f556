"""Cheap online probe of a backbone during pretraining: closed-form linear heads on frozen features.

A fixed subset of windows from a held-out split (``probe_split``, never test) is encoded with
:meth:`BiViewTouch.features`; each hand's R^{h<-other} (P, K, d) is pooled to
[mean over P ; last patch] (2 K d features). Ridge regression onto one-hot labels (phase 6-way,
contact binary) is fitted on one half of the sessions and scored on the other, both ways
(2-fold by session), giving balanced accuracies. The same probe on a randomly initialised
backbone of the same architecture and input statistics is the control it is compared with.

It is a trend monitor (is the representation getting more linearly readable than a random one?),
not the evaluation: ``biview-touch probe`` trains the real heads with budgets and CIs.

Shapes: n windows, 2n hand samples, P patches, K regions, d = d_d, F = 2 K d features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from biview_touch_ros.train.batches import gather_windows
from biview_touch_ros.train.cachedata import CacheView
from biview_touch_ros.train.metrics import balanced_accuracy

__all__ = ["OnlineProbe", "probe_indices"]

TASKS = ("phase", "contact")


def probe_indices(view: CacheView, split: str, count: int) -> np.ndarray:
    """``count`` windows of ``split`` evenly spaced over the split (every session represented).

    Raises:
        ValueError: the split has fewer than 2 sessions (no session-level 2-fold split exists).
    """
    idx = view.split_indices(split)
    if idx.size == 0:
        raise ValueError(f"online probe: split {split!r} has no windows in this cache ({view.split_sizes()})")
    pick = idx[np.unique(np.linspace(0, idx.size - 1, min(count, idx.size)).round().astype(np.int64))]
    if np.unique(view.session_code[pick]).size < 2:
        raise ValueError(f"online probe: split {split!r} has fewer than 2 sessions; it needs 2 to score by session")
    return pick


@dataclass
class _Fold:
    fit: np.ndarray   # (m,) bool over the 2n hand samples
    score: np.ndarray


class OnlineProbe:
    """Ridge probes on pooled frozen features of a fixed window subset.

    Args:
        view: the pretraining cache.
        index: (n,) window indices (see :func:`probe_indices`).
        ridge: L2 penalty relative to the mean feature variance times the sample count.
        batch: windows per backbone forward.
    """

    def __init__(self, view: CacheView, index: np.ndarray, ridge: float = 1.0, batch: int = 32) -> None:
        self.view, self.index, self.ridge, self.batch = view, np.asarray(index, dtype=np.int64), float(ridge), batch
        lab = view.labels(self.index)
        self.labels = {t: lab[t].T.reshape(-1) for t in TASKS}  # (2n,): all left samples, then all right
        sessions = np.concatenate([view.session_code[self.index]] * 2)
        order = np.unique(sessions)
        half = np.isin(sessions, order[::2])
        self.folds = [_Fold(half, ~half), _Fold(~half, half)]

    @torch.no_grad()
    def features(self, model: torch.nn.Module) -> np.ndarray:
        """(2n, F) float64 pooled features of the subset: left-hand samples first, then right."""
        was_training = model.training
        model.eval()
        p = next(model.parameters())
        out_l, out_r = [], []
        try:
            for lo in range(0, self.index.size, self.batch):
                rows = self.index[lo:lo + self.batch]
                left = torch.from_numpy(gather_windows(self.view.left, rows)).to(p.device)
                right = torch.from_numpy(gather_windows(self.view.right, rows)).to(p.device)
                r_l, r_r = model.features(left, right)
                out_l.append(self._pool(r_l))
                out_r.append(self._pool(r_r))
        finally:
            model.train(was_training)
        return np.concatenate(out_l + out_r).astype(np.float64)

    @staticmethod
    def _pool(r: torch.Tensor) -> np.ndarray:
        """R (B, P, K, d) -> (B, 2 K d): mean over patches and the last patch."""
        return torch.cat([r.float().mean(dim=1).flatten(1), r[:, -1].float().flatten(1)], dim=1).numpy()

    def score(self, model: torch.nn.Module) -> dict[str, float]:
        """Balanced accuracy per task (mean of the two session folds) of ridge heads on ``model``'s features."""
        x = self.features(model)
        out: dict[str, float] = {}
        for task in TASKS:
            y = self.labels[task]
            accs = []
            for fold in self.folds:
                fit, test = fold.fit & (y >= 0), fold.score & (y >= 0)
                if fit.sum() < 2 or test.sum() < 1 or np.unique(y[fit]).size < 2:
                    continue
                pred = self._ridge_predict(x[fit], y[fit], x[test])
                accs.append(balanced_accuracy(y[test], pred))
            out[task] = float(np.mean(accs)) if accs else float("nan")
        return out

    def _ridge_predict(self, x_fit: np.ndarray, y_fit: np.ndarray, x_test: np.ndarray) -> np.ndarray:
        mu, sd = x_fit.mean(axis=0), x_fit.std(axis=0) + 1e-6
        a, b = (x_fit - mu) / sd, (x_test - mu) / sd
        classes = np.unique(y_fit)
        target = (y_fit[:, None] == classes[None, :]).astype(np.float64)
        target -= target.mean(axis=0)
        lam = self.ridge * a.shape[0]
        # dual form: F can exceed the sample count
        gram = a @ a.T
        alpha = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), target)
        return classes[np.argmax(b @ (a.T @ alpha), axis=1)]
