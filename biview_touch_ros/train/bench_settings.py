"""The ``train:`` section of ``config/bench.yaml`` (``biview-touch bench --train``) -> :class:`TrainBenchSettings`.

:class:`BenchFileSettings` reads the whole file: the inference keys of
:class:`~biview_touch_ros.serving.bench_settings.BenchSettings` plus this section, validated (errors name
``train.<key>``). :func:`train_bench_settings` applies the ``bench --train`` options. No torch import.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from biview_touch_ros.core.schema import ConfigError, Field, Settings, fail
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.model.attention_paths import COMPILED_ATTENTION
from biview_touch_ros.serving.bench_settings import BenchSettings
from biview_touch_ros.train.config import DELTA_SOURCES  # no torch import either

__all__ = ["BenchFileSettings", "Candidate", "TrainBenchSettings", "train_bench_settings"]


@dataclass(frozen=True)
class Candidate(Settings):
    """One execution path of ``bench --train`` (one entry of ``train.candidates``)."""

    TABLE: ClassVar = {
        "name": Field("str", doc="row label (unique; --candidates selects by it)"),
        "dtype": Field("choice", choices=COMPUTE_DTYPES, doc="compute dtype (bfloat16: bf16 compute copies)"),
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
class BenchFileSettings(BenchSettings):
    """All of ``config/bench.yaml``: the inference keys and the ``train:`` section, both validated."""

    TABLE: ClassVar = {
        **BenchSettings.TABLE,
        "train": Field("map", record=TrainBenchSettings, optional=True,
                       doc="bench --train settings (absent: bench --train is unavailable)"),
    }

    train: TrainBenchSettings | None

    def validate(self, source: str) -> None:
        """The inference keys' rules, then the ``train:`` section's own."""
        super().validate(source)
        if self.train is not None:
            self.train.validate(source, "train.")


def train_bench_settings(opts: BenchFileSettings, source: str, *, config: str | None = None,
                         rounds: int | None = None, candidates: Sequence[str] | None = None) -> TrainBenchSettings:
    """The ``train:`` section of ``opts`` with the ``bench --train`` options applied.

    Args:
        source: the bench file (named in errors).
        config: train settings the candidates run (overrides ``train.config``).
        rounds: interleaved repetitions (overrides ``train.rounds``).
        candidates: names of the candidates to run, in this order (the first is the baseline).

    Raises:
        ConfigError: no ``train:`` section, or a candidate name the file does not have.
    """
    settings = opts.train
    if settings is None:
        raise ConfigError(f"{source}: train: missing (bench --train needs the train: section)")
    changes: dict[str, object] = {}
    if config:
        changes["config"] = config
    if rounds:
        changes["rounds"] = rounds
    if candidates:
        by_name = {c.name: c for c in settings.candidates}
        unknown = [n for n in candidates if n not in by_name]
        if unknown:
            raise ConfigError(f"--candidates: unknown {unknown}; bench.yaml has {list(by_name)}")
        changes["candidates"] = [by_name[n] for n in candidates]
    return settings.replace("bench --train options", **changes) if changes else settings
