"""Model configuration: ``ModelConfig`` / ``HeadsConfig`` loaded from ``config/model_*.yaml``.

Both are :class:`~biview_touch_ros.core.schema.Settings` declared by a table: every field is validated
by :meth:`ModelConfig.from_dict` (and on direct construction); a bad value raises
:class:`ConfigError` naming the file, the key path, the value given and what was expected. Unknown
keys are an error too, so a typo in a YAML file never silently falls back to a default.

Symbols used in docstrings elsewhere: T = ``window`` frames, L = ``patch_len`` frames per patch,
P = T / L temporal patches, d_e / d_d = encoder / decoder widths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from biview_touch_ros.core.schema import ConfigError, Field, Settings, fail

__all__ = ["CROSS_TAXEL_KINDS", "DECODER_KINDS", "ConfigError", "HeadsConfig", "ModelConfig"]

CROSS_TAXEL_KINDS = ("full", "router")
DECODER_KINDS = ("cross", "dense", "within")


def _check_increasing(horizons: Sequence[int], source: str, path: str) -> None:
    if any(b <= a for a, b in zip(horizons[:-1], horizons[1:], strict=True)):
        raise fail(source, path, f"{list(horizons)} is not strictly increasing (expected increasing horizons)")


# ---------------------------------------------------------------------------------------- heads
@dataclass(frozen=True)
class HeadsConfig(Settings):
    """Readout-head settings stored with the model (the heads themselves live in ``model/heads.py``)."""

    TABLE: ClassVar = {
        "param_budget": Field("int", lo=1, doc="approximate number of parameters per readout task"),
        "horizons_ms": Field("list", item=Field("int", lo=1), min_len=1,
                             doc="future-transition horizons in milliseconds, strictly increasing, > 0"),
        "rate_hz": Field("float", lo=0.0, lo_open=True, doc="frame rate (Hz) used to convert horizons to frames"),
    }
    WHAT: ClassVar[str] = "heads config"
    CHECK_ON_INIT: ClassVar[bool] = True

    param_budget: int
    horizons_ms: tuple[int, ...]
    rate_hz: float

    def validate(self, source: str, prefix: str = "") -> None:
        """``horizons_ms`` strictly increasing (``prefix``: this section's key path in a model config)."""
        _check_increasing(self.horizons_ms, source, f"{prefix}horizons_ms")


# ---------------------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ModelConfig(Settings):
    """Hyper-parameters of :class:`~biview_touch_ros.model.biview.BiViewTouch` (meanings: :attr:`TABLE`).

    Cross-field rules: ``window`` is a multiple of ``patch_len``, ``d_e`` / ``d_d`` are multiples of
    ``enc_heads`` / ``dec_heads``, ``heads.horizons_ms`` strictly increasing.
    """

    TABLE: ClassVar = {
        "name": Field("str", doc="config identifier (paper, small, tiny or user-defined)"),
        "window": Field("int", lo=1, doc="T, frames per window"),
        "patch_len": Field("int", lo=1, doc="L, frames per temporal patch (CrossFormer segment); divides window"),
        "d_e": Field("int", lo=1, doc="encoder width; divisible by enc_heads"),
        "d_d": Field("int", lo=1, doc="decoder width; divisible by dec_heads"),
        "enc_heads": Field("int", lo=1, doc="attention heads in the encoder"),
        "dec_heads": Field("int", lo=1, doc="attention heads in the decoder"),
        "tsa_blocks": Field("int", lo=1, doc="two-stage-attention blocks in the taxel encoder"),
        "cross_taxel": Field("choice", choices=CROSS_TAXEL_KINDS,
                             doc="full (attention over all C taxels per patch) or router (CrossFormer router tokens"
                                 " gather from and distribute back to the C taxels)"),
        "routers": Field("int", lo=1, doc="router tokens per patch (router variant only, still validated)"),
        "region_layers": Field("int", lo=0, doc="factorized temporal + region attention layers after region pooling"),
        "dec_blocks": Field("int", lo=1, doc="decoder blocks"),
        "mlp_ratio": Field("float", lo=0.0, lo_open=True, doc="MLP hidden width / model width"),
        "dropout": Field("float", lo=0.0, hi=1.0, hi_open=True, doc="dropout probability in attention and MLPs"),
        "fourier_bands": Field("int", lo=1, doc="Fourier frequencies 2^k * pi, k < fourier_bands, for region"
                                                " centroids"),
        "fourier_extent": Field("float", lo=0.0, lo_open=True,
                                doc="metres; canonical coordinates are divided by it before the Fourier map"),
        "predictor_hidden": Field("int", lo=1, doc="hidden width of the latent predictor MLP"),
        "decoder": Field("choice", choices=DECODER_KINDS,
                         doc="cross (BiView-Touch), dense (dense fusion) or within (within-hand)"),
        "heads": Field("map", record=HeadsConfig, doc="readout-head settings"),
    }
    PATTERN: ClassVar[str] = "model_{name}.yaml"
    WHAT: ClassVar[str] = "model config"
    CHECK_ON_INIT: ClassVar[bool] = True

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

    def validate(self, source: str) -> None:
        """Cross-field rules (see the class docstring); each error names the key and both values."""
        if self.window % self.patch_len:
            raise fail(source, "window", f"{self.window} is not divisible by patch_len={self.patch_len}"
                                         " (expected window to be a multiple of patch_len)")
        for width, heads in (("d_e", "enc_heads"), ("d_d", "dec_heads")):
            w, h = getattr(self, width), getattr(self, heads)
            if w % h:
                raise fail(source, width, f"{w} is not divisible by {heads}={h} (expected a multiple of {heads})")
        self.heads.validate(source, "heads.")
