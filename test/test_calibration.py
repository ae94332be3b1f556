"""Temperature scaling: fitting, ECE / NLL / Brier, ReadoutHeads temperatures, checkpoints old and new."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import model_path
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import CALIBRATED_TASKS, ReadoutHeads, probabilities, temperature_key
from biview_touch_ros.serving.checkpoint import CheckpointError, build_heads, load_checkpoint, save_checkpoint
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.train.calibration import (
    T_BOUNDS,
    brier,
    calibrate,
    calibration_metrics,
    expected_calibration_error,
    fit_temperature,
    nll,
    raw_logits,
)
from biview_touch_ros.train.fit import predict_module

K = 11


# ---------------------------------------------------------------------------------------- synthetic data
def _softmax_sample(n: int = 4000, q: int = 5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """True logits z and labels drawn from softmax(z): z is perfectly calibrated."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 1.5, size=(n, q))
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    y = (rng.random((n, 1)) > np.cumsum(p, 1)).sum(1)
    return z, np.minimum(y, q - 1)


def _sigmoid_sample(n: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 2.0, size=n)
    y = (rng.random(n) < 1.0 / (1.0 + np.exp(-z))).astype(np.int64)
    return z, y


def _probs(z: np.ndarray, kind: str) -> np.ndarray:
    if kind == "softmax":
        e = np.exp(z - z.max(-1, keepdims=True))
        return e / e.sum(-1, keepdims=True)
    return 1.0 / (1.0 + np.exp(-z))


@pytest.mark.parametrize("kind", ["softmax", "sigmoid"])
@pytest.mark.parametrize("scale", [3.0, 1.0 / 3.0])
def test_temperature_recovers_the_miscalibration_and_lowers_nll_and_ece(kind: str, scale: float) -> None:
    z, y = _softmax_sample() if kind == "softmax" else _sigmoid_sample()
    reported = scale * z  # scale 3: over-confident (T ~ 3); 1/3: under-confident (T ~ 1/3)
    t = fit_temperature(reported, y, kind)
    assert t == pytest.approx(scale, rel=0.12)
    assert (t > 1) == (scale > 1)
    before_nll, after_nll = nll(reported, y, kind, from_logits=True), nll(reported / t, y, kind, from_logits=True)
    assert after_nll < before_nll
    before_ece = expected_calibration_error(_probs(reported, kind), y, kind)
    after_ece = expected_calibration_error(_probs(reported / t, kind), y, kind)
    assert after_ece < before_ece and after_ece < 0.04
    # deterministic, and the same from torch tensors
    assert fit_temperature(torch.from_numpy(reported), torch.from_numpy(y), kind) == t
    # the fitted T is (close to) the minimizer: neighbours are no better
    for other in (t * 0.9, t * 1.1):
        assert nll(reported / other, y, kind, from_logits=True) >= after_nll - 1e-9


def test_nll_matches_torch_and_from_probabilities() -> None:
    z, y = _softmax_sample(n=200)
    ref = float(F.cross_entropy(torch.from_numpy(z), torch.from_numpy(y)))
    assert nll(z, y, "softmax", from_logits=True) == pytest.approx(ref, rel=1e-9)
    assert nll(_probs(z, "softmax"), y, "softmax") == pytest.approx(ref, rel=1e-6)
    zs, ys = _sigmoid_sample(n=200)
    ref = float(F.binary_cross_entropy_with_logits(torch.from_numpy(zs), torch.from_numpy(ys).double()))
    assert nll(zs, ys, "sigmoid", from_logits=True) == pytest.approx(ref, rel=1e-9)
    assert nll(_probs(zs, "sigmoid"), ys, "sigmoid") == pytest.approx(ref, rel=1e-6)
    # missing labels are ignored
    y_missing = np.r_[y[:100], np.full(100, -1)]
    assert nll(z, y_missing, "softmax", from_logits=True) == pytest.approx(nll(z[:100], y[:100], "softmax",
                                                                             from_logits=True))


def test_ece_small_when_calibrated_large_when_overconfident() -> None:
    rng = np.random.default_rng(1)
    p = rng.random(20000)
    y = (rng.random(20000) < p).astype(int)
    assert expected_calibration_error(p, y, "sigmoid") < 0.02
    over = np.where(p > 0.5, 0.99, 0.01)  # same ranking, far too sure
    assert expected_calibration_error(over, y, "sigmoid") > 0.2
    z, ys = _softmax_sample(n=20000, seed=2)
    assert expected_calibration_error(_probs(z, "softmax"), ys, "softmax") < 0.02
    assert expected_calibration_error(_probs(5 * z, "softmax"), ys, "softmax") > 0.1


def test_ece_and_brier_by_hand() -> None:
    # sigmoid: bin [0.8667, 0.9333) holds p=0.9 twice with 1 positive -> |0.5 - 0.9|; bin [0.0667, 0.1333)
    # holds p=0.1 twice with no positive -> |0 - 0.1|; each bin weighs 1/2
    p, y = np.array([0.9, 0.9, 0.1, 0.1]), np.array([1, 0, 0, 0])
    assert expected_calibration_error(p, y, "sigmoid") == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)
    assert brier(p, y, "sigmoid") == pytest.approx((0.01 + 0.81 + 0.01 + 0.01) / 4)
    # p = 1.0 falls in the last bin; one bin = |mean(y) - mean(p)|
    assert expected_calibration_error(np.array([1.0, 1.0]), np.array([1, 0]), "sigmoid") == pytest.approx(0.5)
    assert expected_calibration_error(p, y, "sigmoid", bins=1) == pytest.approx(abs(0.25 - 0.5))
    # softmax: top-label confidence vs accuracy
    ps = np.array([[0.7, 0.2, 0.1], [0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    ys = np.array([0, 1, 2])
    assert expected_calibration_error(ps, ys, "softmax", bins=10) == pytest.approx(
        (2 / 3) * abs(0.5 - 0.7) + (1 / 3) * abs(1.0 - 0.8))
    assert brier(ps, ys, "softmax") == pytest.approx(((0.09 + 0.04 + 0.01) + (0.49 + 0.64 + 0.01)
                                                       + (0.01 + 0.01 + 0.04)) / 3)


def test_no_labels_gives_t_one_and_nan_metrics() -> None:
    z = np.random.default_rng(0).normal(size=(10, 4))
    none = np.full(10, -1)
    assert fit_temperature(z, none, "softmax") == 1.0
    assert fit_temperature(np.zeros((0, 4)), np.zeros(0, int), "softmax") == 1.0
    assert math.isnan(nll(z, none, "softmax", from_logits=True))
    assert math.isnan(expected_calibration_error(_probs(z, "softmax"), none, "softmax"))
    assert math.isnan(brier(_probs(z[:, 0], "sigmoid"), none, "sigmoid"))


def test_separable_data_hits_the_lower_bound() -> None:
    z = np.array([2.0, 3.0, -2.0, -1.0])
    assert fit_temperature(z, np.array([1, 1, 0, 0]), "sigmoid") == pytest.approx(T_BOUNDS[0], rel=1e-4)


def test_clear_errors() -> None:
    z = np.zeros((5, 3))
    with pytest.raises(ValueError, match="unknown kind 'softmx'"):
        fit_temperature(z, np.zeros(5, int), "softmx")
    with pytest.raises(ValueError, match=r"fit_temperature \(phase\): softmax scores have shape \(5, 3\) and "
                                         r"labels \(4,\); expected scores \(n, Q\)"):
        fit_temperature(z, np.zeros(4, int), "softmax", task="phase")
    with pytest.raises(ValueError, match=r"sigmoid scores have shape \(5, 3\) and labels \(5,\)"):
        nll(z, np.zeros(5, int), "sigmoid")
    with pytest.raises(ValueError, match=r"labels \[3\] are not class ids in \[0, 3\)"):
        nll(z, np.array([0, 1, 2, 3, -1]), "softmax", from_logits=True)
    with pytest.raises(ValueError, match="are not 0/1"):
        expected_calibration_error(np.full(3, 0.5), np.array([0, 1, 2]), "sigmoid")
    with pytest.raises(ValueError, match="probabilities must lie in"):
        expected_calibration_error(np.array([2.0, -3.0]), np.array([0, 1]), "sigmoid")
    with pytest.raises(ValueError, match="NaN"):
        fit_temperature(np.array([np.nan, 1.0]), np.array([0, 1]), "sigmoid")
    with pytest.raises(ValueError, match="bounds"):
        fit_temperature(np.zeros(2), np.array([0, 1]), "sigmoid", bounds=(0.0, 5.0))


# ---------------------------------------------------------------------------------------- ReadoutHeads
def _features(cfg: ModelConfig, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, cfg.num_patches, K, cfg.d_d, generator=g),
            torch.randn(n, cfg.num_patches, K, cfg.d_d, generator=g))


def _source(feats: tuple[torch.Tensor, torch.Tensor]):
    r_lr, r_rl = feats

    def source(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        idx = torch.from_numpy(np.asarray(rows))
        return r_lr[idx], r_rl[idx]

    return source


def _labels_from(heads: ReadoutHeads, feats, scale: float, seed: int = 0) -> dict[str, np.ndarray]:
    """Labels drawn from the heads' own outputs sharpened by ``scale``: the heads are off by T = 1/scale."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        out = {k: v.double().numpy() for k, v in heads(*feats).items()}
    labels: dict[str, np.ndarray] = {}
    for task in ("phase", "wrist"):
        p = _probs(scale * out[task], "softmax")
        u = rng.random(p.shape[:-1] + (1,))
        labels[task] = np.minimum((u > np.cumsum(p, -1)).sum(-1), p.shape[-1] - 1).astype(np.int64)
    for task in ("contact", "transition"):
        p = _probs(scale * out[task], "sigmoid")
        labels[task] = (rng.random(p.shape) < p).astype(np.int64)
    labels["force"] = np.full(out["force"].shape, 1.0, np.float32)
    return labels


def test_heads_temperature_api(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0)
    assert heads.temperatures() == {t: 1.0 for t in CALIBRATED_TASKS}
    assert CALIBRATED_TASKS == ("phase", "contact", "transition", "wrist")
    sd = heads.state_dict()
    for t in CALIBRATED_TASKS:
        assert sd[temperature_key(t)].shape == () and float(sd[temperature_key(t)]) == 1.0
    assert "temperature_force" not in sd and not any(p.shape == () for p in heads.parameters())
    x = _features(tiny, 3)
    with torch.no_grad():
        raw = heads(*x)
        heads.set_temperatures({"phase": 2.0, "contact": 0.5})
        cal = heads(*x)
    assert torch.allclose(cal["phase"], raw["phase"] / 2.0) and torch.allclose(cal["contact"], raw["contact"] * 2.0)
    for t in ("transition", "wrist", "force"):
        assert torch.equal(cal[t], raw[t])
    assert heads.temperatures() == {"phase": 2.0, "contact": 0.5, "transition": 1.0, "wrist": 1.0}
    assert heads.spec()["temperatures"] == heads.temperatures()
    with pytest.raises(ValueError, match="task 'force': a regression output has no temperature"):
        heads.set_temperatures({"force": 2.0})
    with pytest.raises(ValueError, match="task 'grip': not a task of these heads"):
        heads.set_temperatures({"grip": 2.0})
    with pytest.raises(ValueError, match="finite number > 0"):
        heads.set_temperatures({"wrist": 3.0, "phase": 0.0})
    assert heads.temperatures()["wrist"] == 1.0  # nothing changed by the failed call
    heads.reset_temperatures()
    assert set(heads.temperatures().values()) == {1.0}
    sub = ReadoutHeads(tiny, tiny.num_patches, K, tasks=("wrist", "force"))
    assert sub.temperatures() == {"wrist": 1.0} and sub.optional_state_keys() == ("temperature_wrist",)
    # training is unchanged: the temperature is a buffer, gradients flow to the heads only
    assert all(not n.startswith("temperature") for n, _ in heads.named_parameters())


def test_calibrate_real_tiny_heads_and_round_trips(tiny: ModelConfig, layout: HandLayout, tmp_path: Path) -> None:
    torch.manual_seed(0)
    heads = ReadoutHeads(tiny, tiny.num_patches, layout.num_regions, seed=0)
    with torch.no_grad():  # an untrained head is near-uniform; make its logits vary like a trained one's
        for t in CALIBRATED_TASKS:
            heads.heads[t].out.weight.mul_(40.0)
            heads.heads[t].out.bias.zero_()
    feats = _features(tiny, 600)
    src = _source(feats)
    labels = _labels_from(heads, feats, scale=0.4)  # labels noisier than the heads claim: over-confident
    labels["phase"][::7] = -1  # some missing
    probs_before = predict_module(heads, src, 600, batch_size=128)
    res = calibrate(heads, src, labels, 600, batch_size=128)
    assert set(res) == set(CALIBRATED_TASKS)
    temps = heads.temperatures()
    for t, r in res.items():
        assert set(r) >= {"temperature", "nll_before", "nll_after", "ece_before", "ece_after", "n"}
        assert r["fitted"] and not r["at_bound"] and r["temperature"] == temps[t], (t, r)
        assert r["temperature"] == pytest.approx(2.5, rel=0.35), (t, r)
        assert r["nll_after"] < r["nll_before"] and r["ece_after"] < r["ece_before"], (t, r)
    assert res["phase"]["n"] == int((labels["phase"] >= 0).sum())
    assert res["transition"]["n"] == labels["transition"].size  # both hands x all horizons pooled
    probs_after = predict_module(heads, src, 600, batch_size=128)
    for t in CALIBRATED_TASKS:
        assert not np.allclose(probs_after[t], probs_before[t])
    np.testing.assert_array_equal(probs_after["force"], probs_before["force"])
    # argmax unchanged: temperature scaling keeps the decisions
    np.testing.assert_array_equal(probs_after["phase"].argmax(-1), probs_before["phase"].argmax(-1))
    # raw_logits ignores (and restores) the temperatures
    raw = raw_logits(heads, src, 600, batch_size=64)
    assert heads.temperatures() == temps
    np.testing.assert_allclose(torch.softmax(torch.from_numpy(raw["phase"]), -1).numpy(), probs_before["phase"],
                               atol=1e-6)
    # calibration_metrics on the probabilities agrees with calibrate's numbers (same rows)
    before, after = calibration_metrics(probs_before, labels), calibration_metrics(probs_after, labels)
    assert set(after) == set(CALIBRATED_TASKS)
    for t in CALIBRATED_TASKS:
        assert after[t]["n"] == res[t]["n"]
        assert after[t]["ece"] == pytest.approx(res[t]["ece_after"], abs=1e-5)
        assert before[t]["nll"] == pytest.approx(res[t]["nll_before"], rel=1e-4)
        assert after[t]["nll"] < before[t]["nll"]

    # state dict round trip
    clone = ReadoutHeads(tiny, tiny.num_patches, layout.num_regions, seed=5)
    clone.load_state_dict(heads.state_dict(), strict=True)
    assert clone.temperatures() == temps
    # checkpoint round trip + Predictor
    model = BiViewTouch(tiny, layout)
    path = save_checkpoint(tmp_path / "cal.pt", model, layout, heads)
    ck = load_checkpoint(path)
    assert float(ck.heads["state_dict"]["temperature_phase"]) == pytest.approx(temps["phase"])
    assert build_heads(ck).temperatures() == temps
    assert Predictor.from_checkpoint(path).heads.temperatures() == temps


def test_calibrate_with_all_labels_missing(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0, tasks=("phase", "contact", "force"))
    heads.set_temperatures({"contact": 3.0})
    feats = _features(tiny, 20)
    labels = {"phase": np.full((20, 2), -1), "contact": np.full((20, 2), -1), "force": np.full((20, 2), -1.0)}
    res = calibrate(heads, _source(feats), labels, 20)
    assert heads.temperatures() == {"phase": 1.0, "contact": 1.0}
    for r in res.values():
        assert r["n"] == 0 and r["temperature"] == 1.0 and not r["fitted"] and math.isnan(r["ece_after"])
    m = calibration_metrics(predict_module(heads, _source(feats), 20), labels)
    assert set(m) == {"phase", "contact"} and m["phase"]["n"] == 0 and math.isnan(m["phase"]["ece"])


def test_calibrate_errors(tiny: ModelConfig) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, K, seed=0, tasks=("phase", "wrist"))
    feats = _features(tiny, 8)
    with pytest.raises(ValueError, match=r"task 'phase': labels have shape \(8,\) but the outputs \(8, 2, 6\) "
                                         r"need labels of shape \(8, 2\)"):
        calibrate(heads, _source(feats), {"phase": np.zeros(8, int), "wrist": np.zeros(8, int)}, 8)
    with pytest.raises(ValueError, match="no labels for task 'wrist'"):
        calibrate(heads, _source(feats), {"phase": np.zeros((8, 2), int)}, 8)
    with pytest.raises(ValueError, match=r"\['contact'\] are not classification tasks of this module"):
        calibrate(heads, _source(feats), {}, 8, tasks=("contact",))
    with pytest.raises(ValueError, match=r"task 'wrist'.*labels have shape \(3,\)"):
        calibration_metrics({"wrist": np.full((8, 4), 0.25)}, {"wrist": np.zeros(3, int)})


# ---------------------------------------------------------------------------------------- old files
def _strip_temperatures(src: Path, dst: Path) -> Path:
    blob = torch.load(src, map_location="cpu", weights_only=True)
    blob["heads"]["state_dict"] = {k: v for k, v in blob["heads"]["state_dict"].items()
                                   if not k.startswith("temperature_")}
    blob.pop("reference", None)  # computed with the temperatures; files from before calibration had none
    torch.save(blob, dst)
    return dst


def test_old_state_dict_and_checkpoint_load_with_t_one(tiny: ModelConfig, layout: HandLayout,
                                                       tmp_path: Path) -> None:
    heads = ReadoutHeads(tiny, tiny.num_patches, layout.num_regions, seed=0)
    old = {k: v for k, v in heads.state_dict().items() if not k.startswith("temperature_")}
    target = ReadoutHeads(tiny, tiny.num_patches, layout.num_regions, seed=1)
    target.set_temperatures({"phase": 4.0})
    target.load_state_dict(old, strict=True)  # an old head file: strict load still works, T back to 1
    assert set(target.temperatures().values()) == {1.0}
    # strictness is kept for every other key
    with pytest.raises(RuntimeError, match="force_std"):
        target.load_state_dict({k: v for k, v in old.items() if k != "force_std"}, strict=True)
    with pytest.raises(RuntimeError, match="Unexpected"):
        target.load_state_dict({**heads.state_dict(), "temperature_grip": torch.ones(())}, strict=True)
    with pytest.raises(RuntimeError, match="temperature must be a finite number > 0"):
        target.load_state_dict({**heads.state_dict(), "temperature_wrist": torch.tensor(-1.0)}, strict=True)

    heads.set_temperatures({"wrist": 2.0})
    model = BiViewTouch(tiny, layout)
    new = save_checkpoint(tmp_path / "new.pt", model, layout, heads)
    oldp = _strip_temperatures(new, tmp_path / "old.pt")
    built = build_heads(load_checkpoint(oldp))
    assert set(built.temperatures().values()) == {1.0}
    # other keys still strict at the checkpoint level
    blob = torch.load(oldp, map_location="cpu", weights_only=True)
    del blob["heads"]["state_dict"]["force_mean"]
    torch.save(blob, tmp_path / "broken.pt")
    with pytest.raises(CheckpointError, match=r"heads weights do not match.*missing \['force_mean'\]"):
        build_heads(load_checkpoint(tmp_path / "broken.pt"))
    blob["heads"]["state_dict"]["force_mean"] = torch.zeros(())
    blob["heads"]["state_dict"]["temperature_phase"] = torch.ones(3)
    torch.save(blob, tmp_path / "badshape.pt")
    with pytest.raises(CheckpointError, match="shape mismatch.*temperature_phase"):
        build_heads(load_checkpoint(tmp_path / "badshape.pt"))


def test_shipped_checkpoint_without_temperatures_is_unchanged(tmp_path: Path) -> None:
    shipped = model_path("biview_small.pt")
    old = _strip_temperatures(shipped, tmp_path / "biview_small_old.pt")  # as shipped before calibration
    pred = Predictor.from_checkpoint(old)
    assert set(pred.heads.temperatures().values()) == {1.0}
    assert Predictor.from_checkpoint(shipped).heads.temperatures().keys() == set(CALIBRATED_TASKS)
    rng = np.random.default_rng(0)
    n = pred.num_taxels
    left, right = rng.random((2, pred.window, n), dtype=np.float32), rng.random((2, pred.window, n), dtype=np.float32)
    got = pred.predict_batch(left, right)
    # reference: the heads' own sub-modules without any temperature (the pre-calibration forward)
    h = pred.heads
    with torch.no_grad():
        r_lr, r_rl = pred.model.features(torch.from_numpy(left), torch.from_numpy(right))
        tokens = torch.stack((r_lr, r_rl), dim=1).flatten(1, 3)
        ref = probabilities({t: h.heads[t](tokens).view(2, *h.output_shape(t)) for t in CALIBRATED_TASKS})
    np.testing.assert_array_equal(got.phase_probs, ref["phase"].numpy())
    np.testing.assert_array_equal(got.contact_prob, ref["contact"].numpy())
    np.testing.assert_array_equal(got.transition_probs, ref["transition"].numpy())
    np.testing.assert_array_equal(got.wrist_motion_probs, ref["wrist"].numpy())
