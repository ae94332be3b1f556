"""Checkpoint round trip and the Predictor API, including every bad-input case (tiny config, real torch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.vocab import PHASE_CLASSES, WRIST_CLASSES
from biview_touch_ros.model import BiViewTouch, ModelConfig
from biview_touch_ros.model.heads import ReadoutHeads
from biview_touch_ros.serving.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from biview_touch_ros.serving.inference import InputError, Predictor, prediction_names


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory, layout) -> Path:
    torch.manual_seed(3)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.2), torch.full((layout.num_taxels,), 0.5))
    heads = ReadoutHeads(cfg, cfg.num_patches, layout.num_regions)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", model, layout, heads,
                           provenance={"command": "test"})


def _windows(n: int, seed: int = 0, c: int = 290) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.random((n, 60, c), dtype=np.float32), rng.random((n, 60, c), dtype=np.float32))


def test_round_trip_is_bit_exact(tiny_ckpt: Path, layout: HandLayout) -> None:
    a = Predictor.from_checkpoint(tiny_ckpt)
    b = Predictor.from_checkpoint(tiny_ckpt)
    left, right = _windows(3)
    pa, pb = a.predict_batch(left, right), b.predict_batch(left, right)
    for field in ("phase_probs", "contact_prob", "transition_probs", "force", "wrist_motion_probs"):
        assert np.array_equal(getattr(pa, field), getattr(pb, field)), field
    # loaded weights equal the saved ones, input stats included
    ck = load_checkpoint(tiny_ckpt)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, ck.model_state[k]), k
    assert torch.allclose(a.model.input_mean, torch.full((290,), 0.2))
    assert ck.provenance["command"] == "test"


def test_prediction_contents(tiny_ckpt: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    left, right = _windows(2, seed=1)
    batch = pred.predict_batch(left, right, batch_size=1)
    assert batch.phase_probs.shape == (2, 2, len(PHASE_CLASSES))
    assert batch.transition_probs.shape == (2, 2, 4)
    assert batch.wrist_motion_probs.shape == (2, len(WRIST_CLASSES))
    np.testing.assert_allclose(batch.phase_probs.sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(batch.wrist_motion_probs.sum(-1), 1.0, atol=1e-5)
    assert ((batch.contact_prob >= 0) & (batch.contact_prob <= 1)).all()
    one = pred.predict(left[1], right[1])
    np.testing.assert_allclose(one.left.phase_probs, batch[1].left.phase_probs, atol=1e-5)
    names = [n for n, _ in one.named_values()]
    assert names == prediction_names((100, 250, 500, 1000))
    assert names[:7] == [f"left/phase/{c}" for c in PHASE_CLASSES] + ["left/contact"]
    assert "right/transition/500ms" in names and names[-1] == "wrist/bilateral"
    assert one.left.phase in PHASE_CLASSES and one.wrist_motion in WRIST_CLASSES


def test_bf16_predictor_matches_fp32(tiny_ckpt: Path) -> None:
    f32 = Predictor.from_checkpoint(tiny_ckpt, dtype="float32")
    b16 = Predictor.from_checkpoint(tiny_ckpt, dtype="bfloat16")
    left, right = _windows(2, seed=2)
    a, b = f32.predict_batch(left, right), b16.predict_batch(left, right)
    assert np.isfinite(b.phase_probs).all()
    np.testing.assert_allclose(a.phase_probs, b.phase_probs, atol=0.1)


def test_bad_windows_are_clear_errors(tiny_ckpt: Path) -> None:
    pred = Predictor.from_checkpoint(tiny_ckpt)
    left, right = _windows(1)
    with pytest.raises(InputError, match=r"left: window has shape \(59, 290\), expected \(60, 290\)"):
        pred.predict(left[0, :59], right[0])
    with pytest.raises(InputError, match=r"right: window has shape \(60, 289\)"):
        pred.predict(left[0], right[0, :, :289])
    bad = right[0].copy()
    bad[7, 11] = np.nan
    with pytest.raises(InputError, match=r"right: 1 non-finite value\(s\).*\(7, 11\)"):
        pred.predict(left[0], bad)
    bad[7, 11] = np.inf
    with pytest.raises(InputError, match="non-finite"):
        pred.predict_batch(left, bad[None])
    with pytest.raises(InputError, match="expected float32"):
        pred.predict(left[0].astype(np.int32), right[0])
    with pytest.raises(InputError, match="expected a numpy array"):
        pred.predict([[0.0]], right[0])
    with pytest.raises(InputError, match="left has 1 windows but right has 2"):
        pred.predict_batch(left, np.concatenate([right, right]))


def test_bad_checkpoint_files(tmp_path: Path, tiny_ckpt: Path, layout: HandLayout) -> None:
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        Predictor.from_checkpoint(tmp_path / "missing.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(tiny_ckpt.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"trunc\.pt: not a loadable checkpoint \(5000 bytes"):
        Predictor.from_checkpoint(trunc)
    txt = tmp_path / "notes.pt"
    txt.write_text("hello")
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        Predictor.from_checkpoint(txt)
    other = tmp_path / "tensor.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a BiView-Touch checkpoint"):
        Predictor.from_checkpoint(other)


class _Payload:
    """Pickles to a call of os.getcwd: what a malicious file would run with unsafe loading (harmless here)."""

    def __reduce__(self):
        import os
        return (os.getcwd, ())


def test_unloadable_checkpoints_never_suggest_unsafe_loading(tmp_path: Path, tiny_ckpt: Path) -> None:
    """torch advises retrying with weights_only=False (or allow-listing globals); the errors must not pass that on."""
    import pickle

    blob = torch.load(tiny_ckpt, weights_only=True)
    blob["provenance"]["payload"] = _Payload()
    evil = tmp_path / "evil.pt"
    torch.save(blob, evil)
    plain = tmp_path / "plain.pt"
    plain.write_bytes(pickle.dumps(_Payload(), protocol=2))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x95" + bytes(range(64)))
    other = tmp_path / "object.pt"
    torch.save({"format": "biview_touch_checkpoint", "x": Path("/tmp")}, other)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(tiny_ckpt.read_bytes()[:5000])
    for path, why in ((evil, r"refers to Python code \(posix\.getcwd\).*may be malicious"),
                      (plain, r"refers to Python code \(posix\.getcwd\)"),  # a bare pickle, no torch zip
                      (junk, "not a torch checkpoint"),
                      (other, r"refers to Python code \(pathlib\.\w*Path\)"),
                      (trunc, "truncated, corrupt or not a torch file")):
        pattern = rf"{path.name}: not a loadable checkpoint \(\d+ bytes\): .*{why}"
        with pytest.raises(CheckpointError, match=pattern) as err:
            Predictor.from_checkpoint(path)
        msg = str(err.value)
        assert "weights_only" not in msg and "safe_globals" not in msg and "trusted source" not in msg, msg
        assert err.value.__cause__ is None and err.value.__suppress_context__  # no chained torch advice either


def test_checkpoint_records_the_training_frame_rate(tmp_path: Path, tiny_ckpt: Path, layout: HandLayout) -> None:
    # older checkpoints (no recorded rate): the model config's heads.rate_hz
    old = load_checkpoint(tiny_ckpt)
    assert (old.frame_rate_hz, old.frame_rate_recorded) == (old.config.heads.rate_hz, False) == (60.0, False)
    assert Predictor.from_checkpoint(tiny_ckpt).frame_rate_hz == 60.0
    model = BiViewTouch(old.config, layout)
    heads = ReadoutHeads(old.config, old.config.num_patches, layout.num_regions)
    path = save_checkpoint(tmp_path / "rate.pt", model, layout, heads, frame_rate_hz=100.0)
    ck = load_checkpoint(path)
    assert (ck.frame_rate_hz, ck.frame_rate_recorded) == (100.0, True)
    pred = Predictor.from_checkpoint(path)
    assert pred.frame_rate_hz == 100.0
    assert Predictor(pred.model, pred.heads, layout).frame_rate_hz == 60.0  # built directly: the config's rate
    with pytest.raises(ValueError, match="frame rate must be a finite number of Hz > 0"):
        save_checkpoint(tmp_path / "bad.pt", model, layout, heads, frame_rate_hz=0.0)
    blob = torch.load(path, weights_only=True)
    blob["frame_rate_hz"] = "fast"
    torch.save(blob, tmp_path / "bad_rate.pt")
    with pytest.raises(CheckpointError, match=r"bad_rate\.pt: invalid checkpoint: frame_rate_hz"):
        load_checkpoint(tmp_path / "bad_rate.pt")


def test_checkpoint_for_other_layout_or_config(tmp_path: Path, tiny_ckpt: Path, layout: HandLayout) -> None:
    doc = yaml.safe_load(config_path("hand_layout.yaml").read_text())
    doc["coordinates"][0] = [0.5, 0.5]
    moved = HandLayout.from_dict(doc, source="moved.yaml")
    with pytest.raises(CheckpointError, match="fingerprint .* does not match"):
        Predictor.from_checkpoint(tiny_ckpt, layout=moved)
    small = {"name": "toy", "num_taxels": 4, "regions": [{"name": "a", "taxels": "0-3"}],
             "coordinates": [[0, 0]] * 4, "functional_groups": {"a": ["a"]}}
    with pytest.raises(CheckpointError, match="layout with 290 taxels / 11 regions"):
        Predictor.from_checkpoint(tiny_ckpt, layout=HandLayout.from_dict(small))
    # weights of the tiny config under a file claiming another width
    blob = torch.load(tiny_ckpt, weights_only=True)
    blob["model_config"]["d_e"] = 24
    lie = tmp_path / "lie.pt"
    torch.save(blob, lie)
    with pytest.raises(CheckpointError, match="weights do not match the config"):
        Predictor.from_checkpoint(lie)
    blob = torch.load(tiny_ckpt, weights_only=True)
    blob["heads"] = None
    nohead = tmp_path / "nohead.pt"
    torch.save(blob, nohead)
    with pytest.raises(CheckpointError, match="has no readout heads"):
        Predictor.from_checkpoint(nohead)
    blob = torch.load(tiny_ckpt, weights_only=True)
    blob["model_config"]["decoder"] = "magic"
    badcfg = tmp_path / "badcfg.pt"
    torch.save(blob, badcfg)
    with pytest.raises(CheckpointError, match="invalid model config"):
        Predictor.from_checkpoint(badcfg)


def test_shipped_model_loads_by_default() -> None:
    """The Predictor's default checkpoint is the committed models/biview_small.pt (small config)."""
    pred = Predictor.from_checkpoint()
    assert pred.cfg.name == "small"
    assert "biview_small.pt" in pred.model_id
    left, right = _windows(1, seed=4)
    p = pred.predict(left[0], right[0])
    assert np.isfinite(p.values()).all()
    # read-only (memory-mapped) windows are accepted without copying warnings turning into errors
    left.setflags(write=False)
    np.testing.assert_allclose(pred.predict(left[0], right[0]).values(), p.values(), atol=1e-6)
