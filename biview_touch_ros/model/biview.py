"""BiView-Touch: shared encoder, interaction decoder and latent predictor for both directions.

Directions L<-R and R<-L share all parameters. :meth:`BiViewTouch.features` is the inference path:
both hands go through the encoder in one batched call and both directions through the decoder in
one batched call. Hand ids: 0 = left, 1 = right.

Shapes: B batch, T frames, C taxels, P patches, K regions, d_e / d_d widths.

Cost: :func:`count_inference_flops` (paper config: 27.3 GFLOP per bimanual window); where the time goes on a
CPU is in ``models/MODEL_CARD.md`` ("Where the forward time goes").
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.config import ModelConfig
from biview_touch_ros.model.decoder import build_decoder
from biview_touch_ros.model.encoder import TactileEncoder, check_window
from biview_touch_ros.model.predictor import LatentPredictor

LEFT, RIGHT = 0, 1


class BiViewTouch(nn.Module):
    """The pretrained backbone (readout heads, EMA teacher and losses live in their own modules).

    Attributes:
        cfg: the model config.
        layout_fingerprint: :meth:`HandLayout.fingerprint` of the layout the model was built for.
        num_taxels, num_regions, num_patches: C, K, P.
        encoder: student encoder E_theta (:class:`TactileEncoder`).
        decoder: interaction / dense-fusion / within-hand decoder per ``cfg.decoder``.
        predictor: latent predictor P_psi.
        input_mean, input_std: (C,) float32 buffers; x_n = (x - mean) / std (defaults 0 / 1).
    """

    def __init__(self, cfg: ModelConfig, layout: HandLayout) -> None:
        super().__init__()
        self.cfg = cfg
        self.layout_fingerprint = layout.fingerprint()
        self.num_taxels, self.num_regions, self.num_patches = layout.num_taxels, layout.num_regions, cfg.num_patches
        self.encoder = TactileEncoder(cfg, layout)
        self.decoder = build_decoder(cfg, layout)
        self.predictor = LatentPredictor(cfg.d_d, cfg.predictor_hidden)
        self.register_buffer("input_mean", torch.zeros(layout.num_taxels))
        self.register_buffer("input_std", torch.ones(layout.num_taxels))

    # ------------------------------------------------------------------ input normalization
    def normalize(self, x: Tensor) -> Tensor:
        """Raw (B, T, C) -> normalized (B, T, C): (x - input_mean) / input_std per taxel."""
        check_window(x, self.cfg.window, self.num_taxels, "x")
        return (x - self.input_mean) / self.input_std

    def set_input_stats(self, mean: Tensor, std: Tensor) -> None:
        """Set the per-taxel normalization from data: mean, std (C,) finite, std > 0."""
        C = self.num_taxels
        for name, v in (("mean", mean), ("std", std)):
            v = torch.as_tensor(v)
            if tuple(v.shape) != (C,):
                raise ValueError(f"set_input_stats: {name} must have shape (C={C},), got {tuple(v.shape)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"set_input_stats: {name} contains NaN or inf")
        std = torch.as_tensor(std, dtype=torch.float32)
        if not bool((std > 0).all()):
            bad = torch.nonzero(std <= 0).flatten()[:10].tolist()
            raise ValueError(f"set_input_stats: std must be > 0 for every taxel, not at taxel(s) {bad}")
        with torch.no_grad():
            self.input_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            self.input_std.copy_(std)

    # ------------------------------------------------------------------ pieces (training path)
    def encode(self, x_n: Tensor, mask: Tensor | None = None) -> Tensor:
        """x_n (B, T, C) normalized, mask (B, P, K) bool (True = hidden) | None -> U (B, P, K, d_e)."""
        return self.encoder(x_n, mask)

    def decode(self, u_t: Tensor, u_s: Tensor | None, hand_t: Tensor, mask: Tensor | None = None,
               source_perm: Tensor | None = None) -> Tensor:
        """Target encoding u_t, source encoding u_s (None for within-hand), hand_t (B,) -> R (B, P, K, d_d).

        See :class:`~biview_touch_ros.model.decoder.InteractionDecoder` for ``mask`` and ``source_perm``.
        """
        return self.decoder(u_t, u_s, hand_t, mask=mask, source_perm=source_perm)

    def predict_latent(self, r: Tensor) -> Tensor:
        """R (B, P, K, d_d) -> Z_hat (B, P, K, d_d), unit L2 norm on the last dim (float32)."""
        return self.predictor(r)

    # ------------------------------------------------------------------ inference path
    def features(self, left: Tensor, right: Tensor, normalized: bool = False) -> tuple[Tensor, Tensor]:
        """Frozen-feature path: left, right (B, T, C) -> (R^{L<-R}, R^{R<-L}), each (B, P, K, d_d).

        For ``cfg.decoder == "within"`` returns (R^{L,wh}, R^{R,wh}). No masking. One encoder call over
        the 2B windows and one decoder call over the 2B (target, source) pairs.
        """
        check_window(left, self.cfg.window, self.num_taxels, "left")
        check_window(right, self.cfg.window, self.num_taxels, "right")
        if left.shape != right.shape:
            raise ValueError(f"left and right must have the same shape, got {tuple(left.shape)} and "
                             f"{tuple(right.shape)}")
        B = left.shape[0]
        x = torch.cat([left, right], dim=0)
        if not normalized:
            x = self.normalize(x)
        u = self.encode(x)  # (2B, P, K, d_e): [left; right]
        hand_t = torch.cat([torch.full((B,), LEFT, dtype=torch.long, device=x.device),
                            torch.full((B,), RIGHT, dtype=torch.long, device=x.device)])
        u_s = None if self.cfg.decoder == "within" else torch.cat([u[B:], u[:B]], dim=0)
        r = self.decode(u, u_s, hand_t)
        return r[:B], r[B:]

    def forward(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """Same as :meth:`features` on raw (un-normalized) windows."""
        return self.features(left, right)

    # ------------------------------------------------------------------ accounting
    def num_parameters(self, include_buffers: bool = False) -> int:
        """Number of trainable parameters (plus buffer elements if asked)."""
        n = sum(p.numel() for p in self.parameters())
        if include_buffers:
            n += sum(b.numel() for b in self.buffers())
        return n


def _cpu_sdpa_flops(query_shape: torch.Size, key_shape: torch.Size, value_shape: torch.Size, *args: object,
                    **kwargs: object) -> int:
    """FLOPs of one CPU flash-attention call (not in torch's default flop registry)."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def flop_counter() -> FlopCounterMode:
    """A ``FlopCounterMode`` that also counts the CPU flash-attention kernel (every FLOP count of the model)."""
    return FlopCounterMode(display=False, custom_mapping={
        torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops,
    })


def count_inference_flops(model: BiViewTouch, batch: int = 1) -> int:
    """FLOPs (2 x multiply-accumulates, ``torch.utils.flop_counter`` convention) of ``batch`` bimanual
    inferences through :meth:`BiViewTouch.features`: matmuls and attention; element-wise ops excluded."""
    p = next(model.parameters())
    x = torch.zeros(batch, model.cfg.window, model.num_taxels, device=p.device, dtype=p.dtype)
    counter = flop_counter()
    with torch.no_grad(), counter:
        model.features(x, x)
    return int(counter.get_total_flops())
