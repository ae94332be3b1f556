"""``config/bench.yaml`` -> :class:`BenchSettings`: the inference benchmark's keys.

One declared table (:mod:`biview_touch_ros.core.schema`) for ``biview-touch bench``
(:mod:`biview_touch_ros.serving.bench`). The file's ``train:`` section belongs to ``bench --train``:
here it is an unchecked mapping; :class:`biview_touch_ros.train.bench_settings.BenchFileSettings`
reads the whole file with that section validated. No torch import.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from biview_touch_ros.core.schema import Field, Settings, fail
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.serving.runtime_settings import RUNTIME_NAMES

__all__ = ["DTYPES", "RUNTIMES", "BenchSettings", "RuntimeCell"]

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
class BenchSettings(Settings):
    """``config/bench.yaml``: inference latency / throughput cells (``train:`` passed on unchecked)."""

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
        "train": Field("any_map", optional=True,
                       doc="bench --train settings, validated by train/bench_settings.py (absent: bench --train is"
                           " unavailable)"),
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
    train: Any

    def validate(self, source: str) -> None:
        """Cells unique; thread counts unique."""
        seen: list[tuple[str, str]] = []
        for i, c in enumerate(self.cells):
            if (c.runtime, c.dtype) in seen:
                raise fail(source, f"cells[{i}]", f"{c.runtime}/{c.dtype} is repeated (expected unique cells)")
            seen.append((c.runtime, c.dtype))
        if len(set(self.threads)) != len(self.threads):
            raise fail(source, "threads", f"{list(self.threads)} repeats a thread count")
