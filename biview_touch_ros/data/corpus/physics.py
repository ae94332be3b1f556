"""Contact and load model: per-taxel ground-truth force (newtons) of one hand over time.

A hand's *own* force is a sum of :class:`Contact` events. Each contact has a spatial pattern
over the taxels (Gaussian blobs around a jittered centre in each loaded region, weighted by the
grasp's region shares; the pattern sums to 1) and a temporal envelope in [0, 1]::

    0 --touch_s--> touch_fraction --load_s--> 1 (hold_s) --unload_s--> touch_fraction --release_s--> 0

(smooth-step ramps), scaled by ``peak_n`` and optionally modulated ``1 + mod_amp sin(...)``
during the contact (sway). Which regions carry load is decided by the task program (grasp).

Wrist trace (a held object's inertial and gravity-tilt load): contacts flagged ``carries`` hold
the task's object (which roles carry it is a task setting, ``wrist_load.roles``; brushes never
carry). With ``m`` the object mass (drawn per session and role), ``a`` (T, 3) the wrist
acceleration and ``n`` (T, 3) the grasp normal rotated with the wrist (both from the noise-free
wrist moves, hand-canonical frame, ``n0`` the normal at the home pose, ``z`` up), the hand's
carrying regions feel the extra normal load::

    L = m * (a . n) + m * g * (n_z - n0_z)        (= m a_n + m g delta cos(theta))

i.e. the change of the object's push into the hand relative to holding it still at home (the
static weight is part of the programmed grip). ``L`` is split over the carrying regions in
proportion to their carrying force, gated like coupling by ``clip(R_carry_total / gate_n, 0, 1)``,
and spread over each region's taxels like the hand's own contact there; region forces are
clipped at 0. A hand without a carrying contact (empty, or only brushing) feels nothing of its
wrist motion. Rotations about the grasp normal and tremor leave no trace (not modelled). The
loaded force is the hand's *own* force below.

Cross-hand coupling (the ground truth of the corpus): with ``R_own`` (T, K) the target hand's own
region forces and ``R_src`` (T, K) the source hand's own region forces evaluated ``lag`` seconds
earlier, the target's region forces are::

    R = max(0, R_own + g * (R_src(t - lag) @ (M - M_free).T)) + R_src(t - lag) @ M_free.T
    g = clip(R_own / gate_n, 0, 1)

``M`` (K, K) is the task's coupling matrix (``M[i, j]``: newtons added to target region ``i`` per
newton on source region ``j``; negative = load sharing, positive = reaction). The gate ``g`` lets
coupled load act only through regions that are in contact (reaction forces need a contact), and
that coupled load is spread over region ``i``'s taxels like the target's own contact there.
``M_free`` (K, K, >= 0, part of ``M``) holds the reaction blocks declared ``needs_contact: false``:
the object is pushed into the other hand, so that load needs no prior contact (it creates one);
it is spread over a per-session contact blob of region ``i`` (``free_pattern[i]``, summing to 1
over the region). The coupling uses the source's *own* force, so it is computed in one pass
without feedback.

Shapes: T frames, C taxels, K regions, n contacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biview_touch_ros.core.layout import HandLayout


@dataclass
class Contact:
    """One contact event of one hand (times in s from session start, forces in N).

    ``pattern`` (C,) float64 sums to 1; ``shares`` (K,) is its per-region sum.
    """

    t0: float
    touch_s: float
    touch_fraction: float
    load_s: float
    hold_s: float
    unload_s: float
    release_s: float
    peak_n: float
    pattern: np.ndarray
    shares: np.ndarray
    mod_amp: float = 0.0
    mod_hz: float = 0.0
    mod_phase: float = 0.0
    carries: bool = False

    @property
    def end(self) -> float:
        """Time at which the envelope is back to zero."""
        return self.t0 + self.touch_s + self.load_s + self.hold_s + self.unload_s + self.release_s

    @property
    def hold_start(self) -> float:
        """Time at which the envelope reaches 1."""
        return self.t0 + self.touch_s + self.load_s

    @property
    def hold_end(self) -> float:
        """Time at which unloading begins."""
        return self.hold_start + self.hold_s


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C1 ramp 0 -> 1 on [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _ramp(t: np.ndarray, start: float, dur: float) -> np.ndarray:
    if dur <= 0.0:
        return (t >= start).astype(np.float64)
    return smoothstep((t - start) / dur)


def envelope(c: Contact, t: np.ndarray) -> np.ndarray:
    """(T,) envelope of contact ``c`` at times ``t`` (s), including its modulation; >= 0."""
    a = c.touch_fraction
    t1 = c.t0 + c.touch_s
    t3 = c.hold_end
    t4 = t3 + c.unload_s
    up = a * _ramp(t, c.t0, c.touch_s) + (1.0 - a) * _ramp(t, t1, c.load_s)
    down = (1.0 - a) * _ramp(t, t3, c.unload_s) + a * _ramp(t, t4, c.release_s)
    e = np.clip(up - down, 0.0, 1.0)
    if c.mod_amp:
        e = e * (1.0 + c.mod_amp * np.sin(2 * np.pi * c.mod_hz * (t - c.t0) + c.mod_phase))
    return np.maximum(e, 0.0)


class PatternSampler:
    """Samples contact patterns (C,) over a layout: Gaussian blobs around jittered region points."""

    def __init__(self, layout: HandLayout, sigma_m: tuple[float, float], floor: float, jitter_m: float) -> None:
        """``sigma_m``: [lo, hi] blob width (m); ``floor``: share of a region's load spread evenly;
        ``jitter_m``: std of the blob centre around a random taxel of the region (m)."""
        self.layout = layout
        self.sigma_m = sigma_m
        self.floor = floor
        self.jitter_m = jitter_m
        self._coords = layout.coordinates.astype(np.float64)
        self._members = [layout.taxels_of_region(k) for k in range(layout.num_regions)]

    def sample(self, shares: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Pattern (C,) summing to 1 and its region sums (K,) for region ``shares`` (K,) >= 0."""
        C = self.layout.num_taxels
        pattern = np.zeros(C)
        total = float(shares.sum())
        if total <= 0:
            raise ValueError("contact pattern needs at least one region with a positive share")
        for k in np.flatnonzero(shares > 0):
            idx = self._members[k]
            pts = self._coords[idx]
            centre = pts[rng.integers(len(idx))] + rng.normal(0.0, self.jitter_m, size=2)
            sigma = rng.uniform(*self.sigma_m)
            d2 = ((pts - centre) ** 2).sum(axis=1)
            w = np.exp(-0.5 * d2 / sigma**2)
            w = (1.0 - self.floor) * w / w.sum() + self.floor / len(idx)
            pattern[idx] += shares[k] / total * w
        return pattern, np.bincount(self.layout.region_of_taxel, weights=pattern, minlength=self.layout.num_regions)


def tremor(t: np.ndarray, amp: float, freqs: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """(T,) multiplicative force tremor ``1 + amp * mean-normalized sum of sines`` (>= 0)."""
    if amp == 0.0 or len(freqs) == 0:
        return np.ones_like(t)
    s = np.sin(2 * np.pi * freqs[None, :] * t[:, None] + phases[None, :]).sum(axis=1) / np.sqrt(len(freqs))
    return np.maximum(1.0 + amp * s, 0.0)


@dataclass
class HandForceModel:
    """A hand's own contacts and its force tremor; evaluates region and taxel forces."""

    contacts: list[Contact]
    tremor_amp: float
    tremor_freqs: np.ndarray
    tremor_phases: np.ndarray
    num_regions: int

    def region_force(self, t: np.ndarray, carrying_only: bool = False) -> np.ndarray:
        """(T, K) own region forces (N) at times ``t`` (of the ``carries`` contacts only, if asked)."""
        R = np.zeros((len(t), self.num_regions))
        for c, (i0, i1) in zip(self.contacts, self._spans(t), strict=True):
            if carrying_only and not c.carries:
                continue
            if i1 > i0:
                R[i0:i1] += (c.peak_n * envelope(c, t[i0:i1]))[:, None] * c.shares[None, :]
        return R * tremor(t, self.tremor_amp, self.tremor_freqs, self.tremor_phases)[:, None]

    def taxel_force(self, t: np.ndarray, num_taxels: int) -> np.ndarray:
        """(T, C) own taxel forces (N) at times ``t`` (float64)."""
        F = np.zeros((len(t), num_taxels))
        for c, (i0, i1) in zip(self.contacts, self._spans(t), strict=True):
            if i1 > i0:
                F[i0:i1] += np.outer(c.peak_n * envelope(c, t[i0:i1]), c.pattern)
        return F * tremor(t, self.tremor_amp, self.tremor_freqs, self.tremor_phases)[:, None]

    def _spans(self, t: np.ndarray) -> list[tuple[int, int]]:
        """Index range of ``t`` (sorted) overlapping each contact."""
        starts = np.searchsorted(t, [c.t0 for c in self.contacts], side="left")
        ends = np.searchsorted(t, [c.end for c in self.contacts], side="right")
        return list(zip(starts.tolist(), ends.tolist(), strict=True))


def holding_load(acc: np.ndarray, normal: np.ndarray, normal_home: np.ndarray, mass_kg: float,
                 gravity_m_s2: float) -> np.ndarray:
    """(T,) extra normal load (N) of a held object: ``m (a . n) + m g (n_z - n0_z)`` (module docstring).

    Args:
        acc: (T, 3) wrist acceleration (m/s^2), hand-canonical (+z up).
        normal: (T, 3) unit grasp normal rotated with the wrist, same frame.
        normal_home: (3,) unit grasp normal at the home pose.
    """
    return mass_kg * ((acc * normal).sum(axis=1) + gravity_m_s2 * (normal[:, 2] - normal_home[2]))


def apply_holding_load(own_taxel: np.ndarray | None, own_region: np.ndarray, carry_region: np.ndarray,
                       load: np.ndarray, gate_n: float, region_of_taxel: np.ndarray
                       ) -> tuple[np.ndarray | None, np.ndarray]:
    """Add a held object's load ``load`` (T,) to a hand through its carrying regions (module docstring).

    Args:
        own_taxel, own_region: (T, C) / (T, K) the hand's contact forces (N); ``own_taxel`` may be
            None (only region forces wanted; None is returned for the taxels).
        carry_region: (T, K) region forces of the hand's carrying contacts (part of ``own_region``).
        load: (T,) extra normal load (N), see :func:`holding_load`.

    Returns:
        (T, C) taxel and (T, K) region forces with the load, both >= 0; unchanged without carrying contact.
    """
    total = carry_region.sum(axis=1)
    if not total.any() or not load.any():
        return own_taxel, own_region
    gate = np.clip(total / gate_n, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(total[:, None] > 0, carry_region / total[:, None], 0.0)
    region = np.maximum(own_region + (gate * load)[:, None] * share, 0.0)
    if own_taxel is None:
        return None, region
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(own_region > 0, region / own_region, 1.0)
    return own_taxel * scale[:, region_of_taxel], region


def couple(own_taxel: np.ndarray, own_region: np.ndarray, src_region_lagged: np.ndarray, M: np.ndarray,
           gate_n: float, region_of_taxel: np.ndarray, M_free: np.ndarray | None = None,
           free_pattern: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Apply cross-hand coupling (module docstring) to a target hand.

    Args:
        own_taxel: (T, C) target's own taxel forces (N).
        own_region: (T, K) target's own region forces (N), the region sums of ``own_taxel``.
        src_region_lagged: (T, K) source's own region forces at ``t - lag`` (N).
        M: (K, K) coupling matrix, target region x source region (including ``M_free``).
        gate_n: region force (N) at which a region fully transmits coupled load.
        region_of_taxel: (C,) region id per taxel.
        M_free: (K, K) >= 0 part of ``M`` that needs no contact (None = all of ``M`` is gated).
        free_pattern: (K, C) per target region a taxel pattern summing to 1 over that region's
            taxels (0 elsewhere); required where ``M_free`` has a non-zero row.

    Returns:
        (T, C) coupled taxel forces and (T, K) coupled region forces, both >= 0.
    """
    if not M.any():
        return own_taxel, own_region
    free = M_free if M_free is not None and M_free.any() else None
    gated = M - free if free is not None else M
    gate = np.clip(own_region / gate_n, 0.0, 1.0)
    region = np.maximum(own_region + gate * (src_region_lagged @ gated.T), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(own_region > 0, region / own_region, 1.0)
    taxel = own_taxel * scale[:, region_of_taxel]
    if free is not None:
        if free_pattern is None:
            raise ValueError("couple: M_free needs free_pattern (K, C)")
        if (free < 0).any():
            raise ValueError("couple: M_free must be >= 0 (a load sharing block needs a contact)")
        extra = src_region_lagged @ free.T  # (T, K) >= 0
        rows = np.flatnonzero(free.any(axis=1))
        taxel = taxel + extra[:, rows] @ free_pattern[rows]
        region = region + extra
    return taxel, region
