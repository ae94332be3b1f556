"""``config/runtimes.yaml`` -> :class:`RuntimeSettings`: tolerances, the ``auto`` candidates, caches.

The inference runtimes themselves live in :mod:`biview_touch_ros.serving.runtimes`; this module only
declares the file's keys (:mod:`biview_touch_ros.core.schema`), so it imports neither torch nor
OpenVINO.

Tolerances are the largest max-abs difference a runtime's outputs may have from eager fp32 on a
checkpoint's reference window (:mod:`biview_touch_ros.serving.reference`), per runtime and compute dtype,
one for the probability outputs (phase, contact, transition, wrist; unitless, in [0, 1]) and one
for the force regression (newtons).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from biview_touch_ros.core.schema import Field, Settings, fail
from biview_touch_ros.core.vocab import DTYPE_CHOICES

__all__ = ["AUTO", "COMPILE_MODES", "DTYPE_CHOICES", "RUNTIME_CHOICES", "RUNTIME_NAMES", "AutoSettings", "Candidate",
           "CompileSettings", "DtypeTolerances", "RuntimeSettings", "Tolerance"]

#: the concrete runtimes (each has tolerances)
RUNTIME_NAMES: tuple[str, ...] = ("torch", "torch-compile", "openvino")
#: ``auto``: the fastest candidate that passes the numerical check
AUTO = "auto"
#: what a caller may ask for (node parameter ``runtime``, ``--runtime``)
RUNTIME_CHOICES: tuple[str, ...] = (*RUNTIME_NAMES, AUTO)
#: compute dtypes; ``auto`` = bfloat16 where the CPU computes it natively (AMX / AVX512-BF16) for the
#: compiled runtimes, float32 for eager torch and elsewhere
#: torch.compile modes (``torch._inductor.list_mode_options``)
COMPILE_MODES: tuple[str, ...] = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


def _tolerance(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, doc=doc)


@dataclass(frozen=True)
class Tolerance(Settings):
    """Max abs difference from eager fp32 one runtime x dtype may have on the reference window."""

    TABLE: ClassVar = {
        "probability": _tolerance("phase / contact / transition / wrist probabilities (unitless)"),
        "force_n": _tolerance("force regression (newtons)"),
    }

    probability: float
    force_n: float


@dataclass(frozen=True)
class DtypeTolerances(Settings):
    """One runtime's tolerances per compute dtype."""

    TABLE: ClassVar = {
        "float32": Field("map", record=Tolerance, doc="float32 compute"),
        "bfloat16": Field("map", record=Tolerance, doc="bfloat16 compute"),
    }

    float32: Tolerance
    bfloat16: Tolerance


@dataclass(frozen=True)
class Candidate(Settings):
    """One entry of ``auto.candidates``."""

    TABLE: ClassVar = {
        "runtime": Field("choice", choices=RUNTIME_NAMES, doc="runtime to try"),
        "dtype": Field("choice", choices=DTYPE_CHOICES, doc="its compute dtype (auto: bf16 where the CPU has it)"),
    }

    runtime: str
    dtype: str


@dataclass(frozen=True)
class AutoSettings(Settings):
    """The ``auto:`` section: candidates and how they are timed at configure time (batch 1)."""

    TABLE: ClassVar = {
        "candidates": Field("list", item=Field("map", record=Candidate), min_len=1,
                            doc="runtimes auto tries; the fastest that passes the check serves"),
        "warmup_iterations": Field("int", lo=0, doc="untimed calls per candidate on the reference window"),
        "timing_iterations": Field("int", lo=1, doc="timed calls per candidate (median)"),
    }

    candidates: tuple[Candidate, ...]
    warmup_iterations: int
    timing_iterations: int


@dataclass(frozen=True)
class CompileSettings(Settings):
    """The ``torch_compile:`` section."""

    TABLE: ClassVar = {
        "mode": Field("choice", choices=COMPILE_MODES, doc="torch.compile mode"),
        "freezing": Field("bool", doc="inductor freezing: weights folded into the graph as constants"),
    }

    mode: str
    freezing: bool


@dataclass(frozen=True)
class RuntimeSettings(Settings):
    """``config/runtimes.yaml``: tolerances per runtime and dtype, the ``auto`` candidates, the cache."""

    TABLE: ClassVar = {
        "tolerances": Field("str_map", item=Field("map", record=DtypeTolerances),
                            doc=f"runtime ({', '.join(RUNTIME_NAMES)}) -> dtype -> tolerance"),
        "auto": Field("map", record=AutoSettings, doc="runtime: auto"),
        "torch_compile": Field("map", record=CompileSettings, doc="the torch-compile runtime"),
        "cache_dir": Field("str", empty_ok=True, doc="converted / compiled models; empty = $BIVIEW_TOUCH_CACHE_DIR, "
                           "else $XDG_CACHE_HOME/biview_touch_ros, else ~/.cache/biview_touch_ros"),
    }
    FILE: ClassVar[str] = "runtimes.yaml"
    WHAT: ClassVar[str] = "runtime settings"
    source: ClassVar[str] = "<dict>"

    tolerances: Any
    auto: AutoSettings
    torch_compile: CompileSettings
    cache_dir: str

    @classmethod
    def from_dict(cls, doc: Any, source: str = "runtime settings") -> RuntimeSettings:
        """Validate ``doc``; the instance remembers ``source`` (tolerance messages name the file)."""
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        return obj

    def validate(self, source: str) -> None:
        """Tolerances for exactly the known runtimes; candidates unique."""
        unknown = sorted(set(self.tolerances) - set(RUNTIME_NAMES))
        if unknown:
            raise fail(source, "tolerances", f"unknown runtime(s) {unknown} (expected {list(RUNTIME_NAMES)})")
        missing = [r for r in RUNTIME_NAMES if r not in self.tolerances]
        if missing:
            raise fail(source, "tolerances", f"missing runtime(s) {missing} (every runtime needs its tolerances)")
        seen: list[tuple[str, str]] = []
        for i, c in enumerate(self.auto.candidates):
            if (c.runtime, c.dtype) in seen:
                raise fail(source, f"auto.candidates[{i}]",
                           f"{c.runtime} / {c.dtype} is repeated (expected distinct candidates)")
            seen.append((c.runtime, c.dtype))

    def tolerance(self, runtime: str, dtype: str) -> Tolerance:
        """The tolerance of ``runtime`` computing in ``dtype`` (``float32`` | ``bfloat16``)."""
        return getattr(self.tolerances[runtime], dtype)

    def tolerance_key(self, runtime: str, dtype: str, output_kind: str) -> str:
        """Where a tolerance is written: ``<file> tolerances.<runtime>.<dtype>.<probability|force_n>``."""
        return f"{self.source} tolerances.{runtime}.{dtype}.{output_kind}"
