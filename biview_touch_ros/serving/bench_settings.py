"""``config/bench.yaml`` -> :class:`BenchSettings`: the inference benchmark and its ``train:`` section.

One declared table for the whole file (:mod:`biview_touch_ros.core.schema`): ``biview-touch bench``
(``bench.py``) reads the inference keys, ``bench --train`` (``train/trainbench.py``) the
:class:`TrainBenchSettings` record of the ``train:`` section. No torch import.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from biview_touch_ros.core.schema import Field, Settings, fail
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.model.attention_paths import COMPILED_ATTENTION
from biview_touch_ros.serving.runtime_settings import RUNTIME_NAMES
from biview_touch_ros.train.config import DELTA_SOURCES  # no torch import either

__all__ = ["DTYPES", "RUNTIMES", "BenchSettings", "Candidate", "RuntimeCell", "TrainBenchSettings"]

DTYPES = COMPUTE_DTYPES
RUNTIMES = RUNTIME_NAMES  #: the runtimes a cell may name (one list: runtime_settings.py, no torch import)


@dataclass(frozen=True)
class RuntimeCell(Settings):
    """One runtime x dtype of ``biview-touch bench`` (one entry of ``cells``)."""

    TABLE: ClassVar = {
        "runtime": Field("choice", choices=RUNTIMES, doc="torch (eager) | torch-compile | openvino"),
        "dtype": Field("choice", choices=DTYPES, doc="compute dtype (torch: bfloat16 = autocast)"),
    }

    runtime: str
    dtype: str


@dataclass(frozen=True)
class Candidate(Settings):
    """One execution path of ``bench --train`` (one entry of ``train.candidates``)."""

    TABLE: ClassVar = {
        "name": Field("str", doc="row label (unique; --candidates selects by it)"),
        "dtype": Field("choice", choices=DTYPES, doc="compute dtype (bfloat16: bf16 compute copies)"),
        "threads": Field("int", lo=1, doc="intra-op threads per process"),
        "ranks": Field("int", lo=1, doc="DDP processes (gloo)"),
        "compile": Field("bool", doc="torch.compile the student step and the teacher"),
        "delta_source": Field("choice", choices=DELTA_SOURCES, optional=True, default="independent",
                              doc="Delta-source sampler (train settings' delta_source): independent | batch_partner;"
                                  " losses are compared with an eager fp32 run of the same sampler"),
        "compiled_attention": Field("choice", choices=COMPILED_ATTENTION, optional=True, default="elementwise",
                                    doc="path of compiled fp32 attention over short keys: elementwise (inductor-fused,"
                                        " the default) | sdpa (the ATen kernel, as before); no effect uncompiled"),
    }

    name: str
    dtype: str
    threads: int
    ranks: int
    compile: bool
    delta_source: str
    compiled_attention: str

    @property
    def is_loss_reference(self) -> bool:
        """Eager fp32 in one process (any threads): what the losses of its sampler's candidates are compared with."""
        return self.dtype == "float32" and not self.compile and self.ranks == 1


@dataclass(frozen=True)
class TrainBenchSettings(Settings):
    """The ``train:`` section of ``config/bench.yaml``: pretraining throughput per execution path."""

    TABLE: ClassVar = {
        "config": Field("str", doc="train settings (config/train_<name>.yaml or a path) the candidates run"),
        "batch_size": Field("int", lo=2, doc="global batch in windows"),
        "warmup_steps": Field("int", lo=0, doc="untimed steps (allocator warm-up, torch.compile compilation)"),
        "steps": Field("int", lo=1, doc="timed optimizer steps"),
        "rounds": Field("int", lo=1, doc="interleaved repetitions (median reported)"),
        "timeout_s": Field("float", lo=0.0, lo_open=True, doc="per candidate process, seconds"),
        "candidates": Field("list", item=Field("map", record=Candidate), min_len=1,
                            doc="execution paths; the first is the baseline of the ratios; losses are compared with"
                                " the first eager fp32 1-rank candidate of the same delta_source (one is added, run"
                                " once, when the list has none)"),
    }
    WHAT: ClassVar[str] = "bench train settings"

    config: str
    batch_size: int
    warmup_steps: int
    steps: int
    rounds: int
    timeout_s: float
    candidates: tuple[Candidate, ...]

    def validate(self, source: str, prefix: str = "") -> None:
        """Candidate names are unique (``prefix``: this section's key path in ``bench.yaml``)."""
        seen: list[str] = []
        for i, c in enumerate(self.candidates):
            if c.name in seen:
                raise fail(source, f"{prefix}candidates[{i}].name",
                           f"{c.name!r} is repeated (expected unique candidate names)")
            seen.append(c.name)


@dataclass(frozen=True)
class BenchSettings(Settings):
    """``config/bench.yaml``: inference latency / throughput cells, and the ``train:`` section."""

    TABLE: ClassVar = {
        "configs": Field("list", item=Field("str"), min_len=1,
                         doc="model configs (config/model_<name>.yaml) to measure"),
        "cells": Field("list", item=Field("map", record=RuntimeCell), min_len=1,
                       doc="runtime x dtype cells, each measured for every config, thread count and batch size"),
        "threads": Field("list", item=Field("int", lo=1), min_len=1,
                         doc="thread counts (torch intra-op / OpenVINO INFERENCE_NUM_THREADS); the first is the"
                             " baseline of the ratios"),
        "rounds": Field("int", lo=1, doc="interleaved timing rounds over all cells"),
        "batch_sizes": Field("list", item=Field("int", lo=1), min_len=1,
                             doc="batch 1 = online latency; > 1 = offline throughput"),
        "warmup_iters": Field("int", lo=0, doc="untimed calls per cell"),
        "min_iters": Field("int", lo=1, doc="timed calls per cell, at least"),
        "max_seconds": Field("float", lo=0.0, doc="per cell: stop after this much measured time once min_iters ran"),
        "roofline_matmul_n": Field("int", lo=1, doc="square matmul size for the measured fp32 / bf16 roofline"),
        "roofline_seconds": Field("float", lo=0.0, lo_open=True, doc="measuring time of each roofline, seconds"),
        "train": Field("map", record=TrainBenchSettings, optional=True,
                       doc="bench --train settings (absent: bench --train is unavailable)"),
    }
    FILE: ClassVar[str] = "bench.yaml"
    WHAT: ClassVar[str] = "bench settings"

    configs: tuple[str, ...]
    cells: tuple[RuntimeCell, ...]
    threads: tuple[int, ...]
    rounds: int
    batch_sizes: tuple[int, ...]
    warmup_iters: int
    min_iters: int
    max_seconds: float
    roofline_matmul_n: int
    roofline_seconds: float
    train: TrainBenchSettings | None

    def validate(self, source: str) -> None:
        """Cells unique; eager fp32 is measured (the ratios' baseline); the ``train:`` section's own rules."""
        seen: list[tuple[str, str]] = []
        for i, c in enumerate(self.cells):
            if (c.runtime, c.dtype) in seen:
                raise fail(source, f"cells[{i}]", f"{c.runtime}/{c.dtype} is repeated (expected unique cells)")
            seen.append((c.runtime, c.dtype))
        if len(set(self.threads)) != len(self.threads):
            raise fail(source, "threads", f"{list(self.threads)} repeats a thread count")
        if self.train is not None:
            self.train.validate(source, "train.")
