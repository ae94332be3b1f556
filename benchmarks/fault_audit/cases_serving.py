"""Fault-audit cases of the ``serving`` area: runtime cache entries and export directories that must not be
served unverified, and staging folders left by a SIGKILL. Real tiny checkpoints, real OpenVINO conversions,
real files edited as a careless user or an attacker would, real SIGKILLed subprocesses.

Two checkpoints (``a``, ``b``: other weights), their openvino cache entries (the dtype ``auto`` gives
here, bf16 on an AVX512-BF16 CPU: the audit's 0.1 tolerance) and their OpenVINO / ONNX exports are
built once per process; each case works on a copy.
"""

from __future__ import annotations

import atexit
import functools
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]

from biview_touch_ros.core.layout import HandLayout  # noqa: E402
from biview_touch_ros.model import BiViewTouch, ModelConfig  # noqa: E402
from biview_touch_ros.model.heads import ReadoutHeads  # noqa: E402
from biview_touch_ros.serving import runtimes  # noqa: E402
from biview_touch_ros.serving.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from biview_touch_ros.serving.export import export_model  # noqa: E402
from biview_touch_ros.serving.export_format import REFERENCE_FILE, SIDECAR  # noqa: E402
from biview_touch_ros.serving.frozen import FrozenBiView  # noqa: E402
from biview_touch_ros.serving.frozen_checkpoint import frozen_from_checkpoint  # noqa: E402
from biview_touch_ros.serving.inference import Predictor  # noqa: E402
from biview_touch_ros.serving.reference import compute_reference  # noqa: E402
from biview_touch_ros.serving.runtimes import CONVERSIONS, KEY_FILE, RuntimeCache  # noqa: E402
from fault_audit.outcome import Case, Outcome  # noqa: E402

DTYPE = runtimes.resolve_runtime_dtype("openvino", "auto")
#: seconds a helper subprocess gets to reach its pause point
CHILD_READY_S = 240.0


# ============================================================================== shared artefacts
def _frozen(layout: HandLayout, seed: int) -> FrozenBiView:
    torch.manual_seed(seed)
    cfg = ModelConfig.load("tiny")
    model = BiViewTouch(cfg, layout)
    model.set_input_stats(torch.full((layout.num_taxels,), 0.2), torch.full((layout.num_taxels,), 0.5))
    return FrozenBiView(model, ReadoutHeads(cfg, cfg.num_patches, layout.num_regions))


@functools.lru_cache(maxsize=1)
def _base() -> dict[str, Path]:
    """Checkpoints ``a``/``b``, a cache root with both openvino entries, exports ``a``, ``b``, ``a_onnx``."""
    root = Path(tempfile.mkdtemp(prefix="audit-serving-base-"))
    atexit.register(shutil.rmtree, root, True)
    lay = HandLayout.default()
    rng = np.random.default_rng(9)
    left, right = rng.random((60, lay.num_taxels), dtype=np.float32), rng.random((60, lay.num_taxels),
                                                                                 dtype=np.float32)
    out: dict[str, Path] = {"cache": root / "cache"}
    for name, seed in (("a", 3), ("b", 4)):
        f = _frozen(lay, seed)
        out[name] = save_checkpoint(root / f"{name}.pt", f.model, lay, f.heads, provenance={"command": "audit"},
                                    reference=compute_reference(f, left, right, f"audit window of {name}"))
        Predictor.from_checkpoint(out[name], runtime="openvino", dtype=DTYPE, cache_dir=out["cache"], threads=1)
    for name, ckpt, fmt in (("exp_a", "a", "openvino"), ("exp_b", "b", "openvino"), ("exp_a_onnx", "a", "onnx")):
        export_model(out[ckpt], root / name, fmt, log=lambda _m: None)
        out[name] = root / name
    return out


def _entry(root: Path, ckpt: Path) -> Path:
    c = RuntimeCache(root)
    return c.entry(c.key("openvino", DTYPE, frozen_from_checkpoint(load_checkpoint(ckpt))))


class _Warnings(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


# ============================================================================== runtime cache entries
def _cache_case(tamper: Callable[[Path, Path], None]) -> Callable[[Path], Outcome]:
    """Copy the cache, ``tamper(entry_a, entry_b)``, serve ``a`` on openvino: handled when it was reconverted
    and the bad entry named; unverified served when it was a cache hit."""

    def run(work: Path) -> Outcome:
        base = _base()
        root = work / "cache"
        shutil.copytree(base["cache"], root)
        entry = _entry(root, base["a"])
        tamper(entry, _entry(root, base["b"]))
        seen = _Warnings()
        logger = logging.getLogger("biview_touch.runtimes")
        logger.addHandler(seen)
        before = CONVERSIONS["openvino"]
        try:
            pred = Predictor.from_checkpoint(base["a"], runtime="openvino", dtype=DTYPE, cache_dir=root, threads=1)
        except Exception as exc:  # noqa: BLE001 - a failed load is what the case observes
            return Outcome(handled=False, crashed=True, note=f"{type(exc).__name__}: {str(exc)[:160]}")
        finally:
            logger.removeHandler(seen)
        named = [m for m in seen.messages if str(entry) in m]
        rebuilt = CONVERSIONS["openvino"] == before + 1 and pred.runtime.cache_hit is False
        note = named[0].replace(str(entry), "<entry>")[:200] if named else "no warning named the entry"
        return Outcome(handled=rebuilt and bool(named), unverified_served=bool(pred.runtime.cache_hit), note=note)

    return run


def _foreign_entry(a: Path, b: Path) -> None:
    shutil.rmtree(a)
    shutil.copytree(b, a)


def _foreign_model_files(a: Path, b: Path) -> None:
    for name in ("model.xml", "model.bin"):
        shutil.copy(b / name, a / name)


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _truncated_with_matching_record(a: Path, b: Path) -> None:
    from biview_touch_ros.serving.verify import file_record

    _truncate(a / "model.bin")
    rec = json.loads((a / KEY_FILE).read_text())
    rec["files"]["model.bin"] = file_record(a / "model.bin")
    (a / KEY_FILE).write_text(json.dumps(rec))


def _zeroed_blob(a: Path, b: Path) -> None:
    for blob in (a / "compiled").glob("*.blob"):
        blob.write_bytes(b"\0" * blob.stat().st_size)


def _edited_key_runtime_version(a: Path, b: Path) -> None:
    rec = json.loads((a / KEY_FILE).read_text())
    rec["runtime_version"] = "0.0.1"
    (a / KEY_FILE).write_text(json.dumps(rec))


# ============================================================================== export directories
def _export_case(tamper: Callable[[Path, dict[str, Path]], None], src: str = "exp_a") -> Callable[[Path], Outcome]:
    """Copy an export, ``tamper(dir, base)``, serve it: handled when refused with a CheckpointError (ExportError)
    naming what was wrong; unverified served when a Predictor came back."""

    def run(work: Path) -> Outcome:
        base = _base()
        d = work / "exports" / "export"  # ../../other stays under work
        shutil.copytree(base[src], d)
        tamper(d, base)
        try:
            Predictor.from_export(d, dtype="float32")
        except CheckpointError as exc:
            return Outcome(handled=True, note=str(exc).replace(str(work), "<work>")[:220])
        except Exception as exc:  # noqa: BLE001 - refused, but not by the verification
            return Outcome(handled=False, note=f"{type(exc).__name__}: {str(exc)[:160]}")
        return Outcome(handled=False, unverified_served=True, note="served as the checkpoint it claims to be")

    return run


def _edit(change: Callable[[dict], None]) -> Callable[[Path, dict[str, Path]], None]:
    def tamper(d: Path, base: dict[str, Path]) -> None:
        side = json.loads((d / SIDECAR).read_text())
        change(side)
        (d / SIDECAR).write_text(json.dumps(side))
    return tamper


def _other_model_and_reference(d: Path, base: dict[str, Path]) -> None:
    for f in ("model.bin", REFERENCE_FILE):
        shutil.copy(base["exp_b"] / f, d / f)


def _other_files_hashes_rewritten(d: Path, base: dict[str, Path]) -> None:
    b_side = json.loads((base["exp_b"] / SIDECAR).read_text())
    for f in ("model.xml", "model.bin", REFERENCE_FILE):
        shutil.copy(base["exp_b"] / f, d / f)
    _edit(lambda s: s.__setitem__("files", b_side["files"]))(d, base)


def _model_file_outside(d: Path, base: dict[str, Path]) -> None:
    other = d.parent.parent / "other"
    other.mkdir(exist_ok=True)
    for f in ("model.xml", "model.bin"):
        shutil.copy(base["exp_b"] / f, other / f)
    _edit(lambda s: s.__setitem__("model_file", "../../other/model.xml"))(d, base)


def _bin_symlink_outside(d: Path, base: dict[str, Path]) -> None:
    outside = d.parent / "elsewhere.bin"
    shutil.copy(base["exp_b"] / "model.bin", outside)
    (d / "model.bin").unlink()
    (d / "model.bin").symlink_to(outside)


# ============================================================================== staging after SIGKILL
_KILL_MID_CONVERSION = """
import os, sys, time, openvino
from pathlib import Path
real = openvino.save_model
def stuck(model, path, **kw):
    real(model, path, **kw)
    Path(sys.argv[3]).write_text("ready")
    time.sleep(600)
openvino.save_model = stuck
from biview_touch_ros.serving.inference import Predictor
Predictor.from_checkpoint(sys.argv[1], runtime="openvino", dtype="float32", cache_dir=sys.argv[2], threads=1)
"""

_KILL_MID_EXPORT = """
import sys, time
from pathlib import Path
from biview_touch_ros.serving import export
real = export._write_openvino
def stuck(frozen, out):
    real(frozen, out)
    Path(sys.argv[3]).write_text("ready")
    time.sleep(600)
export._write_openvino = stuck
export.export_model(sys.argv[1], sys.argv[2], "openvino", log=lambda m: None)
"""


def _killed_child(code: str, *args: str, ready: Path) -> None:
    """Run ``code`` in a subprocess, SIGKILL it once it wrote ``ready``."""
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env=dict(os.environ, PYTHONPATH=str(REPO)),
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() - t0 > CHILD_READY_S:
            proc.kill()
            raise RuntimeError(f"helper did not reach its pause point: {proc.stderr.read().decode()[-300:]}")
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)


def _staging(d: Path) -> set[str]:
    return {p.name for p in d.iterdir() if p.name.startswith(".tmp-")} if d.is_dir() else set()


def _sigkill_conversion(work: Path) -> Outcome:
    base = _base()
    root = work / "cache"
    sleeper = subprocess.Popen(["sleep", "120"])
    try:
        from biview_touch_ros.serving import staging

        live = root / "openvino" / (f".tmp-live-{staging._host()}-{sleeper.pid}."
                                    f"{staging._start_time(sleeper.pid)}-0123abcd")
        live.mkdir(parents=True)
        _killed_child(_KILL_MID_CONVERSION, str(base["a"]), str(root), str(work / "ready"), ready=work / "ready")
        dead = _staging(root / "openvino") - {live.name}
        Predictor.from_checkpoint(base["a"], runtime="openvino", dtype="float32", cache_dir=root, threads=1)
        left = _staging(root / "openvino")
    finally:
        sleeper.kill()
        sleeper.wait()
    ok = bool(dead) and not (left & dead) and live.name in left
    return Outcome(handled=ok, data_lost=live.name not in left,
                   note=f"killed conversion left {len(dead)} staging folder(s); after the next run: "
                        f"{len(left & dead)} of them left, the live process's "
                        f"{'kept' if live.name in left else 'GONE'}")


def _sigkill_export(work: Path) -> Outcome:
    base = _base()
    d = work / "out"
    shutil.copytree(base["exp_a"], d)
    _killed_child(_KILL_MID_EXPORT, str(base["b"]), str(d), str(work / "ready"), ready=work / "ready")
    stale = _staging(d)
    try:
        pred = Predictor.from_export(d, dtype="float32")
        intact = pred.runtime_check.passed and json.loads((d / SIDECAR).read_text()) == json.loads(
            (base["exp_a"] / SIDECAR).read_text())
    except Exception as exc:  # noqa: BLE001 - the old export was damaged: what the case observes
        return Outcome(handled=False, data_lost=True, note=f"old export unusable: {type(exc).__name__}: {exc}"[:200])
    export_model(base["b"], d, "openvino", log=lambda _m: None)
    left = _staging(d)
    return Outcome(handled=intact and bool(stale) and not left, data_lost=not intact,
                   note=f"old export {'intact and served' if intact else 'CHANGED'}; {len(stale)} staging folder(s) "
                        f"after the kill, {len(left)} after the next export")


# ============================================================================== the cases
_SERVING = "serving"
CASES: list[Case] = [
    Case(_SERVING, "cache: another checkpoint's entry under this key", _cache_case(_foreign_entry)),
    Case(_SERVING, "cache: another checkpoint's IR under this key record", _cache_case(_foreign_model_files)),
    Case(_SERVING, "cache: key.json deleted", _cache_case(lambda a, b: (a / KEY_FILE).unlink())),
    Case(_SERVING, "cache: key.json edited (runtime_version)", _cache_case(_edited_key_runtime_version)),
    Case(_SERVING, "cache: model.bin truncated", _cache_case(lambda a, b: _truncate(a / "model.bin"))),
    Case(_SERVING, "cache: model.xml truncated", _cache_case(lambda a, b: _truncate(a / "model.xml"))),
    Case(_SERVING, "cache: truncated IR, record rewritten (load fails)", _cache_case(_truncated_with_matching_record)),
    Case(_SERVING, "cache: compiled blob zeroed", _cache_case(_zeroed_blob)),
    Case(_SERVING, "export: model.bin + reference.npz of another model", _export_case(_other_model_and_reference)),
    Case(_SERVING, "export: another model's files, hashes rewritten", _export_case(_other_files_hashes_rewritten)),
    Case(_SERVING, "export: frame_rate_hz edited", _export_case(_edit(lambda s: s.__setitem__("frame_rate_hz", 30.0)))),
    Case(_SERVING, "export: horizons_ms edited",
         _export_case(_edit(lambda s: s.__setitem__("horizons_ms", [100, 250, 500, 2000])))),
    Case(_SERVING, "export: model_id edited", _export_case(_edit(lambda s: s.__setitem__("model_id", "other.pt")))),
    Case(_SERVING, "export: checkpoint sha256 edited",
         _export_case(_edit(lambda s: s["checkpoint"].__setitem__("sha256", "0" * 64)))),
    Case(_SERVING, "export: weights hash edited",
         _export_case(_edit(lambda s: s.__setitem__("weights_sha256", "1" * 64)))),
    Case(_SERVING, "export: class names reordered",
         _export_case(_edit(lambda s: s.__setitem__("phase_classes", s["phase_classes"][::-1])))),
    Case(_SERVING, "export (onnx): frame_rate_hz edited",
         _export_case(_edit(lambda s: s.__setitem__("frame_rate_hz", 30.0)), src="exp_a_onnx")),
    Case(_SERVING, "export: model_file ../../other/model.xml", _export_case(_model_file_outside)),
    Case(_SERVING, "export: model.bin a symlink out of the directory", _export_case(_bin_symlink_outside)),
    Case(_SERVING, "export: model.xml truncated", _export_case(lambda d, b: _truncate(d / "model.xml"))),
    Case(_SERVING, "export: content hashes removed", _export_case(_edit(lambda s: s.pop("files")))),
    Case(_SERVING, "staging: SIGKILL mid-conversion, a live writer beside", _sigkill_conversion),
    Case(_SERVING, "staging: SIGKILL mid-export over an old export", _sigkill_export),
]
