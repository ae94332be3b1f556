"""YAML settings of the training / evaluation tools, validated field by field.

``config/train_*.yaml`` -> :class:`TrainConfig`; ``config/probe.yaml`` and ``config/evaluate.yaml`` are
loaded with :func:`read_yaml` by their modules. Every loader rejects unknown and missing keys
and names the file, the field, the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

from biview_touch_ros.resources import load_settings, resolve_named_config

VARIANTS = ("cross", "dense", "within", "no_sync", "no_layout")
DTYPES = ("float32", "bfloat16")


class SettingsError(ValueError):
    """A training / evaluation settings file is malformed (names file, field, value, expectation)."""


def read_yaml(name_or_path: str | os.PathLike, default_name: str) -> tuple[dict, str]:
    """Read a YAML mapping from a path, or from ``config/<name>.yaml`` for a bare name.

    Args:
        name_or_path: a file path, a shipped config name (``"small"`` -> ``config/<default_name
            with {name}>``), or ``""`` for the default.
        default_name: file-name pattern with ``{name}``, e.g. ``"train_{name}.yaml"``.

    A top-level ``extends: BASE`` is resolved by :func:`~biview_touch_ros.resources.load_settings`
    (the base is read first, this file is deep-merged over it).

    Returns:
        (mapping, source path as a string).
    """
    path = resolve_named_config(name_or_path, default_name, SettingsError, "settings")
    return load_settings(path, SettingsError), str(path)


def check_keys(doc: dict, expected: tuple[str, ...], source: str) -> None:
    """Raise :class:`SettingsError` for unknown or missing keys."""
    unknown = sorted(set(doc) - set(expected))
    if unknown:
        raise SettingsError(f"{source}: unknown key(s) {unknown} (expected exactly: {', '.join(expected)})")
    missing = [k for k in expected if k not in doc]
    if missing:
        raise SettingsError(f"{source}: missing key(s) {missing}")


def as_int(doc: dict, key: str, source: str, minimum: int = 0) -> int:
    """``doc[key]`` as an int >= ``minimum``."""
    v = doc[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise SettingsError(f"{source}: '{key}' must be an integer >= {minimum}, got {v!r}")
    return int(v)


def as_float(doc: dict, key: str, source: str, low: float = 0.0, high: float = math.inf,
             low_open: bool = False) -> float:
    """``doc[key]`` as a finite float in [low, high] (or (low, high] with ``low_open``)."""
    v = doc[key]
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    if ok:
        v = float(v)
        ok = (v > low if low_open else v >= low) and v <= high
    if not ok:
        rng = f"{'(' if low_open else '['}{low}, {high}]"
        raise SettingsError(f"{source}: '{key}' must be a finite number in {rng}, got {doc[key]!r}")
    return float(v)


def as_choice(doc: dict, key: str, source: str, choices: tuple[str, ...]) -> str:
    """``doc[key]`` as one of ``choices``."""
    v = doc[key]
    if v not in choices:
        raise SettingsError(f"{source}: '{key}' must be one of {', '.join(choices)}, got {v!r}")
    return str(v)


def as_bool(doc: dict, key: str, source: str) -> bool:
    """``doc[key]`` as a bool (YAML true/false only)."""
    v = doc[key]
    if not isinstance(v, bool):
        raise SettingsError(f"{source}: '{key}' must be true or false, got {v!r}")
    return v


@dataclass(frozen=True)
class TrainConfig:
    """Pretraining settings (``config/train_*.yaml``); see ``config/train_small.yaml`` for each key.

    ``variant`` picks the backbone and objective: ``cross`` (BiView-Touch, cross-attention decoder),
    ``dense`` (dense-fusion decoder), ``within`` (within-hand EMA baseline: within-hand decoder, no
    contralateral input, so only L_comp), ``no_sync`` / ``no_layout`` (cross decoder without
    L_sync / L_layout).
    """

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
    def fields(cls) -> tuple[str, ...]:
        """Key names in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def load(cls, name_or_path: str | os.PathLike = "small") -> TrainConfig:
        """Load ``config/train_<name>.yaml`` or a YAML path."""
        doc, source = read_yaml(name_or_path, "train_{name}.yaml")
        return cls.from_dict(doc, source)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "train settings") -> TrainConfig:
        """Validate every key; raises :class:`SettingsError`."""
        check_keys(doc, cls.fields(), source)
        for key in ("model", "split", "probe_split"):
            if not isinstance(doc[key], str) or not doc[key].strip():
                raise SettingsError(f"{source}: '{key}' must be a non-empty string, got {doc[key]!r}")
        if doc["objective"] is not None and not isinstance(doc["objective"], str):
            raise SettingsError(f"{source}: 'objective' must be a YAML path or null, got {doc['objective']!r}")
        betas = doc["betas"]
        if (not isinstance(betas, (list, tuple)) or len(betas) != 2
                or not all(isinstance(b, (int, float)) and not isinstance(b, bool) and 0 <= b < 1 for b in betas)):
            raise SettingsError(f"{source}: 'betas' must be two numbers in [0, 1), got {betas!r}")
        cfg = cls(
            model=doc["model"],
            objective=doc["objective"],
            variant=as_choice(doc, "variant", source, VARIANTS),
            seed=as_int(doc, "seed", source, 0),
            split=doc["split"],
            steps=None if doc["steps"] is None else as_int(doc, "steps", source, 1),
            epochs=None if doc["epochs"] is None else as_float(doc, "epochs", source, 0.0, 1e6, low_open=True),
            batch_size=as_int(doc, "batch_size", source, 2),
            lr=as_float(doc, "lr", source, 0.0, 1.0, low_open=True),
            weight_decay=as_float(doc, "weight_decay", source, 0.0, 10.0),
            betas=(float(betas[0]), float(betas[1])),
            warmup_steps=as_int(doc, "warmup_steps", source, 0),
            min_lr_ratio=as_float(doc, "min_lr_ratio", source, 0.0, 1.0),
            grad_clip=as_float(doc, "grad_clip", source, 0.0),
            delta_min_shift_frames=as_int(doc, "delta_min_shift_frames", source, 1),
            stats_windows=as_int(doc, "stats_windows", source, 2),
            std_floor_ratio=as_float(doc, "std_floor_ratio", source, 0.0, 1.0),
            log_every=as_int(doc, "log_every", source, 1),
            checkpoint_every=as_int(doc, "checkpoint_every", source, 1),
            snapshot_every=as_int(doc, "snapshot_every", source, 0),
            dtype=as_choice(doc, "dtype", source, DTYPES),
            probe_every=as_int(doc, "probe_every", source, 0),
            probe_windows=as_int(doc, "probe_windows", source, 8),
            probe_split=doc["probe_split"],
            plateau_patience=as_int(doc, "plateau_patience", source, 0),
        )
        if cfg.steps is None and cfg.epochs is None:
            raise SettingsError(f"{source}: give the run length as 'steps' or as 'epochs' (both are null)")
        if cfg.steps is not None and cfg.warmup_steps >= cfg.steps:
            raise SettingsError(f"{source}: 'warmup_steps' ({cfg.warmup_steps}) must be < 'steps' ({cfg.steps})")
        if cfg.plateau_patience and not cfg.probe_every:
            raise SettingsError(f"{source}: 'plateau_patience' needs the online probe ('probe_every' > 0)")
        return cfg

    def total_steps(self, train_windows: int) -> int:
        """Optimizer steps of the run (the length of the LR and EMA schedules).

        ``steps`` when given; otherwise ``ceil(epochs * train_windows / batch_size)``. When both
        are given (a run resolved from ``epochs``, as recorded in its state), they must agree.
        """
        if self.epochs is None:
            return int(self.steps)
        derived = max(1, math.ceil(self.epochs * train_windows / self.batch_size))
        if self.steps is not None and self.steps != derived:
            raise SettingsError(f"'steps' ({self.steps}) and 'epochs' ({self.epochs:g} x {train_windows} windows /"
                                f" batch {self.batch_size} = {derived} steps) disagree; set one of them to null")
        if self.warmup_steps >= derived:
            raise SettingsError(f"'warmup_steps' ({self.warmup_steps}) must be < the run's {derived} steps"
                                f" ({self.epochs:g} epochs of {train_windows} windows)")
        return derived

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping that :meth:`from_dict` accepts."""
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with some keys changed (``None`` values are ignored)."""
        d = self.to_dict()
        d.update({k: v for k, v in changes.items() if v is not None})
        if changes.get("steps") is not None and changes.get("epochs") is None:
            d["epochs"] = None  # an explicit step count replaces an epoch-stated length (and vice versa)
        if changes.get("epochs") is not None and changes.get("steps") is None:
            d["steps"] = None
        return TrainConfig.from_dict(d, source="train settings (overridden)")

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
