"""Sensor realism: piezoresistive glove readings from ground-truth force, and device clocks.

Reading model of one glove in one session (unitless, in [0, 1])::

    F_eff = F + crosstalk * F @ W.T                      neighbouring taxels leak into each other
    r     = 1 - exp(-gain * F_eff / f0)                  nonlinear, saturating response
          + offset + drift_rate * t + common drift       per-session offset and slow drift
          + noise                                        white noise
    dead taxels read 0, saturated (stuck) taxels read 1, clip to [0, 1], quantize to adc_bits

``W`` (C, C) are Gaussian weights over layout distances within ``crosstalk_radius_m`` (self
excluded), row-normalized. ``f0`` (C,) varies per taxel (lognormal), ``gain`` per participant.

Clocks: a device samples at ``rate_hz`` from a phase offset; each header stamp carries a small
clipped Gaussian jitter; frames are dropped independently and in bursts; each message reaches
the recorder after a uniform transport delay.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from biview_touch_ros.core.layout import HandLayout


def crosstalk_weights(layout: HandLayout, radius_m: float, sigma_m: float) -> np.ndarray:
    """(C, C) row-normalized neighbour weights ``W[i, j]`` (0 on the diagonal and beyond the radius)."""
    xy = layout.coordinates.astype(np.float64)
    d2 = ((xy[:, None, :] - xy[None, :, :]) ** 2).sum(axis=2)
    W = np.exp(-0.5 * d2 / sigma_m**2) * (d2 <= radius_m**2)
    np.fill_diagonal(W, 0.0)
    rows = W.sum(axis=1, keepdims=True)
    return np.divide(W, rows, out=np.zeros_like(W), where=rows > 0)


@dataclass
class GloveSensor:
    """The state of one glove in one session; :meth:`read` turns force into readings."""

    gain: float
    f0: np.ndarray
    offset: np.ndarray
    drift_rate: np.ndarray
    common_amp: float
    common_period_s: float
    common_phase: float
    dead: np.ndarray
    saturated: np.ndarray
    mix: np.ndarray
    noise_std: float
    adc_bits: int

    @classmethod
    def sample(cls, cfg: Any, layout: HandLayout, gain: float, rng: np.random.Generator,
               weights: np.ndarray | None = None) -> GloveSensor:
        """Draw a session's glove state from the ``sensor`` config section (its frozen record, ``cfg.f0_n``).

        ``weights``: precomputed :func:`crosstalk_weights` (computed here when ``None``).
        """
        C = layout.num_taxels
        if weights is None:
            weights = crosstalk_weights(layout, cfg.crosstalk_radius_m, cfg.crosstalk_sigma_m)
        mix = np.eye(C) + cfg.crosstalk * weights.T
        f0 = cfg.f0_n * np.exp(rng.normal(0.0, cfg.f0_spread, size=C))
        offset = rng.uniform(*cfg.offset, size=C)
        drift_rate = rng.normal(0.0, cfg.drift_per_min / 60.0, size=C)
        n_dead = int(round(rng.uniform(*cfg.dead_fraction) * C))
        n_sat = int(round(rng.uniform(*cfg.saturated_fraction) * C))
        order = rng.permutation(C)
        dead = np.zeros(C, dtype=bool)
        sat = np.zeros(C, dtype=bool)
        dead[order[:n_dead]] = True
        sat[order[n_dead:n_dead + n_sat]] = True
        return cls(
            gain=float(gain), f0=f0, offset=offset, drift_rate=drift_rate,
            common_amp=cfg.common_drift, common_period_s=float(rng.uniform(*cfg.common_drift_period_s)),
            common_phase=float(rng.uniform(0, 2 * np.pi)), dead=dead, saturated=sat,
            mix=mix.astype(np.float32), noise_std=cfg.noise_std, adc_bits=cfg.adc_bits,
        )

    def read(self, force: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Readings (T, C) float32 in [0, 1] for ground-truth force (T, C) newtons at times ``t`` (T,) s."""
        f_eff = force.astype(np.float32) @ self.mix
        r = -np.expm1(f_eff * np.float32(-self.gain) / self.f0.astype(np.float32)[None, :])
        r += (self.offset[None, :] + self.drift_rate[None, :] * t[:, None]).astype(np.float32)
        r += np.float32(self.common_amp) * np.sin(2 * np.pi * t / self.common_period_s + self.common_phase
                                                  ).astype(np.float32)[:, None]
        if self.noise_std:
            r += rng.standard_normal(r.shape, dtype=np.float32) * np.float32(self.noise_std)
        np.clip(r, 0.0, 1.0, out=r)
        r[:, self.dead] = 0.0
        r[:, self.saturated] = 1.0
        if self.adc_bits:
            levels = np.float32(2**self.adc_bits - 1)
            r = np.round(r * levels) / levels
        return r.astype(np.float32, copy=False)


def sample_clock(duration_s: float, rate_hz: float, offset_s: float, jitter_s: float, jitter_max_s: float,
                 drop_rate: float, burst_rate_hz: float, burst_frames: tuple[int, int],
                 rng: np.random.Generator) -> np.ndarray:
    """Sample times (N,) float64 seconds of a device clock over ``[0, duration_s)`` after drops.

    Nominal times are ``offset_s + n / rate_hz``; stamps get clipped Gaussian jitter (so they stay
    strictly increasing when ``jitter_max_s`` < half a period); each frame is dropped with
    probability ``drop_rate`` and bursts of ``burst_frames`` frames start at ``burst_rate_hz``.
    """
    n = int(np.floor((duration_s - offset_s) * rate_hz))
    if n <= 0:
        raise ValueError(f"duration {duration_s} s holds no frame at {rate_hz} Hz")
    t = offset_s + np.arange(n) / rate_hz
    if jitter_s > 0:
        t = t + np.clip(rng.normal(0.0, jitter_s, size=n), -jitter_max_s, jitter_max_s)
    keep = rng.random(n) >= drop_rate
    n_bursts = rng.poisson(burst_rate_hz * duration_s) if burst_rate_hz > 0 else 0
    for start, length in zip(rng.integers(0, n, size=n_bursts),
                             rng.integers(burst_frames[0], burst_frames[1] + 1, size=n_bursts), strict=True):
        keep[start:start + length] = False
    keep[0] = True  # a recording starts with a frame
    return t[keep]


def transport_delay(n: int, delay_s: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    """(n,) delays (s) between a message's stamp and its arrival at the recorder."""
    return rng.uniform(delay_s[0], delay_s[1], size=n)
