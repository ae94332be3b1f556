"""Early stopping and the learning-rate choice of the supervised fits (train/fit.py), on a real tiny readout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.train.fit import FitSettings, TaskLoss, fit_module, fit_with_lr_choice, validation_loss
from biview_touch_ros.train.readouts import make_readout

CFG = ModelConfig.load("tiny")
P, K = 12, 11
TASKS = ("phase", "contact")


def _data(n: int, seed: int, noise: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(n, P, K, CFG.d_d, generator=g)
    b = torch.randn(n, P, K, CFG.d_d, generator=g)
    score = a[:, :, 0, 0].mean(1) + noise * torch.randn(n, generator=g)
    phase = np.stack([(score > 0).numpy().astype(np.int64)] * 2, axis=1)
    labels = {"phase": phase, "contact": phase.copy(), "transition": -np.ones((n, 2, 4), np.int64),
              "wrist": -np.ones(n, np.int64), "force": -np.ones((n, 2), np.float32)}
    return (lambda rows: (a[rows], b[rows])), labels


def _settings(**kw) -> FitSettings:
    base = dict(max_steps=400, batch_size=16, lr=3e-3, weight_decay=0.0, class_weighting="none",
                class_weight_cap=10.0, loss_weights={t: 1.0 for t in TASKS}, eval_every=10, patience=3)
    base.update(kw)
    return FitSettings(**base)


def test_early_stopping_stops_on_validation_and_restores_the_best_state():
    torch.manual_seed(0)
    src, lab = _data(48, 0)
    vsrc, vlab = _data(64, 1, noise=3.0)  # mostly noise: validation stops improving early
    head = make_readout("bilateral", CFG, P, K, TASKS, seed=0)
    info = fit_module(head, src, lab, TASKS, _settings(), seed=0, val=(vsrc, vlab))
    assert info["stopped"] == "patience" and info["steps"] < 400
    assert info["best_step"] == min(info["val_curve"], key=lambda sv: sv[1])[0]
    assert info["steps"] - info["best_step"] == 3 * 10  # patience x eval_every after the best evaluation
    loss_fn = TaskLoss(lab, TASKS, _settings())
    assert validation_loss(head, vsrc, vlab, loss_fn) == pytest.approx(info["best_val_loss"], rel=1e-5)
    no_val = fit_module(make_readout("bilateral", CFG, P, K, TASKS, seed=0), src, lab, TASKS,
                        _settings(max_steps=25), seed=0)
    assert no_val["stopped"] == "no_val" and no_val["steps"] == 25 and no_val["best_val_loss"] is None


def test_learning_rate_is_chosen_on_validation_loss():
    src, lab = _data(64, 2)
    vsrc, vlab = _data(64, 3)
    mod, info = fit_with_lr_choice(lambda: make_readout("bilateral", CFG, P, K, TASKS, seed=0), src, lab, TASKS,
                                   _settings(max_steps=60), [1e-6, 3e-3], seed=0, val=(vsrc, vlab))
    cands = info["lr_candidates"]
    assert set(cands) == {"1e-06", "0.003"} and info["lr"] == 3e-3  # a vanishing lr cannot win
    assert info["best_val_loss"] == min(cands.values())
    _, only = fit_with_lr_choice(lambda: make_readout("bilateral", CFG, P, K, TASKS, seed=0), src, lab, TASKS,
                                 _settings(max_steps=5), [1e-3, 3e-3], seed=0, val=None)
    assert only["lr"] == 1e-3 and set(only["lr_candidates"]) == {"0.001"}  # nothing to choose on: first lr
