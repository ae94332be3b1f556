"""Nothing served unverified (issue 32, serving): runtime cache entries and export directories are checked
against the content hashes and facts they record before they are used; bad ones are named, refused
or rebuilt; staging folders of killed processes are cleaned up (tiny config, real torch, real
OpenVINO, real files, real SIGKILLs)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from tiny_models import tiny_frozen

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.serving import runtimes
from biview_touch_ros.serving.checkpoint import save_checkpoint
from biview_touch_ros.serving.export import export_model
from biview_touch_ros.serving.export_format import REFERENCE_FILE, SIDECAR, ExportError, load_export
from biview_touch_ros.serving.inference import Predictor
from biview_touch_ros.serving.reference import compute_reference
from biview_touch_ros.serving.runtime_settings import RuntimeSettings
from biview_touch_ros.serving.runtimes import CONVERSIONS, KEY_FILE, RuntimeCache

pytestmark = pytest.mark.skipif(importlib.util.find_spec("openvino") is None,
                                reason="openvino is not importable in this venv")
REPO = Path(__file__).resolve().parents[1]
SETTINGS = RuntimeSettings.load()
#: the dtype the node's `auto` gives OpenVINO here (bf16 where the CPU has it: the 0.1 tolerance of the audit)
DTYPE = runtimes.resolve_runtime_dtype("openvino", "auto")
RT_LOG = "biview_touch.runtimes"
#: seconds a helper subprocess gets to reach its pause point (imports + one conversion on a busy CPU)
CHILD_READY_S = 240.0


_frozen = tiny_frozen  # tiny-config FrozenBiView (test/tiny_models.py)


def _windows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((n, 60, 290), dtype=np.float32), rng.random((n, 60, 290), dtype=np.float32)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, layout: HandLayout) -> dict[str, Path]:
    """Two checkpoints (other weights), each with a stored reference window."""
    d = tmp_path_factory.mktemp("ver_ckpt")
    out = {}
    for name, seed in (("a", 3), ("b", 4)):
        f = _frozen(layout, seed)
        left, right = _windows(1, seed=9)
        ref = compute_reference(f, left[0], right[0], f"window of {name}")
        out[name] = save_checkpoint(d / f"{name}.pt", f.model, layout, f.heads, provenance={"command": "test"},
                                    reference=ref)
    return out


@pytest.fixture(scope="module")
def eager(ckpts) -> dict[str, Predictor]:
    return {k: Predictor.from_checkpoint(p) for k, p in ckpts.items()}


@pytest.fixture(scope="module")
def seeded(tmp_path_factory, ckpts) -> Path:
    """A cache root with the openvino entries of both checkpoints (converted once for the module)."""
    root = tmp_path_factory.mktemp("ver_cache")
    for p in ckpts.values():
        Predictor.from_checkpoint(p, runtime="openvino", dtype=DTYPE, cache_dir=root, threads=1)
    return root


@pytest.fixture
def cache(seeded: Path, tmp_path: Path, ckpts) -> dict[str, Path]:
    """A fresh copy of the seeded cache: its root and the entries of ``a`` and ``b``."""
    root = tmp_path / "cache"
    shutil.copytree(seeded, root)
    entries = {}
    for k, p in ckpts.items():
        entries[k] = _entry(root, p)
    return {"root": root, **entries}


def _entry(root: Path, ckpt: Path) -> Path:
    """The openvino entry of ``ckpt`` under ``root`` (its key, as the runtime computes it)."""
    from biview_touch_ros.serving.checkpoint import load_checkpoint
    from biview_touch_ros.serving.frozen_checkpoint import frozen_from_checkpoint

    frozen = frozen_from_checkpoint(load_checkpoint(ckpt))
    c = RuntimeCache(root)
    return c.entry(c.key("openvino", DTYPE, frozen))


def _serve(ckpt: Path, root: Path, caplog) -> Predictor:
    caplog.clear()
    caplog.set_level(logging.WARNING, logger=RT_LOG)
    return Predictor.from_checkpoint(ckpt, runtime="openvino", dtype=DTYPE, cache_dir=root, threads=1)


def _assert_rebuilt(pred: Predictor, entry: Path, before: int, caplog, *needles: str) -> None:
    """Reconverted (not served from the bad entry), the bad entry named in the log with what was wrong."""
    assert CONVERSIONS["openvino"] == before + 1, "the bad cache entry was served instead of reconverted"
    assert pred.runtime.cache_hit is False and pred.runtime.cache_entry == entry
    msgs = [r.getMessage() for r in caplog.records if str(entry) in r.getMessage()]
    assert msgs, f"no warning names {entry}: {[r.getMessage() for r in caplog.records]}"
    for needle in needles:
        assert any(needle in m for m in msgs), (needle, msgs)
    assert (entry / KEY_FILE).is_file() and "files" in json.loads((entry / KEY_FILE).read_text())


def _assert_serves(pred: Predictor, want: Predictor) -> None:
    tol = SETTINGS.tolerance("openvino", DTYPE)
    left, right = _windows(2, seed=5)
    a, b = pred.predict_batch(left, right), want.predict_batch(left, right)
    assert float(np.abs(a.phase_probs - b.phase_probs).max()) <= tol.probability


# ============================================================================== runtime cache entries
def test_a_verified_entry_is_a_hit_without_a_warning(ckpts, cache, caplog) -> None:
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    assert pred.runtime.cache_hit is True and CONVERSIONS["openvino"] == before
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    rec = json.loads((cache["a"] / KEY_FILE).read_text())
    assert {"model.xml", "model.bin"} <= set(rec["files"]) and len(rec["files"]["model.bin"]["sha256"]) == 64


def test_another_checkpoints_entry_under_this_key_is_rebuilt(ckpts, cache, eager, caplog) -> None:
    """The audit's case: the whole entry of checkpoint b placed under a's key (bf16: within 0.1 of a)."""
    shutil.rmtree(cache["a"])
    shutil.copytree(cache["b"], cache["a"])
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, "weights", "another checkpoint")
    _assert_serves(pred, eager["a"])


def test_another_checkpoints_model_files_under_this_key_record_are_rebuilt(ckpts, cache, eager, caplog) -> None:
    for name in ("model.xml", "model.bin"):
        shutil.copy(cache["b"] / name, cache["a"] / name)
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, "model.", "sha256")
    _assert_serves(pred, eager["a"])


def test_a_deleted_key_record_is_noticed_and_rebuilt(ckpts, cache, eager, caplog) -> None:
    (cache["a"] / KEY_FILE).unlink()
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, f"{KEY_FILE} is missing")
    _assert_serves(pred, eager["a"])


def test_a_truncated_entry_is_named_and_rebuilt(ckpts, cache, eager, caplog) -> None:
    """Today: ``Exception from src/inference/src/cpp/core.cpp:84`` with no path and no reconversion."""
    bin_ = cache["a"] / "model.bin"
    bin_.write_bytes(bin_.read_bytes()[: bin_.stat().st_size // 2])
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, "model.bin", "truncated")
    _assert_serves(pred, eager["a"])


def test_an_entry_that_fails_to_load_is_named_and_rebuilt(ckpts, cache, eager, caplog) -> None:
    """A truncated IR whose key record was rewritten to match: the hashes pass, OpenVINO's read fails."""
    bin_ = cache["a"] / "model.bin"
    bin_.write_bytes(bin_.read_bytes()[: bin_.stat().st_size // 2])
    rec = json.loads((cache["a"] / KEY_FILE).read_text())
    rec["files"]["model.bin"] = {"sha256": hashlib.sha256(bin_.read_bytes()).hexdigest(), "bytes": bin_.stat().st_size}
    (cache["a"] / KEY_FILE).write_text(json.dumps(rec))
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, "failed to load")
    _assert_serves(pred, eager["a"])


def test_a_changed_compiled_blob_is_refused(ckpts, cache, eager, caplog) -> None:
    """OpenVINO's compiled blobs live in the entry too; they are recorded after compiling and checked."""
    blobs = sorted((cache["a"] / "compiled").glob("*.blob"))
    assert blobs, "openvino wrote no compiled blob into the entry"
    blobs[0].write_bytes(b"\0" * blobs[0].stat().st_size)
    before = CONVERSIONS["openvino"]
    pred = _serve(ckpts["a"], cache["root"], caplog)
    _assert_rebuilt(pred, cache["a"], before, caplog, blobs[0].name, "content changed")
    _assert_serves(pred, eager["a"])


def test_entry_verification_of_any_runtime_real_files(ckpts, tmp_path: Path, caplog) -> None:
    """The same record and checks for a torch-compile entry (inductor's files), without compiling:
    a changed file drops the entry; a file nobody recorded (a compile killed before recording) is
    removed and the entry kept."""
    from biview_touch_ros.serving.checkpoint import load_checkpoint
    from biview_touch_ros.serving.frozen_checkpoint import frozen_from_checkpoint

    caplog.set_level(logging.WARNING, logger=RT_LOG)
    c = RuntimeCache(tmp_path / "c")
    key = c.key("torch-compile", "float32", frozen_from_checkpoint(load_checkpoint(ckpts["a"])), {"mode": "default"})
    with c.writing(key) as tmp:
        (tmp / "ab").mkdir()
        (tmp / "ab" / "kernel.so").write_bytes(b"\x7fELF" + bytes(range(200)))
    entry = c.entry(key)
    assert c.open(key) == entry
    (entry / "ab" / "stray.so").write_bytes(b"unrecorded")
    assert c.open(key) == entry and not (entry / "ab" / "stray.so").exists()
    assert any("stray.so" in r.getMessage() and "not recorded" in r.getMessage() for r in caplog.records)
    c.record(entry)
    (entry / "ab" / "kernel.so").write_bytes(b"\x7fELF" + bytes(200))
    caplog.clear()
    assert c.open(key) is None and not entry.exists()
    assert any(str(entry) in r.getMessage() and "kernel.so" in r.getMessage() for r in caplog.records)
    other = dict(key, weights="0" * 64)
    with c.writing(other):
        pass
    shutil.copytree(c.entry(other), entry)  # another checkpoint's record under this key
    assert c.open(key) is None and not entry.exists()


# ============================================================================== staging folders
_KILL_MID_CONVERSION = """
import os, sys, time, openvino
from pathlib import Path
real = openvino.save_model
def stuck(model, path, **kw):
    real(model, path, **kw)                       # the IR is half-committed: written into the staging folder
    Path(sys.argv[3]).write_text(str(os.getpid()))
    time.sleep(600)
openvino.save_model = stuck
from biview_touch_ros.serving.inference import Predictor
Predictor.from_checkpoint(sys.argv[1], runtime="openvino", dtype="float32", cache_dir=sys.argv[2], threads=1)
"""

_LIVE_WRITER = """
import sys, time
from pathlib import Path
from biview_touch_ros.serving.runtimes import RuntimeCache
c = RuntimeCache(sys.argv[1])
with c.writing({"runtime": "openvino", "weights": "live"}) as tmp:
    (tmp / "model.xml").write_text("half")
    Path(sys.argv[2]).write_text("ready")
    time.sleep(600)
"""


def _child(code: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(path: Path, proc: subprocess.Popen) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"helper exited {proc.returncode}: {proc.stderr.read().decode()[-2000:]}")
        if time.monotonic() - t0 > CHILD_READY_S:
            proc.kill()
            raise AssertionError("helper did not reach its pause point")
        time.sleep(0.2)


def _staging(root: Path) -> set[str]:
    return {p.name for p in (root / "openvino").iterdir() if p.name.startswith(".tmp-")}


def test_sigkill_mid_conversion_leaves_no_staging_folder_for_good(ckpts, tmp_path: Path, caplog) -> None:
    """A process SIGKILLed while committing a conversion leaves its staging folder; the next run removes it
    (named in the log) and keeps the folder of a process that still runs."""
    root = tmp_path / "cache"
    live = _child(_LIVE_WRITER, str(root), str(tmp_path / "live"))
    try:
        _wait_for(tmp_path / "live", live)
        alive = _staging(root)
        assert len(alive) == 1
        killed = _child(_KILL_MID_CONVERSION, str(ckpts["a"]), str(root), str(tmp_path / "stuck"))
        _wait_for(tmp_path / "stuck", killed)
        os.kill(killed.pid, signal.SIGKILL)
        killed.wait(30)
        dead = _staging(root) - alive
        assert len(dead) == 1, dead
        caplog.set_level(logging.WARNING, logger=RT_LOG)
        pred = Predictor.from_checkpoint(ckpts["a"], runtime="openvino", dtype="float32", cache_dir=root, threads=1)
        assert pred.runtime_check.passed
        left = _staging(root)
        assert not (left & dead), f"the killed process's staging folder is still there: {left}"
        assert alive <= left, "a live process's staging folder was removed"
        assert any(next(iter(dead)) in r.getMessage() and "no longer runs" in r.getMessage() for r in caplog.records)
    finally:
        live.kill()
        live.wait(30)


def test_stale_staging_of_a_dead_pid_is_removed_and_a_live_ones_kept(tmp_path: Path) -> None:
    from biview_touch_ros.serving import staging

    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    dead_pid = int(done.stdout)
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        host = staging._host()
        dead = tmp_path / f".tmp-export-{host}-{dead_pid}.x-0123abcd"
        legacy = tmp_path / f".tmp-0a1b2c3d4e5f-{dead_pid}-89abcdef"
        alive = tmp_path / f".tmp-export-{host}-{sleeper.pid}.{staging._start_time(sleeper.pid)}-0123abcd"
        reused = tmp_path / f".tmp-export-{host}-{sleeper.pid}.1-0123abcd"  # same pid, another start time
        foreign = tmp_path / f".tmp-export-ffffffff-{dead_pid}.x-0123abcd"  # another host's: cannot judge
        for d in (dead, legacy, alive, reused, foreign):
            d.mkdir()
            (d / "part").write_text("x")
        removed = staging.remove_stale(tmp_path)
        assert set(removed) == {dead, legacy, reused}
        assert alive.is_dir() and foreign.is_dir()
    finally:
        sleeper.kill()
        sleeper.wait()


# ============================================================================== export directories
@pytest.fixture(scope="module")
def exports(tmp_path_factory, ckpts) -> dict[str, Path]:
    """``a`` and ``b`` exported as OpenVINO IR, ``a`` as ONNX."""
    root = tmp_path_factory.mktemp("ver_exports")
    out = {}
    for name, ckpt, fmt in (("a", ckpts["a"], "openvino"), ("b", ckpts["b"], "openvino"),
                            ("a_onnx", ckpts["a"], "onnx")):
        res = export_model(ckpt, root / name, fmt, log=lambda _m: None)
        assert res.check.passed
        out[name] = root / name
    return out


@pytest.fixture
def copy(exports, tmp_path: Path):
    def make(name: str = "a") -> Path:
        d = tmp_path / "exports" / f"copy_{name}"  # ../../other stays under tmp_path
        shutil.copytree(exports[name], d)
        return d
    return make


def _edit(d: Path, change) -> None:
    side = json.loads((d / SIDECAR).read_text())
    change(side)
    (d / SIDECAR).write_text(json.dumps(side))


def test_an_intact_export_records_every_file_and_loads(exports) -> None:
    for name, files in (("a", {"model.xml", "model.bin", REFERENCE_FILE}), ("a_onnx", {"model.onnx", REFERENCE_FILE})):
        side = json.loads((exports[name] / SIDECAR).read_text())
        assert set(side["files"]) == files
        for f, rec in side["files"].items():
            assert rec["sha256"] == hashlib.sha256((exports[name] / f).read_bytes()).hexdigest()
        assert load_export(exports[name]).sidecar["model_id"] == side["model_id"]


def test_model_and_reference_of_another_model_are_refused(copy, exports) -> None:
    """The audit's case: b's model.bin and reference.npz in a's directory (served as a, 0.51 off, today)."""
    d = copy("a")
    for f in ("model.bin", REFERENCE_FILE):
        shutil.copy(exports["b"] / f, d / f)
    with pytest.raises(ExportError, match=r"model\.bin: .*sha256.*expected [0-9a-f]{64}.*found [0-9a-f]{64}"):
        Predictor.from_export(d, dtype="float32")


def test_another_models_files_with_their_hashes_written_in_are_refused(copy, exports) -> None:
    """Hashes edited to match b's files: the facts b's model and reference carry still name b's weights."""
    d = copy("a")
    b_side = json.loads((exports["b"] / SIDECAR).read_text())
    for f in ("model.xml", "model.bin", REFERENCE_FILE):
        shutil.copy(exports["b"] / f, d / f)
    _edit(d, lambda s: s.__setitem__("files", b_side["files"]))
    with pytest.raises(ExportError, match=r"(weights_sha256|model_id|checkpoint).*expected .* found"):
        load_export(d)


@pytest.mark.parametrize("fmt", ["a", "a_onnx"])
@pytest.mark.parametrize(("field", "change"), [
    ("frame_rate_hz", lambda s: s.__setitem__("frame_rate_hz", 30.0)),
    ("horizons_ms", lambda s: s.__setitem__("horizons_ms", [100, 250, 500, 2000])),
    ("model_id", lambda s: s.__setitem__("model_id", "someone_else.pt")),
    ("checkpoint.sha256", lambda s: s["checkpoint"].__setitem__("sha256", "0" * 64)),
    ("weights_sha256", lambda s: s.__setitem__("weights_sha256", "1" * 64)),
    ("phase_classes", lambda s: s.__setitem__("phase_classes", s["phase_classes"][::-1])),
    ("model_config", lambda s: s["model_config"]["heads"].__setitem__("horizons_ms", [100, 250, 500, 2000])),
])
def test_an_edited_sidecar_fact_is_refused(fmt: str, field: str, change, copy) -> None:
    d = copy(fmt)
    _edit(d, change)
    with pytest.raises(ExportError, match=rf"{SIDECAR}: {re.escape(field)}: expected .* found "):
        load_export(d)


@pytest.mark.parametrize("rel", ["../../other/model.xml", "../other/model.xml"])
def test_a_model_file_outside_the_directory_is_refused(rel: str, copy, tmp_path: Path) -> None:
    d = copy("a")
    other = (d / rel).resolve().parent
    other.mkdir(parents=True, exist_ok=True)
    for f in ("model.xml", "model.bin"):
        shutil.copy(d / f, other / f)
    _edit(d, lambda s: s.__setitem__("model_file", rel))
    with pytest.raises(ExportError, match=r"model_file: .*outside the export directory"):
        load_export(d)


def test_a_symlink_out_of_the_directory_is_refused(copy, tmp_path: Path) -> None:
    d = copy("a")
    outside = tmp_path / "elsewhere.bin"
    shutil.move(d / "model.bin", outside)
    (d / "model.bin").symlink_to(outside)
    with pytest.raises(ExportError, match=r"model\.bin.*outside the export directory"):
        load_export(d)


def test_a_sidecar_without_content_hashes_is_refused(copy) -> None:
    d = copy("a")
    _edit(d, lambda s: s.pop("files"))
    with pytest.raises(ExportError, match=r"records no content hashes"):
        load_export(d)


def test_a_killed_export_keeps_the_old_export_and_its_staging_is_cleaned(ckpts, exports, tmp_path: Path) -> None:
    """SIGKILL while re-exporting b over a's directory: a's export stays whole and is served; the next
    export into the directory removes the killed one's staging folder."""
    d = tmp_path / "out"
    shutil.copytree(exports["a"], d)
    code = """
    import os, sys, time
    from pathlib import Path
    from biview_touch_ros.serving import export
    real = export._write_openvino
    def stuck(frozen, out):
        path = real(frozen, out)
        Path(sys.argv[3]).write_text("ready")
        time.sleep(600)
    export._write_openvino = stuck
    export.export_model(sys.argv[1], sys.argv[2], "openvino", log=lambda m: None)
    """
    proc = _child(code, str(ckpts["b"]), str(d), str(tmp_path / "ready"))
    _wait_for(tmp_path / "ready", proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    assert load_export(d).sidecar == json.loads((exports["a"] / SIDECAR).read_text())
    pred = Predictor.from_export(d, dtype="float32")
    assert pred.runtime_check.passed
    stale = [p for p in d.iterdir() if p.name.startswith(".tmp-")]
    assert stale, "the killed export left no staging folder (it wrote into the export directly)"
    export_model(ckpts["b"], d, "openvino", log=lambda _m: None)
    assert not [p for p in d.iterdir() if p.name.startswith(".tmp-")]
    assert load_export(d).sidecar["weights_sha256"] == json.loads((exports["b"] / SIDECAR).read_text())[
        "weights_sha256"]
