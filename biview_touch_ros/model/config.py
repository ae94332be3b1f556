"""Model configuration: ``ModelConfig`` / ``HeadsConfig`` loaded from ``config/model_*.yaml``.

Every field is validated on construction through :meth:`ModelConfig.from_dict`; a bad value raises
:class:`ConfigError` naming the field, the value given and what was expected. Unknown keys are an
error too, so a typo in a YAML file never silently falls back to a default.

Symbols used in docstrings elsewhere: T = ``window`` frames, L = ``patch_len`` frames per patch,
P = T / L temporal patches, d_e / d_d = encoder / decoder widths.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from biview_touch_ros.resources import load_settings, resolve_named_config

CROSS_TAXEL_KINDS = ("full", "router")
DECODER_KINDS = ("cross", "dense", "within")


class ConfigError(ValueError):
    """A model configuration is malformed: names the field, the value and the expectation."""


# ---------------------------------------------------------------------------------------- checks
def _where(source: str, field: str) -> str:
    return f"{source}: field '{field}'"


def _int(d: dict, field: str, source: str, minimum: int) -> int:
    v = d[field]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{_where(source, field)} must be an integer >= {minimum}, got {v!r}")
    if v < minimum:
        raise ConfigError(f"{_where(source, field)} must be an integer >= {minimum}, got {v}")
    return int(v)


def _float(d: dict, field: str, source: str, low: float, high: float | None = None,
           low_inclusive: bool = False) -> float:
    v = d[field]
    rng = f"{'[' if low_inclusive else '('}{low}, {high if high is not None else 'inf'})"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{_where(source, field)} must be a number in {rng}, got {v!r}")
    v = float(v)
    ok_low = v >= low if low_inclusive else v > low
    ok_high = high is None or v < high
    if not (ok_low and ok_high) or v != v:  # v != v catches NaN
        raise ConfigError(f"{_where(source, field)} must be a number in {rng}, got {v}")
    return v


def _choice(d: dict, field: str, source: str, choices: tuple[str, ...]) -> str:
    v = d[field]
    if not isinstance(v, str) or v not in choices:
        raise ConfigError(f"{_where(source, field)} must be one of {', '.join(map(repr, choices))}, got {v!r}")
    return v


def _check_keys(d: Any, expected: tuple[str, ...], source: str) -> None:
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: expected a mapping of fields, got {type(d).__name__}")
    unknown = sorted(set(d) - set(expected))
    if unknown:
        raise ConfigError(
            f"{source}: unknown field(s) {', '.join(map(repr, unknown))} (expected only: {', '.join(expected)})"
        )
    missing = [k for k in expected if k not in d]
    if missing:
        raise ConfigError(f"{source}: missing required field(s) {', '.join(map(repr, missing))}")


# ---------------------------------------------------------------------------------------- heads
@dataclass(frozen=True)
class HeadsConfig:
    """Readout-head settings stored with the model (the heads themselves live in ``model/heads.py``).

    Attributes:
        param_budget: approximate number of parameters per readout task.
        horizons_ms: future-transition horizons in milliseconds, strictly increasing, > 0.
        rate_hz: frame rate (Hz) used to convert horizons to frames.
    """

    param_budget: int
    horizons_ms: tuple[int, ...]
    rate_hz: float

    FIELDS = ("param_budget", "horizons_ms", "rate_hz")

    def __post_init__(self) -> None:
        values = self._validated({f: getattr(self, f) for f in self.FIELDS}, "HeadsConfig(...)")
        object.__setattr__(self, "horizons_ms", values["horizons_ms"])  # lists become tuples

    @classmethod
    def from_dict(cls, d: dict, source: str = "heads") -> HeadsConfig:
        """Validate and build from a mapping with exactly the fields of this class."""
        return cls(**cls._validated(d, source))

    @classmethod
    def _validated(cls, d: dict, source: str) -> dict:
        """Check every field of ``d``; returns the normalized values (raises :class:`ConfigError`)."""
        _check_keys(d, cls.FIELDS, source)
        budget = _int(d, "param_budget", source, 1)
        hz = d["horizons_ms"]
        if not isinstance(hz, (list, tuple)) or not hz:
            raise ConfigError(f"{_where(source, 'horizons_ms')} must be a non-empty list of positive integers, "
                              f"got {hz!r}")
        for h in hz:
            if isinstance(h, bool) or not isinstance(h, int) or h <= 0:
                raise ConfigError(f"{_where(source, 'horizons_ms')} entries must be positive integers (ms), "
                                  f"got {h!r} in {list(hz)}")
        if any(b <= a for a, b in zip(hz[:-1], hz[1:], strict=True)):
            raise ConfigError(f"{_where(source, 'horizons_ms')} must be strictly increasing, got {list(hz)}")
        rate = _float(d, "rate_hz", source, 0.0)
        return {"param_budget": budget, "horizons_ms": tuple(int(h) for h in hz), "rate_hz": rate}

    def to_dict(self) -> dict:
        """Plain YAML/JSON-friendly mapping (``horizons_ms`` as a list)."""
        return {"param_budget": self.param_budget, "horizons_ms": list(self.horizons_ms), "rate_hz": self.rate_hz}


# ---------------------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of :class:`~biview_touch_ros.model.biview.BiViewTouch`.

    Attributes:
        name: config identifier (``paper``, ``small``, ``tiny`` or user-defined).
        window: T, frames per window.
        patch_len: L, frames per temporal patch (CrossFormer segment); must divide ``window``.
        d_e: encoder width; divisible by ``enc_heads``.
        d_d: decoder width; divisible by ``dec_heads``.
        enc_heads / dec_heads: attention heads in the encoder / decoder.
        tsa_blocks: two-stage-attention blocks in the taxel encoder.
        cross_taxel: ``"full"`` (attention over all C taxels per patch) or ``"router"`` (CrossFormer
            router tokens gather from and distribute back to the C taxels).
        routers: router tokens per patch (``router`` variant only, still validated).
        region_layers: factorized temporal + region attention layers after region pooling (>= 0).
        dec_blocks: decoder blocks.
        mlp_ratio: MLP hidden width / model width.
        dropout: dropout probability in attention and MLPs, in [0, 1).
        fourier_bands: Fourier frequencies 2^k * pi, k < fourier_bands, for region centroids.
        fourier_extent: metres; canonical coordinates are divided by it before the Fourier map.
        predictor_hidden: hidden width of the latent predictor MLP.
        decoder: ``"cross"`` (BiView-Touch), ``"dense"`` (dense fusion) or ``"within"`` (within-hand).
        heads: readout-head settings.
    """

    name: str
    window: int
    patch_len: int
    d_e: int
    d_d: int
    enc_heads: int
    dec_heads: int
    tsa_blocks: int
    cross_taxel: str
    routers: int
    region_layers: int
    dec_blocks: int
    mlp_ratio: float
    dropout: float
    fourier_bands: int
    fourier_extent: float
    predictor_hidden: int
    decoder: str
    heads: HeadsConfig

    @property
    def num_patches(self) -> int:
        """P = window // patch_len (divisibility is validated at construction)."""
        if self.window % self.patch_len:
            raise ConfigError(f"window={self.window} is not divisible by patch_len={self.patch_len}")
        return self.window // self.patch_len

    # ------------------------------------------------------------------ construction
    @classmethod
    def fields(cls) -> tuple[str, ...]:
        """Field names in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def __post_init__(self) -> None:
        """Direct construction is validated like :meth:`from_dict`."""
        if not isinstance(self.heads, HeadsConfig):
            raise ConfigError(f"ModelConfig(...): field 'heads' must be a HeadsConfig, got {type(self.heads).__name__}")
        self._validated(self.to_dict(), "ModelConfig(...)")

    @classmethod
    def from_dict(cls, d: dict, source: str = "model config") -> ModelConfig:
        """Validate every field and build a config.

        Raises:
            ConfigError: unknown or missing field, wrong type, out-of-range value, or inconsistent
                values (``window`` % ``patch_len``, width % heads), naming the field and value.
        """
        return cls(**cls._validated(d, source))

    @classmethod
    def _validated(cls, d: dict, source: str) -> dict:
        """Check every field of ``d``; returns the normalized field values (raises :class:`ConfigError`)."""
        _check_keys(d, cls.fields(), source)
        name = d["name"]
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"{_where(source, 'name')} must be a non-empty string, got {name!r}")
        window = _int(d, "window", source, 1)
        patch_len = _int(d, "patch_len", source, 1)
        if window % patch_len:
            raise ConfigError(
                f"{_where(source, 'window')}={window} is not divisible by patch_len={patch_len} "
                f"(expected window to be a multiple of patch_len)"
            )
        d_e, d_d = _int(d, "d_e", source, 1), _int(d, "d_d", source, 1)
        enc_heads, dec_heads = _int(d, "enc_heads", source, 1), _int(d, "dec_heads", source, 1)
        if d_e % enc_heads:
            raise ConfigError(f"{_where(source, 'd_e')}={d_e} is not divisible by enc_heads={enc_heads}")
        if d_d % dec_heads:
            raise ConfigError(f"{_where(source, 'd_d')}={d_d} is not divisible by dec_heads={dec_heads}")
        heads = d["heads"]
        if not isinstance(heads, HeadsConfig):
            heads = HeadsConfig.from_dict(heads, f"{source}: field 'heads'")
        return dict(
            name=name,
            window=window,
            patch_len=patch_len,
            d_e=d_e,
            d_d=d_d,
            enc_heads=enc_heads,
            dec_heads=dec_heads,
            tsa_blocks=_int(d, "tsa_blocks", source, 1),
            cross_taxel=_choice(d, "cross_taxel", source, CROSS_TAXEL_KINDS),
            routers=_int(d, "routers", source, 1),
            region_layers=_int(d, "region_layers", source, 0),
            dec_blocks=_int(d, "dec_blocks", source, 1),
            mlp_ratio=_float(d, "mlp_ratio", source, 0.0),
            dropout=_float(d, "dropout", source, 0.0, 1.0, low_inclusive=True),
            fourier_bands=_int(d, "fourier_bands", source, 1),
            fourier_extent=_float(d, "fourier_extent", source, 0.0),
            predictor_hidden=_int(d, "predictor_hidden", source, 1),
            decoder=_choice(d, "decoder", source, DECODER_KINDS),
            heads=heads,
        )

    @classmethod
    def load(cls, name_or_path: str | os.PathLike) -> ModelConfig:
        """Load a shipped config by name (``"small"`` -> ``config/model_small.yaml``) or a YAML path.

        A value containing a path separator or ending in ``.yaml``/``.yml`` is treated as a path.
        """
        path = resolve_named_config(name_or_path, "model_{name}.yaml", ConfigError, "model config")
        doc = load_settings(path, ConfigError)
        return cls.from_dict(doc, source=str(path))

    # ------------------------------------------------------------------ views
    def to_dict(self) -> dict:
        """Plain mapping that :meth:`from_dict` accepts (round-trips exactly)."""
        out = {f: getattr(self, f) for f in self.fields()}
        out["heads"] = self.heads.to_dict()
        return out

    def replace(self, **kw: Any) -> ModelConfig:
        """A copy with some fields changed, validated like :meth:`from_dict` (``heads`` may be a dict)."""
        d = self.to_dict()
        unknown = sorted(set(kw) - set(d))
        if unknown:
            raise ConfigError(f"replace(): unknown field(s) {', '.join(map(repr, unknown))}")
        d.update(kw)
        if isinstance(d["heads"], HeadsConfig):
            d["heads"] = d["heads"].to_dict()
        return ModelConfig.from_dict(d, source=f"{self.name} (replace)")
