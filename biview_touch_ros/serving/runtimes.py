"""Inference runtimes of the frozen module: eager torch, ``torch.compile`` and OpenVINO, checked and cached.

Every runtime runs one :class:`~biview_touch_ros.serving.frozen.FrozenBiView` (raw windows in, calibrated
probabilities out) and is called as ``runtime(left, right) -> outputs``: ``left``, ``right`` (B, T, C)
float32 tensors (raw readings), ``outputs`` the tuple in
:data:`~biview_touch_ros.serving.frozen.OUTPUT_NAMES` order (phase (B,2,6), contact (B,2), transition
(B,2,H), force (B,2) newtons, wrist (B,4)), float32 tensors. One call at a time per instance.

Runtimes (:data:`~biview_touch_ros.serving.runtime_settings.RUNTIME_NAMES`):

- ``torch``: eager; ``bfloat16`` = autocast (matmuls in bf16).
- ``torch-compile``: ``torch.compile`` (inductor, ``config/runtimes.yaml`` ``torch_compile``) of the
  frozen module, bf16 through autocast inside the compiled graph. The batch-1 graph is compiled at
  configure time; the first call with a batch > 1 compiles the dynamic-batch graph (once).
  Inductor's cache directory is the runtime's cache entry.
- ``openvino``: the frozen module traced and converted (``ov.convert_model``, dynamic batch, static
  T and C), saved as IR in the cache entry and reused, compiled for the CPU with
  ``INFERENCE_PRECISION_HINT`` bf16 / f32 and ``INFERENCE_NUM_THREADS``.

``dtype="auto"`` is bfloat16 for ``torch-compile`` and ``openvino`` where the CPU computes it
natively (AMX-BF16 or AVX512-BF16 in ``/proc/cpuinfo``, and OpenVINO's ``BF16`` capability), else
float32; eager ``torch`` stays float32 (its autocast re-casts the weights on every call).

Checks (:func:`check_runtime`): a runtime's outputs on the checkpoint's reference window
(:mod:`biview_touch_ros.serving.reference`) are compared with eager fp32's; the max abs difference per
output must stay within the runtime's tolerance (``config/runtimes.yaml`` ``tolerances``).
:func:`prepare_runtime` builds a requested runtime and refuses it (:class:`RuntimeCheckError`,
naming runtime, output, difference and tolerance) when it fails; ``auto`` builds every candidate
of ``auto.candidates``, drops the ones that fail (logged with the same message), times the rest at
batch 1 on the reference window and keeps the fastest.

Disk cache (:class:`RuntimeCache`): conversion and compilation happen at configure time, cached
under ``<cache root>/<runtime>/<key>/``, the key a hash of the weights (config, layout and every
tensor of the frozen module), the model code, the runtime and its version, the dtype, the compile
settings, the CPU's ISA flags (and OpenVINO's CPU capabilities). Cache root: the explicit
``cache_dir``, else ``$BIVIEW_TOUCH_CACHE_DIR``, else ``runtimes.yaml`` ``cache_dir``, else
``$XDG_CACHE_HOME/biview_touch_ros`` (``~/.cache/biview_touch_ros``). :data:`CONVERSIONS` counts
conversions / compilations per runtime in this process.

Every entry is verified before it is used (:meth:`RuntimeCache.open`): its key record ``key.json``
must be there and equal the key (its ``weights`` the weights hash of this checkpoint), and every
file must match the sha256 and size recorded in it (``files``). An openvino entry must also record
its IR, whose ``rt_info`` carries the same weights hash, and OpenVINO must read and compile it; a
torch-compile entry is inductor's cache directory: the files inductor writes are recorded after each
compile and checked the same way on the next load (inductor itself finds them by its own hashes of
the graph; a kernel that matches its record but is still wrong is what the reference-window check
catches). A bad entry (no or another key record, another checkpoint's weights, a changed, missing or
truncated file, a failed load) is named in a warning with what was wrong, removed and rebuilt,
never served; a file nobody recorded (a compile killed before recording it) is removed. Staging
folders of killed processes are removed by the next run (:mod:`biview_touch_ros.serving.staging`).
The records detect corruption, copies and mix-ups, not a forger who rewrites the record too.

Public API, used by the Predictor, ``biview-touch export`` and ``bench``::

    rt = build_runtime("openvino", frozen, dtype="auto", threads=1, cache_dir=None)
    rt.name, rt.dtype, rt.prepare_seconds, rt.cache_hit; outputs = rt(left, right)
    check = check_runtime(rt, reference, settings)          # RuntimeCheck: max_abs_diff per output
    sel = prepare_runtime("auto", frozen, reference, ...)  # Selection: runtime, check, candidates

No ROS.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import platform
import shutil
import statistics
import sys
import time
import types
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from biview_touch_ros.serving.frozen import INPUT_NAMES, OUTPUT_NAMES, FrozenBiView, output_kind
from biview_touch_ros.serving.reference import Reference, max_abs_diff
from biview_touch_ros.serving.runtime_settings import (
    AUTO,
    DTYPE_CHOICES,
    RUNTIME_CHOICES,
    RUNTIME_NAMES,
    RuntimeSettings,
)
from biview_touch_ros.serving.staging import remove_stale, staging_path
from biview_touch_ros.serving.verify import inside, record_problem, tree_records

__all__ = [
    "CACHE_ENV", "CONVERSIONS", "RUNTIME_CHOICES", "RUNTIME_NAMES", "BUILDERS", "CacheEntryError", "CandidateResult",
    "CompileRuntime", "OpenVINORuntime", "Runtime", "RuntimeBuildError", "RuntimeCache", "RuntimeCheck",
    "RuntimeCheckError", "Selection", "TorchRuntime", "build_runtime", "check_runtime", "cpu_flags",
    "candidate_rows", "convert_to_openvino", "default_cache_root", "load_runtime_settings", "native_bf16",
    "prepare_runtime", "read_ov_model", "resolve_cache_root", "resolve_runtime_dtype", "time_runtime",
    "weights_fingerprint",
]

log = logging.getLogger("biview_touch.runtimes")

#: environment variable naming the cache root (wins over runtimes.yaml, loses to an explicit cache_dir)
CACHE_ENV = "BIVIEW_TOUCH_CACHE_DIR"
#: the cache root's name under $XDG_CACHE_HOME (or ~/.cache)
CACHE_APP_DIR = "biview_touch_ros"
#: bump when the layout of a cache entry changes (2: the key record holds the files' content hashes)
CACHE_FORMAT = 2
#: hex digits of the key digest in an entry's directory name
KEY_DIGITS = 24
#: the example batch conversion traces with (2, not 1: a batch of 1 would be specialised into the graph)
TRACE_BATCH = 2
#: CPU flags (``/proc/cpuinfo``) that change what compiled code a runtime may use
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512dq",
             "avx512_vnni", "avx_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8")
#: CPU flags that mean native bf16 arithmetic
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
#: OpenVINO's precision hint per dtype
OV_PRECISION = {"float32": "f32", "bfloat16": "bf16"}
OV_DEVICE = "CPU"
#: OpenVINO performance hint: one request at a time, lowest latency
OV_PERFORMANCE_HINT = "LATENCY"
IR_FILE = "model.xml"
IR_WEIGHTS = "model.bin"
KEY_FILE = "key.json"
#: the key record's field of content records (relative path -> {"sha256", "bytes"})
FILES_FIELD = "files"
#: OpenVINO's compiled-blob cache inside an openvino entry
BLOB_DIR = "compiled"
#: where a converted ``ov.Model`` carries the weights hash of the module it came from (rt_info path)
RT_INFO_WEIGHTS = ["biview_touch", "weights_sha256"]

#: conversions (openvino: torch -> IR) / compilations (torch-compile: one per batch class) in this process
CONVERSIONS: collections.Counter[str] = collections.Counter()

_DTYPE_ALIASES = {"fp32": "float32", "float32": "float32", "float": "float32", "bf16": "bfloat16",
                  "bfloat16": "bfloat16", "auto": "auto"}


class RuntimeBuildError(RuntimeError):
    """A runtime cannot be built here: its package is missing, the device is unsupported, conversion failed."""


class RuntimeCheckError(ValueError):
    """A runtime's outputs differ from eager fp32 on the reference window beyond its tolerance."""


# ============================================================================== machine facts
@functools.lru_cache(maxsize=4)
def _cpuinfo_field(*keys: str) -> str:
    """The first ``/proc/cpuinfo`` value of any of ``keys`` ("" where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in keys:
            return value.strip()
    return ""


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from ``/proc/cpuinfo`` (empty where there is none)."""
    return frozenset(_cpuinfo_field("flags", "Features").split())


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` ("" where there is none)."""
    return _cpuinfo_field("model name")


@functools.lru_cache(maxsize=1)
def _openvino_capabilities() -> tuple[str, ...]:
    core = _ov_core()
    return tuple(sorted(str(c) for c in core.get_property(OV_DEVICE, "OPTIMIZATION_CAPABILITIES")))


def native_bf16(runtime: str) -> bool:
    """Whether ``runtime`` computes bfloat16 natively on this CPU (AMX-BF16 / AVX512-BF16; OpenVINO: + its BF16)."""
    if not any(f in cpu_flags() for f in BF16_FLAGS):
        return False
    if runtime == "openvino":
        try:
            return "BF16" in _openvino_capabilities()
        except Exception:  # noqa: BLE001 - no OpenVINO: no bf16 through it
            return False
    return True


def dtype_name(dtype: str | torch.dtype | None) -> str:
    """``"auto" | "float32" | "bfloat16"`` for a name, alias (fp32, bf16) or torch dtype; None = auto."""
    if dtype is None:
        return "auto"
    if isinstance(dtype, torch.dtype):
        if dtype == torch.float32:
            return "float32"
        if dtype == torch.bfloat16:
            return "bfloat16"
    elif str(dtype).lower() in _DTYPE_ALIASES:
        return _DTYPE_ALIASES[str(dtype).lower()]
    raise ValueError(f"unsupported dtype {dtype!r}: expected one of {list(DTYPE_CHOICES)}")


def resolve_runtime_dtype(runtime: str, dtype: str | torch.dtype | None) -> str:
    """The compute dtype ``runtime`` uses for ``dtype`` (``auto``: see the module docstring)."""
    d = dtype_name(dtype)
    if d != "auto":
        return d
    if runtime in ("torch-compile", "openvino") and native_bf16(runtime):
        return "bfloat16"
    return "float32"


# ============================================================================== fingerprints
@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of the model code the runtimes convert (``model/*.py``, ``frozen.py``, ``runtimes.py``)."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted([*here.parent.joinpath("model").glob("*.py"), here / "frozen.py", here / "runtimes.py"]):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def weights_fingerprint(frozen: nn.Module) -> str:
    """sha256 of what the frozen module computes with: model config, layout fingerprint, every tensor."""
    h = hashlib.sha256()
    cfg = getattr(frozen, "cfg", None)
    if cfg is not None:
        h.update(json.dumps(cfg.to_dict(), sort_keys=True, default=str).encode())
    model = getattr(frozen, "model", None)
    h.update(str(getattr(model, "layout_fingerprint", "")).encode())
    heads = getattr(frozen, "heads", None)
    h.update(json.dumps(list(getattr(heads, "task_names", ()))).encode())
    for name, t in sorted(frozen.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.dtype == torch.bfloat16 else t.numpy().tobytes())
    return h.hexdigest()


def runtime_version(runtime: str) -> str:
    """The version string of the package behind ``runtime`` (torch / openvino)."""
    if runtime == "openvino":
        return str(_ov().get_version())
    return str(torch.__version__)


# ============================================================================== disk cache
def default_cache_root() -> Path:
    """``$XDG_CACHE_HOME/biview_touch_ros``, else ``~/.cache/biview_touch_ros``."""
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / CACHE_APP_DIR


def resolve_cache_root(cache_dir: str | os.PathLike | None = None, settings: RuntimeSettings | None = None) -> Path:
    """The cache root: ``cache_dir`` (non-empty), else ``$BIVIEW_TOUCH_CACHE_DIR``, else the settings'
    ``cache_dir``, else :func:`default_cache_root`."""
    for candidate in (cache_dir, os.environ.get(CACHE_ENV), settings.cache_dir if settings else None):
        if candidate not in (None, ""):
            return Path(candidate).expanduser()
    return default_cache_root()


class CacheEntryError(RuntimeError):
    """A cache entry that must not be served (what is wrong, in words): removed and rebuilt."""


def _unrecorded(rel: str) -> bool:
    """Files of an entry that its record does not cover: the record itself (and its temporary), lock files."""
    return rel == KEY_FILE or rel.startswith(f".{KEY_FILE}") or rel.endswith(".lock")


class RuntimeCache:
    """Cache entries ``<root>/<runtime>/<key digest>/``, each with its key record ``key.json``.

    The record is the key (see the module docstring; ``weights`` is the weights hash of the checkpoint
    the entry came from) plus ``files``: relative path -> ``{"sha256", "bytes"}`` of every file in
    the entry. :meth:`open` serves an entry only when its record is there, equals the key and every
    file matches it; files written into the entry later by the runtime itself (OpenVINO's compiled
    blobs, inductor's kernels) are added by :meth:`record` after each compile. Staging folders
    (``.tmp-...``) of processes that no longer run are removed on the way (:mod:`.staging`).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def key(self, runtime: str, dtype: str, frozen: nn.Module,
            extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """What an entry depends on (see the module docstring)."""
        key: dict[str, Any] = {
            "format": CACHE_FORMAT,
            "runtime": runtime,
            "runtime_version": runtime_version(runtime),
            "dtype": dtype,
            "weights": weights_fingerprint(frozen),
            "code": code_fingerprint(),
            "cpu": sorted(f for f in ISA_FLAGS if f in cpu_flags()),
            "machine": platform.machine(),
            "python": f"{sys.version_info.major}.{sys.version_info.minor}",
        }
        if runtime == "openvino":
            key["openvino_capabilities"] = list(_openvino_capabilities())
        key.update(dict(extra or {}))
        return key

    def entry(self, key: Mapping[str, Any]) -> Path:
        """The entry directory of ``key`` (may not exist yet)."""
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:KEY_DIGITS]
        return self.root / str(key["runtime"]) / digest

    def open(self, key: Mapping[str, Any], required: Sequence[str] = ()) -> Path | None:
        """The entry of ``key`` once verified, else None: no entry, or a bad one (named in the log, removed).

        Args:
            required: files the entry must hold (and record), e.g. the IR of an openvino entry.
        """
        entry = self.entry(key)
        remove_stale(entry.parent)
        if not entry.exists():
            return None
        try:
            self._verify(entry, key, required)
        except CacheEntryError as exc:
            self.discard(entry, str(exc))
            return None
        return entry

    def _verify(self, entry: Path, key: Mapping[str, Any], required: Sequence[str]) -> None:
        """Raise :class:`CacheEntryError` saying what is wrong; remove files nobody recorded."""
        files = self._check_record(entry, key)
        for rel in required:
            if rel not in files:
                raise CacheEntryError(f"{KEY_FILE} does not record {rel}")
        for rel, rec in sorted(files.items()):
            path = inside(entry, rel)
            if path is None:
                raise CacheEntryError(f"{KEY_FILE} records {rel!r}, outside the entry")
            problem = record_problem(path, rec)
            if problem:
                raise CacheEntryError(f"{rel}: {problem}")
        for rel in sorted(set(tree_records(entry, _unrecorded, hash_files=False)) - set(files)):
            with contextlib.suppress(OSError):
                (entry / rel).unlink()
                log.warning("runtime cache entry %s: removed %s, a file not recorded in its %s (a compile "
                            "killed before recording it, or put there)", entry, rel, KEY_FILE)

    @staticmethod
    def _check_record(entry: Path, key: Mapping[str, Any]) -> dict[str, Any]:
        """The record's ``files`` after checking that ``key.json`` is there, readable and equals ``key``."""
        kf = entry / KEY_FILE
        if not kf.is_file():
            raise CacheEntryError(f"{KEY_FILE} is missing")
        try:
            rec = json.loads(kf.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CacheEntryError(f"{KEY_FILE} is unreadable ({type(exc).__name__}: {exc})") from None
        if not isinstance(rec, dict):
            raise CacheEntryError(f"{KEY_FILE} is not a mapping")
        files = rec.pop(FILES_FIELD, None)
        if rec.get("weights") != key.get("weights"):
            raise CacheEntryError(f"{KEY_FILE} records weights {rec.get('weights')!r}, this checkpoint's are "
                                f"{key.get('weights')!r}: an entry of another checkpoint")
        diff = sorted(k for k in set(rec) | set(key) if rec.get(k) != key.get(k))
        if diff:
            raise CacheEntryError(f"{KEY_FILE} differs from this entry's key in {diff}: recorded "
                                f"{ {k: rec.get(k) for k in diff} }, expected { {k: key.get(k) for k in diff} }")
        if not isinstance(files, dict):
            raise CacheEntryError(f"{KEY_FILE} records no file hashes ('{FILES_FIELD}')")
        return files

    def discard(self, entry: Path, why: str) -> None:
        """Remove a bad entry (moved aside first, so a fresh one can take its place at once); logged."""
        log.warning("runtime cache entry %s is bad: %s; removed, it is rebuilt (never served)", entry, why)
        trash = staging_path(entry.parent, f"discard-{entry.name}")
        try:
            os.rename(entry, trash)
        except FileNotFoundError:
            return  # another process removed it first
        shutil.rmtree(trash, ignore_errors=True)

    def record(self, entry: Path) -> None:
        """Add the files the runtime wrote into ``entry`` since its record was written (after a compile)."""
        kf = entry / KEY_FILE
        try:
            rec = json.loads(kf.read_text(encoding="utf-8"))
            files = rec.setdefault(FILES_FIELD, {})
            new = {rel: r for rel, r in tree_records(entry, _unrecorded).items() if rel not in files}
            if not new:
                return
            files.update(new)
            _write_record(entry, rec)
        except (OSError, ValueError, AttributeError) as exc:  # the entry went away (discarded): nothing to record
            log.debug("runtime cache entry %s: not recorded (%s)", entry, exc)

    @contextlib.contextmanager
    def writing(self, key: Mapping[str, Any]) -> Iterator[Path]:
        """A fresh staging directory to fill; on success its files are recorded and it becomes the entry
        (atomically, first writer wins). A process killed inside leaves the staging directory, removed by
        the next run (:func:`~biview_touch_ros.serving.staging.remove_stale`)."""
        dest = self.entry(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(dest.parent)
        tmp = staging_path(dest.parent, dest.name)
        tmp.mkdir()
        try:
            yield tmp
            _write_record(tmp, {**dict(key), FILES_FIELD: tree_records(tmp, _unrecorded)})
            try:
                os.rename(tmp, dest)
            except OSError:  # another process wrote it first: keep theirs
                if not (dest / KEY_FILE).is_file():
                    raise
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def _write_record(entry: Path, rec: Mapping[str, Any]) -> None:
    """Write ``entry/key.json`` atomically."""
    tmp = entry / f".{KEY_FILE}.{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.write_text(json.dumps(dict(rec), indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, entry / KEY_FILE)


# ============================================================================== runtimes
class Runtime:
    """Base of the runtimes: ``runtime(left, right) -> outputs`` (see the module docstring).

    Attributes:
        name: ``torch`` | ``torch-compile`` | ``openvino``.
        dtype: compute dtype, ``float32`` | ``bfloat16``.
        device: torch device of inputs and outputs.
        prepare_seconds: wall time of building it (conversion / compilation / loading), s.
        cache_hit: True when it was loaded from the disk cache, False when converted now, None: no cache.
        cache_entry: its cache directory (None: not cached).
    """

    name: str = ""

    def __init__(self, dtype: str, device: str | torch.device = "cpu") -> None:
        self.dtype = dtype
        self.device = torch.device(device)
        self.prepare_seconds = 0.0
        self.cache_hit: bool | None = None
        self.cache_entry: Path | None = None

    def __call__(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:  # pragma: no cover - abstract
        raise NotImplementedError

    def describe(self) -> str:
        """``openvino (bfloat16, from cache, prepared in 0.40 s)``."""
        cache = {True: "from cache", False: "converted now", None: "not cached"}[self.cache_hit]
        return f"{self.name} ({self.dtype}, {cache}, prepared in {self.prepare_seconds:.2f} s)"


class _Autocast(nn.Module):
    """``inner`` under bf16 autocast (or not): what the torch runtimes run."""

    def __init__(self, inner: nn.Module, device_type: str, enabled: bool) -> None:
        super().__init__()
        self.inner = inner
        self.device_type = device_type
        self.enabled = enabled

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        with torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.enabled):
            return self.inner(left, right)


class TorchRuntime(Runtime):
    """Eager torch; ``bfloat16``: autocast."""

    name = "torch"

    def __init__(self, frozen: nn.Module, dtype: str = "float32", device: str | torch.device = "cpu") -> None:
        super().__init__(dtype, device)
        t0 = time.perf_counter()
        self.module = _Autocast(frozen.to(self.device).eval(), self.device.type, dtype == "bfloat16")
        self.prepare_seconds = time.perf_counter() - t0

    @torch.inference_mode()
    def __call__(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.module(left, right))


@contextlib.contextmanager
def _inductor_cache(path: Path) -> Iterator[None]:
    """Point inductor's cache (``TORCHINDUCTOR_CACHE_DIR``) at ``path`` while compiling."""
    var = "TORCHINDUCTOR_CACHE_DIR"
    old = os.environ.get(var)
    path.mkdir(parents=True, exist_ok=True)
    os.environ[var] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = old


def _compiled_forward(module: nn.Module) -> Callable[[Tensor, Tensor], tuple[Tensor, ...]]:
    """``module``'s call as a function with a code object of its own: dynamo keeps its compiled-code
    cache (and its recompile limit) per code object, so each compiled runtime gets its own cache,
    freed with the runtime, instead of sharing one with every other compiled module of the process."""

    def forward(left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        return module(left, right)

    code = forward.__code__.replace(co_name=f"forward_{uuid.uuid4().hex[:12]}")
    return types.FunctionType(code, forward.__globals__, code.co_name, None, forward.__closure__)


class CompileRuntime(Runtime):
    """``torch.compile`` of the frozen module (autocast inside for bf16); see the module docstring."""

    name = "torch-compile"

    def __init__(self, frozen: FrozenBiView, dtype: str, device: str | torch.device = "cpu",
                 mode: str = "default", freezing: bool = True, cache_entry: Path | None = None,
                 cache_hit: bool | None = None, on_compiled: Callable[[Path], None] | None = None) -> None:
        super().__init__(dtype, device)
        import torch._inductor

        self.module = _Autocast(frozen.to(self.device).eval(), self.device.type, dtype == "bfloat16")
        options = {**torch._inductor.list_mode_options(mode), "freezing": bool(freezing)}
        self._compiled = torch.compile(_compiled_forward(self.module), options=options)
        self.mode, self.freezing = mode, bool(freezing)
        self.cache_entry, self.cache_hit = cache_entry, cache_hit
        self._on_compiled = on_compiled
        self._compiled_classes: set[int] = set()
        t0 = time.perf_counter()
        shape = (1, frozen.window, frozen.num_taxels)
        self(torch.zeros(shape, device=self.device), torch.zeros(shape, device=self.device))  # batch-1 graph, now
        self.prepare_seconds = time.perf_counter() - t0

    @torch.inference_mode()
    def __call__(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        # fresh inference-mode copies (2 x B x T x C floats): dynamo guards on the inputs' kind (inference or
        # normal tensor) and on aliasing (one tensor as both inputs); either would silently recompile
        left, right = left.clone(), right.clone()
        batch_class = 1 if left.shape[0] == 1 else TRACE_BATCH  # B = 1 is its own graph; B >= 2 share one
        if batch_class in self._compiled_classes:
            return tuple(self._compiled(left, right))
        t0 = time.perf_counter()
        cache = _inductor_cache(self.cache_entry) if self.cache_entry is not None else contextlib.nullcontext()
        with cache:
            out = tuple(self._compiled(left, right))
        CONVERSIONS[self.name] += 1
        self._compiled_classes.add(batch_class)
        if self._on_compiled is not None and self.cache_entry is not None:
            self._on_compiled(self.cache_entry)  # record the kernels inductor wrote into the entry
        what = "batch-1" if batch_class == 1 else "dynamic-batch"
        log.info("torch-compile (%s): compiled the %s graph in %.1f s", self.dtype, what, time.perf_counter() - t0)
        return out


def _ov() -> Any:
    try:
        import openvino
    except ImportError as exc:
        raise RuntimeBuildError(f"runtime 'openvino' is not available: {exc} (install the pinned openvino of "
                                "requirements.txt)") from None
    return openvino


@functools.lru_cache(maxsize=1)
def _ov_core() -> Any:
    return _ov().Core()


def convert_to_openvino(frozen: FrozenBiView) -> Any:
    """Trace ``frozen`` (eager fp32, CPU) and convert it to an ``ov.Model``: inputs ``left``, ``right``
    (dynamic batch, T, C), outputs named :data:`~biview_touch_ros.serving.frozen.OUTPUT_NAMES`. Counted in
    :data:`CONVERSIONS`."""
    ov = _ov()
    frozen = frozen.cpu().eval()
    example = tuple(torch.zeros(TRACE_BATCH, frozen.window, frozen.num_taxels) for _ in INPUT_NAMES)
    with torch.no_grad(), warnings.catch_warnings():
        # the shape checks inside forward are constants of the trace (T and C are static; batch-size
        # checks compare two traced sizes that are equal by construction)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # OpenVINO's PyTorch frontend reads TorchScript; torch marks jit.trace deprecated (still supported in 2.13)
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.trace", category=DeprecationWarning)
        traced = torch.jit.trace(frozen, example, check_trace=False)
    shape = ov.PartialShape([-1, frozen.window, frozen.num_taxels])
    model = ov.convert_model(traced, example_input=example, input=[shape] * len(INPUT_NAMES))
    name_ports(model)
    CONVERSIONS["openvino"] += 1
    return model


def read_ov_model(path: str | os.PathLike) -> Any:
    """An ``ov.Model`` read from an IR ``.xml`` or ``.onnx`` file (not compiled)."""
    return _ov_core().read_model(str(path))


def name_ports(model: Any) -> None:
    """Name an ``ov.Model``'s inputs and outputs after :data:`INPUT_NAMES` / :data:`OUTPUT_NAMES`."""
    if len(model.inputs) != len(INPUT_NAMES) or len(model.outputs) != len(OUTPUT_NAMES):
        raise RuntimeBuildError(f"the converted model has {len(model.inputs)} inputs / {len(model.outputs)} outputs, "
                                f"expected {len(INPUT_NAMES)} / {len(OUTPUT_NAMES)}")
    for port, name in zip(model.inputs, INPUT_NAMES, strict=True):
        port.get_tensor().set_names({name})
    for port, name in zip(model.outputs, OUTPUT_NAMES, strict=True):
        port.get_tensor().set_names({name})


class OpenVINORuntime(Runtime):
    """An ``ov.Model`` compiled for the CPU; one infer request (one call at a time)."""

    name = "openvino"

    def __init__(self, model: Any, dtype: str, threads: int, blob_cache: Path | None = None) -> None:
        super().__init__(dtype, "cpu")
        name_ports(model)
        config: dict[str, Any] = {
            "INFERENCE_PRECISION_HINT": OV_PRECISION[dtype],
            "INFERENCE_NUM_THREADS": int(threads),
            "PERFORMANCE_HINT": OV_PERFORMANCE_HINT,
        }
        if blob_cache is not None:
            config["CACHE_DIR"] = str(blob_cache)
        self.threads = int(threads)
        self._compiled = _ov_core().compile_model(model, OV_DEVICE, config)
        self._outputs = []
        for name in OUTPUT_NAMES:
            try:
                self._outputs.append(self._compiled.output(name))
            except RuntimeError:
                raise RuntimeBuildError(f"OpenVINO model has no output named {name!r} (outputs: "
                                        f"{[sorted(o.get_names()) for o in self._compiled.outputs]})") from None
        self._request = self._compiled.create_infer_request()

    def __call__(self, left: Tensor, right: Tensor) -> tuple[Tensor, ...]:
        inputs = {name: x.detach().to("cpu", torch.float32).contiguous().numpy()
                  for name, x in zip(INPUT_NAMES, (left, right), strict=True)}
        res = self._request.infer(inputs, share_inputs=True)
        return tuple(torch.from_numpy(res[port]) for port in self._outputs)

    @classmethod
    def from_frozen(cls, frozen: FrozenBiView, dtype: str, threads: int, cache: RuntimeCache | None) -> OpenVINORuntime:
        """Convert ``frozen`` (or read its IR from a verified ``cache`` entry), compile it.

        A cache entry that fails verification (:meth:`RuntimeCache.open`) or fails to load (OpenVINO
        cannot read or compile it, its IR carries other weights) is named in the log, removed and
        converted again; it is never served.
        """
        t0 = time.perf_counter()
        if cache is None:
            rt = cls(convert_to_openvino(frozen), dtype, threads)
            rt.prepare_seconds = time.perf_counter() - t0
            return rt
        key = cache.key(cls.name, dtype, frozen)
        rt = cls._from_entry(cache, key, dtype, threads)
        hit = rt is not None
        if rt is None:
            model = convert_to_openvino(frozen)
            model.set_rt_info(key["weights"], RT_INFO_WEIGHTS)
            with cache.writing(key) as tmp:
                _ov().save_model(model, str(tmp / IR_FILE), compress_to_fp16=False)
            rt = cls(model, dtype, threads, blob_cache=cache.entry(key) / BLOB_DIR)
        entry = cache.entry(key)
        cache.record(entry)  # the blobs this compile wrote
        rt.prepare_seconds = time.perf_counter() - t0
        rt.cache_entry, rt.cache_hit = entry, hit
        log.info("openvino (%s): %s in %.2f s", dtype, "IR read from the cache" if hit else "converted",
                 rt.prepare_seconds)
        return rt

    @classmethod
    def _from_entry(cls, cache: RuntimeCache, key: Mapping[str, Any], dtype: str,
                    threads: int) -> OpenVINORuntime | None:
        """The runtime compiled from the verified cache entry of ``key``; None: no usable entry (a bad one
        is discarded)."""
        entry = cache.open(key, required=(IR_FILE, IR_WEIGHTS))
        if entry is None:
            return None
        try:
            model = _ov_core().read_model(str(entry / IR_FILE))
            stamped = model.get_rt_info(RT_INFO_WEIGHTS).astype(str) if model.has_rt_info(RT_INFO_WEIGHTS) else None
            if stamped != key["weights"]:
                raise CacheEntryError(f"{IR_FILE} carries weights {stamped!r} (rt_info {'/'.join(RT_INFO_WEIGHTS)}), "
                                    f"this checkpoint's are {key['weights']!r}")
            return cls(model, dtype, threads, blob_cache=entry / BLOB_DIR)
        except Exception as exc:  # noqa: BLE001 - whatever OpenVINO raises on a bad file: named, rebuilt
            text = str(exc).strip().splitlines()
            detail = " / ".join(line.strip() for line in text[:3] if line.strip())
            cache.discard(entry, str(exc) if isinstance(exc, CacheEntryError) else
                          f"it failed to load ({type(exc).__name__}: {detail})")
            return None

    @classmethod
    def from_file(cls, path: str | os.PathLike, dtype: str, threads: int) -> OpenVINORuntime:
        """Read an exported model (OpenVINO IR ``.xml`` or ``.onnx``) and compile it."""
        t0 = time.perf_counter()
        model = _ov_core().read_model(str(path))
        name_ports(model)
        rt = cls(model, dtype, threads)
        rt.prepare_seconds = time.perf_counter() - t0
        return rt


# ============================================================================== builders
def _threads(threads: int | None) -> int:
    return int(threads) if threads and threads > 0 else int(torch.get_num_threads())


def _set_torch_threads(threads: int | None) -> None:
    if threads and threads > 0 and torch.get_num_threads() != int(threads):
        torch.set_num_threads(int(threads))  # process-wide: torch has one intra-op pool
        log.info("torch intra-op threads set to %d", int(threads))


def _build_torch(frozen: FrozenBiView, *, dtype: str, device: str, threads: int | None, cache: RuntimeCache,
                 settings: RuntimeSettings) -> Runtime:
    _set_torch_threads(threads)
    return TorchRuntime(frozen, dtype, device)


def _build_compile(frozen: FrozenBiView, *, dtype: str, device: str, threads: int | None, cache: RuntimeCache,
                   settings: RuntimeSettings) -> Runtime:
    """A torch-compile runtime whose inductor cache is a verified entry (see :class:`CompileRuntime`)."""
    _set_torch_threads(threads)
    tc = settings.torch_compile
    key = cache.key("torch-compile", dtype, frozen, {"mode": tc.mode, "freezing": tc.freezing, "device": str(device)})
    entry = cache.open(key)
    if entry is not None:
        try:
            return CompileRuntime(frozen, dtype, device, tc.mode, tc.freezing, cache_entry=entry, cache_hit=True,
                                  on_compiled=cache.record)
        except Exception as exc:  # noqa: BLE001 - a cached kernel inductor cannot load: named, rebuilt
            cache.discard(entry, f"compiling from it failed ({type(exc).__name__}: {str(exc).strip()[:200]})")
    with cache.writing(key):
        pass  # an entry with its key record; inductor fills it, each compile is recorded
    return CompileRuntime(frozen, dtype, device, tc.mode, tc.freezing, cache_entry=cache.entry(key), cache_hit=False,
                          on_compiled=cache.record)


def _build_openvino(frozen: FrozenBiView, *, dtype: str, device: str, threads: int | None, cache: RuntimeCache,
                    settings: RuntimeSettings) -> Runtime:
    if torch.device(device).type != "cpu":
        raise RuntimeBuildError(f"runtime 'openvino' runs on the CPU, not on device {device!r}")
    _ov()
    return OpenVINORuntime.from_frozen(frozen, dtype, _threads(threads), cache)


#: runtime name -> builder(frozen, *, dtype, device, threads, cache, settings) -> Runtime (tests may wrap one)
BUILDERS: dict[str, Callable[..., Runtime]] = {
    "torch": _build_torch,
    "torch-compile": _build_compile,
    "openvino": _build_openvino,
}


def load_runtime_settings(settings: RuntimeSettings | str | os.PathLike | None = None) -> RuntimeSettings:
    """``settings`` itself, or ``config/runtimes.yaml`` (or the file ``settings`` names)."""
    if isinstance(settings, RuntimeSettings):
        return settings
    return RuntimeSettings.load(settings)


def build_runtime(name: str, frozen: FrozenBiView, *, dtype: str | torch.dtype | None = "auto",
                  device: str | torch.device = "cpu", threads: int | None = None,
                  cache_dir: str | os.PathLike | None = None,
                  settings: RuntimeSettings | str | os.PathLike | None = None) -> Runtime:
    """Build one runtime of ``frozen`` (converted / compiled now or loaded from the disk cache).

    Args:
        name: ``torch`` | ``torch-compile`` | ``openvino``.
        dtype: ``auto`` | ``float32`` | ``bfloat16`` (:func:`resolve_runtime_dtype`).
        threads: OpenVINO's ``INFERENCE_NUM_THREADS`` (None: torch's current thread count); for the
            torch runtimes, a value sets torch's (process-wide) intra-op thread count.
        cache_dir: cache root (:func:`resolve_cache_root`).
        settings: ``config/runtimes.yaml`` (or another file, or loaded settings).

    Raises:
        RuntimeBuildError: an unknown runtime, a missing package, an unsupported device, a failed conversion.
    """
    if name not in BUILDERS:
        raise RuntimeBuildError(f"unknown runtime {name!r}: expected one of {list(RUNTIME_CHOICES)}")
    s = load_runtime_settings(settings)
    d = resolve_runtime_dtype(name, dtype)
    cache = RuntimeCache(resolve_cache_root(cache_dir, s))
    try:
        return BUILDERS[name](frozen, dtype=d, device=str(device), threads=threads, cache=cache, settings=s)
    except RuntimeBuildError:
        raise
    except Exception as exc:  # noqa: BLE001 - a conversion / compile failure, in words
        raise RuntimeBuildError(f"runtime {name!r} ({d}) could not be built: {type(exc).__name__}: "
                                f"{str(exc).strip().splitlines()[0] if str(exc).strip() else ''}") from exc


# ============================================================================== checks
@dataclass(frozen=True)
class RuntimeCheck:
    """A runtime's outputs on the reference window vs eager fp32.

    Attributes:
        runtime, dtype: what was checked.
        max_abs_diff: output name -> max abs difference (probabilities unitless, force in N).
        tolerance: output name -> the allowed maximum.
        tolerance_keys: output name -> where that tolerance is written (file and key path).
        reference: where the reference window came from (:meth:`Reference.describe`).
    """

    runtime: str
    dtype: str
    max_abs_diff: Mapping[str, float]
    tolerance: Mapping[str, float]
    tolerance_keys: Mapping[str, str]
    reference: str

    @property
    def passed(self) -> bool:
        """Every output within its tolerance."""
        return not self.failures()

    def failures(self) -> list[str]:
        """One message per output beyond its tolerance (runtime, output, difference, tolerance)."""
        return [
            f"runtime {self.runtime!r} ({self.dtype}): output {name!r} differs from eager fp32 on the reference "
            f"window by {self.max_abs_diff[name]:.3g} (max abs), above its tolerance {self.tolerance[name]:.3g} "
            f"({self.tolerance_keys[name]}); reference {self.reference}"
            for name in OUTPUT_NAMES if not self.max_abs_diff[name] <= self.tolerance[name]
        ]

    def summary(self) -> str:
        """``phase 3.1e-04, contact ...`` (max abs difference per output)."""
        return ", ".join(f"{n} {self.max_abs_diff[n]:.2g}" for n in OUTPUT_NAMES)


def check_runtime(runtime: Callable[[Tensor, Tensor], Sequence[Tensor]], reference: Reference,
                  settings: RuntimeSettings | str | os.PathLike | None = None, *, name: str | None = None,
                  dtype: str | None = None, batch_sizes: Sequence[int] = (1,)) -> RuntimeCheck:
    """Run ``runtime`` on the reference window and compare every output with eager fp32's.

    Args:
        runtime: a :class:`Runtime` (or any callable with the same contract; then give ``name``, ``dtype``).
        batch_sizes: the window repeated to these batch sizes; the worst difference over all rows counts.
    """
    s = load_runtime_settings(settings)
    rt_name = name or getattr(runtime, "name", "")
    rt_dtype = dtype or getattr(runtime, "dtype", "float32")
    if rt_name not in RUNTIME_NAMES:
        raise RuntimeBuildError(f"no tolerances for runtime {rt_name!r} (known: {list(RUNTIME_NAMES)})")
    tol = s.tolerance(rt_name, rt_dtype)
    worst = {n: 0.0 for n in OUTPUT_NAMES}
    device = getattr(runtime, "device", torch.device("cpu"))
    for b in batch_sizes:
        left = reference.left.repeat(b, 1, 1).to(device)
        right = reference.right.repeat(b, 1, 1).to(device)
        out = dict(zip(OUTPUT_NAMES, runtime(left, right), strict=True))
        for i in range(b):
            row = {k: v[i:i + 1] for k, v in out.items()}
            for k, v in max_abs_diff(row, reference).items():
                worst[k] = max(worst[k], v) if not math.isnan(v) else math.inf
    tolerance = {n: float(getattr(tol, output_kind(n))) for n in OUTPUT_NAMES}
    keys = {n: s.tolerance_key(rt_name, rt_dtype, output_kind(n)) for n in OUTPUT_NAMES}
    return RuntimeCheck(rt_name, rt_dtype, worst, tolerance, keys, reference.describe())


def time_runtime(runtime: Callable[[Tensor, Tensor], Sequence[Tensor]], reference: Reference, warmup: int,
                 iterations: int) -> float:
    """Median wall time (ms) of one batch-1 call on the reference window, after ``warmup`` calls."""
    device = getattr(runtime, "device", torch.device("cpu"))
    left, right = reference.left.to(device), reference.right.to(device)
    for _ in range(max(0, warmup)):
        runtime(left, right)
    times = []
    for _ in range(max(1, iterations)):
        t0 = time.perf_counter()
        runtime(left, right)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(statistics.median(times))


# ============================================================================== selection
@dataclass
class CandidateResult:
    """One runtime tried by :func:`prepare_runtime` (``auto``: every candidate; otherwise the one asked for)."""

    runtime: str
    dtype: str
    prepare_seconds: float | None = None
    latency_ms: float | None = None
    check: RuntimeCheck | None = None
    error: str | None = None
    chosen: bool = False

    def line(self) -> str:
        """One log / report line."""
        head = f"{self.runtime} ({self.dtype})"
        if self.error:
            return f"{head}: refused: {self.error}"
        parts = []
        if self.latency_ms is not None:
            parts.append(f"{self.latency_ms:.2f} ms at batch 1")
        if self.prepare_seconds is not None:
            parts.append(f"prepared in {self.prepare_seconds:.2f} s")
        if self.check is not None:
            parts.append(f"max abs diff {self.check.summary()}")
        return f"{head}{' <- chosen' if self.chosen else ''}: " + "; ".join(parts)


@dataclass
class Selection:
    """What :func:`prepare_runtime` settled on."""

    requested: str
    runtime: Runtime
    check: RuntimeCheck
    candidates: list[CandidateResult] = field(default_factory=list)

    def summary(self) -> str:
        """``openvino (bfloat16, ...) chosen by auto; checked: phase 3e-04, ...``."""
        how = f"chosen by {AUTO} among {len(self.candidates)}" if self.requested == AUTO else "requested"
        return f"{self.runtime.describe()}, {how}; max abs diff vs eager fp32: {self.check.summary()}"


def _candidates(requested: str, dtype: str | torch.dtype | None, settings: RuntimeSettings) -> list[tuple[str, str]]:
    want = dtype_name(dtype)
    if requested != AUTO:
        return [(requested, want)]
    out: list[tuple[str, str]] = []
    for c in settings.auto.candidates:
        pair = (c.runtime, c.dtype if want == "auto" else want)
        if pair not in out:
            out.append(pair)
    return out


def prepare_runtime(requested: str, frozen: FrozenBiView, reference: Reference, *,
                    dtype: str | torch.dtype | None = "auto", device: str | torch.device = "cpu",
                    threads: int | None = None, cache_dir: str | os.PathLike | None = None,
                    settings: RuntimeSettings | str | os.PathLike | None = None) -> Selection:
    """Build the requested runtime (or, for ``auto``, the fastest passing candidate) and check it.

    Args:
        requested: ``torch`` | ``torch-compile`` | ``openvino`` | ``auto``.
        dtype: ``auto`` (each runtime's default; for ``auto`` the candidates' own dtypes) or a dtype
            every candidate then uses.
        others: see :func:`build_runtime`.

    Raises:
        RuntimeCheckError: the requested runtime (every ``auto`` candidate) disagrees with eager fp32
            beyond its tolerance; RuntimeBuildError: it cannot be built (no ``auto`` candidate could).
    """
    if requested not in RUNTIME_CHOICES:
        raise RuntimeBuildError(f"unknown runtime {requested!r}: expected one of {list(RUNTIME_CHOICES)}")
    s = load_runtime_settings(settings)
    results: list[CandidateResult] = []
    built: list[tuple[Runtime, CandidateResult]] = []
    for name, want in _candidates(requested, dtype, s):
        res = CandidateResult(name, resolve_runtime_dtype(name, want))
        results.append(res)
        try:
            rt = build_runtime(name, frozen, dtype=res.dtype, device=device, threads=threads, cache_dir=cache_dir,
                               settings=s)
        except RuntimeBuildError as exc:
            if requested != AUTO:
                raise
            res.error = str(exc)
            log.warning("runtime auto: candidate %s (%s) skipped: %s", name, res.dtype, exc)
            continue
        res.prepare_seconds = rt.prepare_seconds
        res.check = check_runtime(rt, reference, s)
        if not res.check.passed:
            res.error = "; ".join(res.check.failures())
            if requested != AUTO:
                raise RuntimeCheckError(f"{res.error}. Use another runtime or dtype, or raise the tolerance in "
                                        f"{s.source} after checking the outputs")
            log.warning("runtime auto: candidate refused: %s", res.error)
            continue
        built.append((rt, res))
    if not built:
        raise RuntimeCheckError(f"runtime {AUTO}: no candidate passed the check against eager fp32 on the "
                                "reference window: " + " | ".join(r.line() for r in results))
    if requested == AUTO:
        for rt, res in built:
            res.latency_ms = time_runtime(rt, reference, s.auto.warmup_iterations, s.auto.timing_iterations)
        rt, res = min(built, key=lambda pair: pair[1].latency_ms)
    else:
        rt, res = built[0]
    res.chosen = True
    sel = Selection(requested, rt, res.check, results)  # type: ignore[arg-type]
    if requested == AUTO:
        log.info("runtime auto: %s", " | ".join(r.line() for r in results))
    log.info("runtime: %s", sel.summary())
    return sel


def candidate_rows(selection: Selection) -> list[dict[str, Any]]:
    """The candidates as plain rows (JSON-ready)."""
    rows = []
    for r in selection.candidates:
        row = dataclasses.asdict(r)
        row["check"] = None if r.check is None else {"max_abs_diff": dict(r.check.max_abs_diff),
                                                    "tolerance": dict(r.check.tolerance)}
        rows.append(row)
    return rows
