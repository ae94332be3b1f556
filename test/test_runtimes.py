"""Inference runtimes behind the Predictor: numerical checks, ``auto``, the disk cache, reference windows
(tiny config, real torch, real OpenVINO)."""

from __future__ import annotations

import importlib.util
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_models import tiny_frozen

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.serving import runtimes
from biview_touch_ros.serving.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from biview_touch_ros.serving.frozen import OUTPUT_NAMES, FrozenBiView, output_kind
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.serving.reference import (
    Reference,
    compute_reference,
    default_window_index,
    derived_reference,
)
from biview_touch_ros.serving.reference_embedding import embed_reference
from biview_touch_ros.serving.runtime_settings import RUNTIME_CHOICES, RuntimeSettings
from biview_touch_ros.serving.runtimes import (
    CONVERSIONS,
    RuntimeCheckError,
    build_runtime,
    check_runtime,
    prepare_runtime,
    resolve_cache_root,
)

HAS_OPENVINO = importlib.util.find_spec("openvino") is not None
needs_openvino = pytest.mark.skipif(not HAS_OPENVINO, reason="openvino is not importable in this venv")
SETTINGS = RuntimeSettings.load()
BATCH = 3
#: probability perturbation of the injected runtime (far beyond every fp32 tolerance)
PERTURBATION = 0.1


_frozen = tiny_frozen  # tiny-config FrozenBiView (test/tiny_models.py)


def _save(path: Path, frozen: FrozenBiView, layout: HandLayout, reference: Reference | None) -> Path:
    return save_checkpoint(path, frozen.model, layout, frozen.heads, provenance={"command": "test"},
                           reference=reference)


def _windows(n: int, seed: int = 0, c: int = 290) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, 60, c), dtype=np.float32), rng.random((n, 60, c), dtype=np.float32)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, layout) -> dict[str, Path]:
    """``a``: with a stored reference window; ``b``: other weights, no reference (derived at load)."""
    d = tmp_path_factory.mktemp("rt_ckpt")
    a = _frozen(layout, 3)
    left, right = _windows(1, seed=9)
    ref = compute_reference(a, left[0], right[0], "test window (seed 9)")
    return {"a": _save(d / "a.pt", a, layout, ref), "b": _save(d / "b.pt", _frozen(layout, 4), layout, None)}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("rt_cache")


@pytest.fixture(scope="module")
def eager(ckpts) -> Predictor:
    return Predictor.from_checkpoint(ckpts["a"])


class Perturbed(runtimes.Runtime):
    """A runtime whose phase probabilities are off by :data:`PERTURBATION` (what auto must refuse)."""

    def __init__(self, inner: runtimes.Runtime) -> None:
        super().__init__(inner.dtype, inner.device)
        self.name, self.inner = inner.name, inner
        self.prepare_seconds, self.cache_hit = inner.prepare_seconds, inner.cache_hit
        self.cache_entry = inner.cache_entry

    def __call__(self, left, right):
        out = list(self.inner(left, right))
        out[OUTPUT_NAMES.index("phase")] = out[OUTPUT_NAMES.index("phase")] + PERTURBATION
        return tuple(out)


def _perturb(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    real = runtimes.BUILDERS[name]
    monkeypatch.setitem(runtimes.BUILDERS, name, lambda frozen, **kw: Perturbed(real(frozen, **kw)))


def _assert_close(a, b, tolerance) -> None:
    for field, out in (("phase_probs", "phase"), ("contact_prob", "contact"), ("transition_probs", "transition"),
                       ("force", "force"), ("wrist_motion_probs", "wrist")):
        diff = float(np.abs(getattr(a, field) - getattr(b, field)).max())
        tol = getattr(tolerance, output_kind(out))
        assert diff <= tol, f"{field}: {diff} > {tol}"


# ----------------------------------------------------------------------------- settings / API
def test_runtime_choices_agree_with_the_node_parameter_table() -> None:
    from biview_touch_ros.stream.settings import INFERENCE_NODE_TABLE, NodeSettings

    assert INFERENCE_NODE_TABLE["runtime"].choices == RUNTIME_CHOICES
    params = NodeSettings.load().parameters("inference_node")
    assert params["runtime"] == "torch" and params["runtime_cache_dir"] == ""  # existing behaviour by default
    assert {c.runtime for c in SETTINGS.auto.candidates} <= set(runtimes.RUNTIME_NAMES)


def test_predictor_exposes_its_runtime_and_check(ckpts, eager: Predictor, layout: HandLayout) -> None:
    assert eager.runtime_name == "torch" and eager.dtype == torch.float32
    assert eager.runtime_check is not None and eager.runtime_check.passed
    assert set(eager.max_abs_diff) == set(OUTPUT_NAMES) and max(eager.max_abs_diff.values()) <= 1e-6
    assert eager.reference is not None and eager.reference.stored and "test window" in eager.reference.source
    direct = Predictor(eager.model, eager.heads, layout)  # existing callers: eager torch, unchecked
    assert direct.runtime_name == "torch" and direct.runtime_check is None
    left, right = _windows(2, seed=1)
    np.testing.assert_array_equal(direct.predict_batch(left, right).phase_probs,
                                  eager.predict_batch(left, right).phase_probs)
    with pytest.raises(runtimes.RuntimeBuildError, match="unknown runtime 'tensorrt'"):
        Predictor.from_checkpoint(ckpts["a"], runtime="tensorrt")


# ----------------------------------------------------------------------------- every runtime vs eager fp32
@pytest.mark.parametrize(("name", "dtype"), [
    ("torch", "float32"), ("torch", "bfloat16"),
    pytest.param("openvino", "float32", marks=needs_openvino),
    pytest.param("openvino", "bfloat16", marks=needs_openvino),
])
def test_every_runtime_reproduces_eager_fp32(name: str, dtype: str, ckpts, cache: Path, eager: Predictor) -> None:
    pred = Predictor.from_checkpoint(ckpts["a"], runtime=name, dtype=dtype, cache_dir=cache, threads=1)
    assert (pred.runtime_name, pred.runtime.dtype) == (name, dtype)
    tol = SETTINGS.tolerance(name, dtype)
    check = pred.runtime_check
    assert check.passed and set(check.max_abs_diff) == set(OUTPUT_NAMES)
    assert all(check.tolerance[n] == getattr(tol, output_kind(n)) for n in OUTPUT_NAMES)
    left, right = _windows(BATCH, seed=2)
    _assert_close(pred.predict_batch(left, right), eager.predict_batch(left, right), tol)  # dynamic batch
    one = pred.predict(left[1], right[1])
    np.testing.assert_allclose(one.values(), eager.predict(left[1], right[1]).values(),
                               atol=max(tol.probability, tol.force_n))
    pred.warmup(1)


@pytest.mark.slow
def test_torch_compile_reproduces_eager_fp32_and_caches_in_its_entry(ckpts, eager: Predictor, request,
                                                                   tmp_path: Path) -> None:
    """One compilation (batch 1, the node's path): minutes on a small CPU (cold), so one test only. The cache
    is pytest's own (``.pytest_cache``), kept between runs: a rerun reuses inductor's compiled kernels."""
    from torch._dynamo.utils import counters

    store = getattr(request.config, "cache", None)  # absent under -p no:cacheprovider: a cold tmp cache then
    cache = Path(store.mkdir("biview_runtime_cache")) if store is not None else tmp_path / "runtime_cache"
    pred = Predictor.from_checkpoint(ckpts["a"], runtime="torch-compile", dtype="auto", cache_dir=cache)
    rt = pred.runtime
    graphs = counters["stats"]["unique_graphs"]
    assert pred.runtime_name == "torch-compile" and rt.dtype == runtimes.resolve_runtime_dtype("torch-compile", "auto")
    assert pred.runtime_check.passed, pred.runtime_check.failures()
    tol = SETTINGS.tolerance("torch-compile", rt.dtype)
    left, right = _windows(1, seed=5)
    np.testing.assert_allclose(pred.predict(left[0], right[0]).values(), eager.predict(left[0], right[0]).values(),
                               atol=max(tol.probability, tol.force_n))
    pred.predict(left[0], left[0])  # one array as both hands
    pred.warmup(1)
    assert counters["stats"]["unique_graphs"] == graphs, "a batch-1 call after configure recompiled"
    entry = rt.cache_entry
    assert entry is not None and entry.parent.parent == cache and (entry / runtimes.KEY_FILE).is_file()
    assert any(p.is_file() for p in entry.rglob("*") if p.name != runtimes.KEY_FILE)  # inductor wrote there
    import json

    recorded = json.loads((entry / runtimes.KEY_FILE).read_text())["files"]  # and its files are in the key record
    assert recorded and all((entry / rel).is_file() for rel in recorded)
    tc, rc = SETTINGS.torch_compile, runtimes.RuntimeCache(cache)
    key = rc.key("torch-compile", rt.dtype, FrozenBiView(*_model_heads(load_checkpoint(ckpts["a"]))),
                 {"mode": tc.mode, "freezing": tc.freezing, "device": "cpu"})
    assert rc.open(key) == entry  # the entry passes its verification as it is (nothing removed)
    assert json.loads((entry / runtimes.KEY_FILE).read_text())["files"] == recorded


# ----------------------------------------------------------------------------- auto
@needs_openvino
def test_auto_refuses_a_disagreeing_runtime_and_picks_among_the_passing(ckpts, cache: Path, monkeypatch,
                                                                        caplog) -> None:
    _perturb(monkeypatch, "openvino")
    caplog.set_level(logging.WARNING, logger="biview_touch.runtimes")
    pred = Predictor.from_checkpoint(ckpts["a"], runtime="auto", dtype="float32", cache_dir=cache)
    assert pred.runtime_name == "torch" and pred.requested_runtime == "auto"
    by_name = {c.runtime: c for c in pred.selection.candidates}
    assert set(by_name) == {"openvino", "torch"}
    refused = by_name["openvino"]
    assert not refused.chosen and refused.latency_ms is None
    assert refused.check.max_abs_diff["phase"] >= PERTURBATION * 0.99
    msg = refused.error
    for needle in ("runtime 'openvino' (float32)", "output 'phase'", "0.1", "tolerance 0.0001",
                   "tolerances.openvino.float32.probability"):
        assert needle in msg, (needle, msg)
    assert any("candidate refused" in r.message and "output 'phase'" in r.message for r in caplog.records)
    assert by_name["torch"].chosen and by_name["torch"].latency_ms > 0


@needs_openvino
def test_auto_picks_the_fastest_passing_candidate(ckpts, cache: Path) -> None:
    pred = Predictor.from_checkpoint(ckpts["a"], runtime="auto", dtype="auto", cache_dir=cache)
    cands = pred.selection.candidates
    assert all(c.error is None and c.check.passed for c in cands)
    chosen = [c for c in cands if c.chosen]
    assert len(chosen) == 1 and chosen[0].latency_ms == min(c.latency_ms for c in cands)
    assert pred.runtime_name == chosen[0].runtime and pred.runtime.dtype == chosen[0].dtype


def test_auto_with_every_candidate_refused_is_an_error(ckpts, cache: Path, monkeypatch) -> None:
    _perturb(monkeypatch, "torch")
    only_torch = SETTINGS.replace(auto=SETTINGS.auto.replace(candidates=({"runtime": "torch", "dtype": "float32"},)))
    with pytest.raises(RuntimeCheckError, match=r"runtime auto: no candidate passed .*torch \(float32\): refused"):
        Predictor.from_checkpoint(ckpts["a"], runtime="auto", cache_dir=cache, settings=only_torch)


@needs_openvino
def test_an_explicit_runtime_that_fails_the_check_is_refused(ckpts, cache: Path, monkeypatch) -> None:
    _perturb(monkeypatch, "openvino")
    with pytest.raises(RuntimeCheckError) as err:
        Predictor.from_checkpoint(ckpts["a"], runtime="openvino", dtype="float32", cache_dir=cache)
    msg = str(err.value)
    assert "runtime 'openvino' (float32): output 'phase' differs from eager fp32 on the reference window by 0.1" in msg
    assert "above its tolerance 0.0001" in msg and "runtimes.yaml tolerances.openvino.float32.probability" in msg
    assert "test window (seed 9) (stored)" in msg


def test_check_runtime_names_every_output_beyond_tolerance(ckpts) -> None:
    ck = load_checkpoint(ckpts["a"])
    frozen = FrozenBiView(*_model_heads(ck))
    rt = build_runtime("torch", frozen, dtype="float32")
    assert check_runtime(rt, ck.reference, SETTINGS).passed
    bad = check_runtime(lambda l, r: tuple(o + 1.0 for o in rt(l, r)), ck.reference, SETTINGS, name="torch",
                        dtype="float32")
    assert len(bad.failures()) == len(OUTPUT_NAMES) and not bad.passed
    nan = check_runtime(lambda l, r: tuple(o * math.nan for o in rt(l, r)), ck.reference, SETTINGS, name="torch",
                        dtype="float32")
    assert all(math.isinf(v) for v in nan.max_abs_diff.values()) and not nan.passed


def _model_heads(ck):
    from biview_touch_ros.serving.checkpoint import build_heads, build_model

    return build_model(ck, HandLayout.default()), build_heads(ck)


# ----------------------------------------------------------------------------- disk cache
@needs_openvino
def test_cache_is_reused_for_the_same_checkpoint_and_invalidated_by_another(ckpts, cache: Path) -> None:
    first = Predictor.from_checkpoint(ckpts["a"], runtime="openvino", dtype="float32", cache_dir=cache)
    before = CONVERSIONS["openvino"]
    again = Predictor.from_checkpoint(ckpts["a"], runtime="openvino", dtype="float32", cache_dir=cache)
    assert CONVERSIONS["openvino"] == before, "the same checkpoint was converted again"
    assert again.runtime.cache_hit and again.runtime.cache_entry == first.runtime.cache_entry
    assert (again.runtime.cache_entry / runtimes.IR_FILE).is_file()
    other = Predictor.from_checkpoint(ckpts["b"], runtime="openvino", dtype="float32", cache_dir=cache)
    assert CONVERSIONS["openvino"] == before + 1, "another checkpoint reused the cached conversion"
    assert not other.runtime.cache_hit and other.runtime.cache_entry != first.runtime.cache_entry
    key_a = first.runtime.cache_entry.joinpath(runtimes.KEY_FILE).read_text()
    key_b = other.runtime.cache_entry.joinpath(runtimes.KEY_FILE).read_text()
    assert key_a != key_b and '"runtime_version"' in key_a and '"cpu"' in key_a and '"weights"' in key_a
    left, right = _windows(2, seed=3)
    assert not np.allclose(first.predict_batch(left, right).phase_probs, other.predict_batch(left, right).phase_probs)


def test_cache_root_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(runtimes.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert resolve_cache_root(None, SETTINGS) == tmp_path / "xdg" / "biview_touch_ros"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert resolve_cache_root("", None) == Path.home() / ".cache" / "biview_touch_ros"
    assert resolve_cache_root(None, SETTINGS.replace(cache_dir=str(tmp_path / "yaml"))) == tmp_path / "yaml"
    monkeypatch.setenv(runtimes.CACHE_ENV, str(tmp_path / "env"))
    assert resolve_cache_root(None, SETTINGS.replace(cache_dir=str(tmp_path / "yaml"))) == tmp_path / "env"
    assert resolve_cache_root(tmp_path / "explicit", SETTINGS) == tmp_path / "explicit"


def test_weights_fingerprint_tracks_every_tensor(layout: HandLayout) -> None:
    a = _frozen(layout, 3)
    fp = runtimes.weights_fingerprint(a)
    assert fp == runtimes.weights_fingerprint(_frozen(layout, 3))
    a.heads.set_temperatures({"phase": 2.0})  # a buffer, not a parameter: still a different model
    assert runtimes.weights_fingerprint(a) != fp


# ----------------------------------------------------------------------------- reference windows
def test_reference_round_trip_and_derived_reference(ckpts, layout: HandLayout, tmp_path: Path, caplog) -> None:
    ck = load_checkpoint(ckpts["a"])
    assert ck.reference is not None and ck.reference.stored and ck.reference.source == "test window (seed 9)"
    assert tuple(ck.reference.left.shape) == (1, 60, 290)
    assert tuple(ck.reference.outputs["transition"].shape) == (1, 2, 4)
    old = load_checkpoint(ckpts["b"])
    assert old.reference is None
    frozen = FrozenBiView(*_model_heads(old))
    d1, d2 = derived_reference(frozen), derived_reference(frozen)
    assert not d1.stored and "input statistics" in d1.source
    assert torch.equal(d1.left, d2.left) and all(torch.equal(d1.outputs[n], d2.outputs[n]) for n in OUTPUT_NAMES)
    assert not torch.equal(d1.left, d1.right)
    caplog.set_level(logging.INFO, logger="biview_touch.inference")
    pred = Predictor.from_checkpoint(ckpts["b"])
    assert not pred.reference.stored
    assert any("has no reference window" in r.message and "input statistics" in r.message for r in caplog.records)
    with pytest.raises(ValueError, match="a reference window needs readout heads"):
        save_checkpoint(tmp_path / "x.pt", frozen.model, layout, None, reference=d1)


def test_embed_reference_changes_nothing_else(ckpts, tmp_path: Path) -> None:
    out = tmp_path / "with_ref.pt"
    ref = embed_reference(ckpts["b"], out)
    assert ref.stored and "input statistics" in ref.source
    before = torch.load(ckpts["b"], weights_only=True)
    after = torch.load(out, weights_only=True)
    assert set(after) == set(before) | {"reference"}
    for k, v in before["model"].items():
        assert torch.equal(v, after["model"][k]), k
    for k, v in before["heads"]["state_dict"].items():
        assert torch.equal(v, after["heads"]["state_dict"][k]), k
    assert after["provenance"] == before["provenance"] and after["model_config"] == before["model_config"]
    pred = Predictor.from_checkpoint(out)
    assert pred.reference.stored and pred.runtime_check.passed


def test_default_window_index_prefers_unsaturated_outputs(ckpts) -> None:
    frozen = FrozenBiView(*_model_heads(load_checkpoint(ckpts["a"])))

    class Cache:  # what default_window_index reads of a WindowCache
        left, right = _windows(5, seed=11)
        left[2] = right[2] = 0.2  # the input mean: the model's least extreme inputs

        def __len__(self) -> int:
            return 5

        def split_indices(self, split: str) -> np.ndarray:
            return np.array([0, 2, 4])

    idx = default_window_index(Cache(), frozen)
    assert idx in (0, 2, 4)


def _bad_reference(path: Path, tmp_path: Path, name: str, change) -> Path:
    blob = torch.load(path, weights_only=True)
    change(blob)
    out = tmp_path / f"{name}.pt"
    torch.save(blob, out)
    return out


@pytest.mark.parametrize(("name", "change", "message"), [
    ("short_window", lambda b: b["reference"].__setitem__("left", b["reference"]["left"][:, :59]),
     r"reference\.left: expected a float32 tensor of shape \(1, 60, 290\), got torch\.float32 \(1, 59, 290\)"),
    ("float64", lambda b: b["reference"].__setitem__("right", b["reference"]["right"].double()),
     r"reference\.right: expected a float32 tensor .* got torch\.float64"),
    ("nan", lambda b: b["reference"]["left"].__setitem__((0, 3, 7), float("nan")),
     r"reference\.left: 1 non-finite value"),
    ("no_force", lambda b: b["reference"]["outputs"].pop("force"),
     r"reference\.outputs: expected exactly the outputs \['phase', 'contact', 'transition', 'force', 'wrist'\]"),
    ("prob_above_one", lambda b: b["reference"]["outputs"].__setitem__("contact", torch.full((1, 2), 1.5)),
     r"reference\.outputs\.contact: probabilities outside \[0, 1\]"),
    ("wrong_horizons", lambda b: b["reference"]["outputs"].__setitem__("transition", torch.zeros(1, 2, 3)),
     r"reference\.outputs\.transition: expected a float32 tensor of shape \(1, 2, 4\)"),
    ("version", lambda b: b["reference"].__setitem__("version", 2), r"reference\.version: 2, this package reads 1"),
    ("not_a_mapping", lambda b: b.__setitem__("reference", [1, 2]), r"reference: expected a mapping"),
    ("missing_key", lambda b: b["reference"].pop("outputs"), r"reference: missing key\(s\) \['outputs'\]"),
    ("no_heads", lambda b: b.__setitem__("heads", None), r"the checkpoint has a reference but no readout heads"),
])
def test_a_bad_reference_field_is_refused(name: str, change, message: str, ckpts, tmp_path: Path) -> None:
    bad = _bad_reference(ckpts["a"], tmp_path, name, change)
    with pytest.raises(CheckpointError, match=rf"{name}\.pt: invalid reference window: {message}"):
        load_checkpoint(bad)


# ----------------------------------------------------------------------------- node + CLI wiring
@needs_openvino
def test_node_parameter_runtime_reaches_the_predictor(ros_domain_id: int, ckpts, cache: Path) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from biview_touch_ros.ros.inference_node import InferenceNode
    from biview_touch_ros.ros.worker import LoadRequest

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = InferenceNode(context=ctx, parameter_overrides=[
            Parameter("model_path", value=str(ckpts["a"])), Parameter("runtime", value="openvino"),
            Parameter("runtime_cache_dir", value=str(cache)), Parameter("torch_threads", value=1)])
        try:
            pred = node._build_predictor(LoadRequest(str(ckpts["a"]), "cpu", "float32", token=0))
            assert pred.runtime_name == "openvino" and pred.runtime.dtype == "float32"
            assert pred.runtime.cache_entry.parent.parent == cache and pred.runtime_check.passed
            node.p["runtime"] = "torch"
            assert node._build_predictor(LoadRequest(str(ckpts["a"]), "cpu", "float32", token=1)).runtime_name == \
                "torch"
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_replay_cli_takes_a_runtime(tmp_path: Path) -> None:
    import argparse

    from biview_touch_ros.commands import replay

    parser = argparse.ArgumentParser()
    replay.add_arguments(parser)
    args = parser.parse_args(["bag", "--out", str(tmp_path), "--runtime", "openvino", "--runtime-cache-dir", "c"])
    assert (args.runtime, args.runtime_cache_dir) == ("openvino", "c")
    assert parser.parse_args(["bag", "--out", "o"]).runtime == "torch"
    with pytest.raises(SystemExit):
        parser.parse_args(["bag", "--out", "o", "--runtime", "tensorrt"])


def test_prepare_runtime_on_an_unknown_name_is_clear(ckpts) -> None:
    ck = load_checkpoint(ckpts["a"])
    frozen = FrozenBiView(*_model_heads(ck))
    with pytest.raises(runtimes.RuntimeBuildError, match=r"unknown runtime 'onnxruntime': expected one of"):
        prepare_runtime("onnxruntime", frozen, ck.reference)


def test_runtime_modules_import_no_ros() -> None:
    import subprocess
    import sys

    code = ("import sys\n"
            "import biview_touch_ros.serving.frozen, biview_touch_ros.serving.reference, "
            "biview_touch_ros.serving.runtimes, "
            "biview_touch_ros.serving.runtime_settings, biview_touch_ros.serving.export\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'sensor_msgs', 'std_msgs'))\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
