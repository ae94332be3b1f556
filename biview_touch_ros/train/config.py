"""Pretraining settings: ``config/train_*.yaml`` -> :class:`TrainConfig`, declared by a table.

Every key is validated through :mod:`biview_touch_ros.core.schema`: unknown and missing keys are errors and
each message names the file, the key, the value and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

from biview_touch_ros.core.schema import ConfigError, Field, Settings, fail
from biview_touch_ros.core.vocab import DTYPE_CHOICES

__all__ = ["DELTA_SOURCES", "DTYPES", "VARIANTS", "ConfigError", "TrainConfig"]

VARIANTS = ("cross", "dense", "within", "no_sync", "no_layout")
DTYPES = DTYPE_CHOICES
DELTA_SOURCES = ("independent", "batch_partner")  #: the Delta-source samplers of train/batches.py


@dataclass(frozen=True)
class TrainConfig(Settings):
    """Pretraining settings (``config/train_*.yaml``); the meaning and unit of each key: :attr:`TABLE`.

    ``variant`` picks the backbone and objective: ``cross`` (BiView-Touch, cross-attention decoder),
    ``dense`` (dense-fusion decoder), ``within`` (within-hand EMA baseline: within-hand decoder, no
    contralateral input, so only L_comp), ``no_sync`` / ``no_layout`` (cross decoder without
    L_sync / L_layout).

    ``delta_source`` picks how L_sync's time-shifted source is sampled (``train/batches.py``):
    ``independent`` (default; drawn per window and step, encoded separately: 3B encoder windows) or
    ``batch_partner`` (the same constraint drawn jointly with the batch: same-session pairs >=
    ``delta_min_shift_frames`` apart, each member's Delta source is its partner's + source, so the
    encoder runs over 2B windows). A file without the key means ``independent``.

    Cross-field rules: the run length is ``steps`` or ``epochs`` (at least one not null);
    ``warmup_steps < steps``; ``plateau_patience`` needs the online probe (``probe_every > 0``);
    ``batch_partner`` needs an even ``batch_size`` (and an even batch per DDP rank).
    """

    TABLE: ClassVar = {
        "model": Field("str", doc="model config name (config/model_<name>.yaml) or a YAML path"),
        "objective": Field("str", nullable=True, doc="objective YAML path; null = the shipped config/objective.yaml"),
        "variant": Field("choice", choices=VARIANTS, doc="backbone and objective (see TrainConfig)"),
        "seed": Field("int", lo=0, doc="model init, data order, masks, Delta sources and permutations derive from it"),
        "split": Field("str", doc="window-cache split the backbone is pretrained on"),
        "steps": Field("int", lo=1, nullable=True,
                       doc="optimizer steps (length of the LR and EMA-momentum schedules), or null for epochs"),
        "epochs": Field("float", lo=0.0, lo_open=True, hi=1e6, nullable=True,
                        doc="run length in epochs of the split: steps = ceil(epochs * windows / batch_size)"),
        "batch_size": Field("int", lo=2, doc="global batch in windows (split evenly over DDP ranks)"),
        "lr": Field("float", lo=0.0, lo_open=True, hi=1.0, doc="AdamW peak learning rate"),
        "weight_decay": Field("float", lo=0.0, hi=10.0, doc="AdamW weight decay on weight matrices"),
        "betas": Field("vec", n=2, lo=0.0, hi=1.0, hi_open=True, doc="AdamW betas"),
        "warmup_steps": Field("int", lo=0, doc="linear LR warm-up steps from 0, then cosine decay"),
        "min_lr_ratio": Field("float", lo=0.0, hi=1.0, doc="final LR as a fraction of the peak"),
        "grad_clip": Field("float", lo=0.0, doc="global gradient-norm clip (0 = off)"),
        "delta_min_shift_frames": Field("int", lo=1, doc="Delta source: same session, window end at least this many"
                                                         " frames away"),
        "delta_source": Field("choice", choices=DELTA_SOURCES, optional=True, default="independent",
                              doc="Delta source sampler: independent (per window, 3B encoder windows) |"
                                  " batch_partner (a same-session batch partner's + source, 2B)"),
        "stats_windows": Field("int", lo=2, doc="training windows used for the per-taxel input mean / std"),
        "std_floor_ratio": Field("float", lo=0.0, hi=1.0, doc="per-taxel std floor = this * median taxel std"),
        "log_every": Field("int", lo=1, doc="steps between metrics-log lines"),
        "checkpoint_every": Field("int", lo=1, doc="steps between resumable training-state saves"),
        "snapshot_every": Field("int", lo=0, doc="steps between kept backbone snapshots (0 = none)"),
        "dtype": Field("choice", choices=DTYPES,
                       doc="compute dtype: auto (bfloat16 where the CPU has AMX-BF16 / AVX512-BF16, else float32)"
                           " | float32 | bfloat16 (bf16 compute copies, fp32 master weights)"),
        "probe_every": Field("int", lo=0, doc="steps between online probes (0 = off)"),
        "probe_windows": Field("int", lo=8, doc="fixed windows of probe_split the online probe uses"),
        "probe_split": Field("str", doc="cache split of the online probe (never the test split)"),
        "plateau_patience": Field("int", lo=0, doc="stop after this many online probes without a better phase score"
                                                   " (0 = never)"),
    }
    PATTERN: ClassVar[str] = "train_{name}.yaml"

    model: str
    objective: str | None
    variant: str
    seed: int
    split: str
    steps: int | None
    epochs: float | None
    batch_size: int
    lr: float
    weight_decay: float
    betas: tuple[float, float]
    warmup_steps: int
    min_lr_ratio: float
    grad_clip: float
    delta_min_shift_frames: int
    delta_source: str
    stats_windows: int
    std_floor_ratio: float
    log_every: int
    checkpoint_every: int
    snapshot_every: int
    dtype: str
    probe_every: int
    probe_windows: int
    probe_split: str
    plateau_patience: int

    @classmethod
    def default_name(cls) -> str:
        """``config/train_small.yaml``."""
        return "small"

    @classmethod
    def from_dict(cls, doc: Any, source: str = "train settings") -> TrainConfig:
        """Validate every key; raises :class:`ConfigError`."""
        return super().from_dict(doc, source)

    def validate(self, source: str) -> None:
        """Cross-field rules (see the class docstring)."""
        if self.steps is None and self.epochs is None:
            raise fail(source, "steps", "give the run length as 'steps' or as 'epochs' (both are null)")
        if self.steps is not None and self.warmup_steps >= self.steps:
            raise fail(source, "warmup_steps", f"{self.warmup_steps} must be < 'steps' ({self.steps})")
        if self.plateau_patience and not self.probe_every:
            raise fail(source, "plateau_patience", f"{self.plateau_patience} needs the online probe"
                                                   " ('probe_every' > 0)")
        if self.delta_source == "batch_partner" and self.batch_size % 2:
            raise fail(source, "batch_size", f"{self.batch_size} must be even with delta_source batch_partner"
                                             " (a batch holds whole pairs)")

    def total_steps(self, train_windows: int) -> int:
        """Optimizer steps of the run (the length of the LR and EMA schedules).

        ``steps`` when given; otherwise ``ceil(epochs * train_windows / batch_size)``. When both
        are given (a run resolved from ``epochs``, as recorded in its state), they must agree.
        """
        if self.epochs is None:
            return int(self.steps)
        derived = max(1, math.ceil(self.epochs * train_windows / self.batch_size))
        if self.steps is not None and self.steps != derived:
            raise ConfigError(f"'steps' ({self.steps}) and 'epochs' ({self.epochs:g} x {train_windows} windows /"
                              f" batch {self.batch_size} = {derived} steps) disagree; set one of them to null")
        if self.warmup_steps >= derived:
            raise ConfigError(f"'warmup_steps' ({self.warmup_steps}) must be < the run's {derived} steps"
                              f" ({self.epochs:g} epochs of {train_windows} windows)")
        return derived

    def replace(self, source: str = "train settings (overridden)", **changes: Any) -> TrainConfig:
        """A validated copy with some keys changed (``None`` values are ignored).

        An explicit ``steps`` replaces an epoch-stated length (``epochs`` becomes null) and vice versa;
        both given set both.
        """
        kw = {k: v for k, v in changes.items() if v is not None}
        if "steps" in kw and "epochs" not in kw:
            kw["epochs"] = None
        if "epochs" in kw and "steps" not in kw:
            kw["steps"] = None
        return super().replace(source, **kw)

    @property
    def decoder(self) -> str:
        """Model decoder kind implied by :attr:`variant`."""
        return {"dense": "dense", "within": "within"}.get(self.variant, "cross")

    @property
    def uses_sync(self) -> bool:
        """Whether L_sync (and so the Delta branch) is part of the objective."""
        return self.variant not in ("within", "no_sync")

    @property
    def uses_layout(self) -> bool:
        """Whether L_layout (and so the pi branch) is part of the objective."""
        return self.variant not in ("within", "no_layout")
