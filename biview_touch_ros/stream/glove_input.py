"""Raw integer glove input: ADC counts in wiring order -> the model's input units in canonical order.

Public glove drivers publish raw ADC counts as integer MultiArrays in the order the taxels are
wired, headerless: the wire types with ``needs_calibration`` in
:data:`~biview_touch_ros.stream.wire_types.WIRE_TYPES` (:data:`INTEGER_INPUT_TYPES`: ``input_type`` ->
ROS type, re-exported here). Such a frame is stamped on arrival and converted by a
:class:`GloveCalibration` read from a calibration YAML (``GloveCalibration.load(path)``; a shipped
example: ``config/calibration_example.yaml``). The same code converts frames in the node
(``calibration_path`` parameter), ``replay`` and ``windows`` (``--calibration FILE``, else the
``calibration_path`` of the node parameters they read:
:func:`~biview_touch_ros.stream.calibration_lookup.offline_calibration`).
No ROS import here.

The calibration file (every key declared in :attr:`GloveCalibration.TABLE`; errors name the file,
the key path, the value and what was expected)::

    name: my_glove_2024_05      # optional free text (which glove, serial number, date)
    wiring_width: 290           # W: raw values per message (the driver's wiring order)
    num_taxels: 290             # C: canonical taxels; must equal the hand layout's num_taxels
    index_map: null             # C wiring indices: canonical taxel i <- raw[index_map[i]];
                                # null: identity (needs W == C) or the layout file's `index_map`
    adc:                        # counts -> ADC units (volts, or the sensor's unit)
      scale: 0.000805860805860806   # ADC units per count (3.3 V / 4095 for a 12-bit ADC at 3.3 V); > 0
      offset: 0.0               # ADC units at count 0
      min_count: 0              # lowest count the ADC produces (Int16 drivers: may be negative)
      max_count: 4095           # highest count the ADC produces (2^bits - 1)
    power_law:                  # U = a * F**b + c (U: ADC units, F: model input), inverted per taxel
      a: 0.7216                 # > 0
      b: 0.5025                 # > 0
      c: 0.0398                 # U at zero load; U <= c reads F = 0
    # or, instead of power_law:
    # linear: {offset: 0.04, gain: 1.5}   # reading = (U - offset) * gain, gain > 0 (not clipped)
    saturation: null            # raw count at/above which a taxel is saturated (clamped to it, counted);
                                # in (min_count, max_count]; null: max_count
    dead: []                    # canonical taxel indices that are broken: they read 0

Exactly one of ``linear`` / ``power_law`` is given. Per-taxel values (``linear.offset``,
``linear.gain``, ``power_law.a`` / ``b`` / ``c``, ``saturation``) are one number (every taxel) or a
list of C numbers in canonical order (a number is kept as a 1-entry list). ``F`` is in whatever unit
the fit was made in; the model reads the units it was trained on, so to read ``k * F`` instead write
``a * k**-b`` for ``a``.

Conversion (:meth:`GloveCalibration.apply`, per frame and taxel i, x = raw[index_map[i]]):

0. range: a frame with a count outside ``[adc.min_count, adc.max_count]`` (on any wiring channel the
   calibration reads) cannot come from this ADC (5000 or 65535 on a 12-bit one): it is refused as
   ``out_of_range`` (:class:`~biview_touch_ros.core.frame_faults.FrameError`; batches:
   :meth:`GloveCalibration.apply_screened`), never clamped and served;
1. saturation: ``x >= saturation[i]`` is clamped to ``saturation[i]`` and counted
   (:meth:`GloveCalibration.apply_counted`; dead taxels are not counted);
2. ``U = adc.offset + adc.scale * x``;
3. ``linear``: ``(U - offset[i]) * gain[i]``; ``power_law``: ``F = ((U - c[i]) / a[i]) ** (1 / b[i])``
   for ``U > c[i]``, else 0;
4. dead taxels read 0 (no contact; the model sees what a dead taxel of the corpus reads).

The conversion is evaluated in float64 and returned as float32. It is monotone in the count per taxel
(``U`` rises with the count, ``scale > 0``; ``(U - offset) * gain`` with ``gain > 0`` and
``((U - c) / a) ** (1 / b)`` with ``a, b > 0`` rise with ``U``), so its float32 readings are finite
over the whole ADC range iff they are at ``min_count`` and ``max_count``. :meth:`GloveCalibration.validate`
checks exactly that when the file is loaded and refuses a calibration that overflows float32 inside its
ADC range (``power_law.b: 0.01``, ``linear.gain: 1e300``), naming the file, the key and the first count
that overflows (found over every count, or a dense grid refined by bisection for ranges above 2**16).

Persistent saturation: :class:`SaturationMeter` (the fraction of a glove's live taxel readings that
were saturated over its last N frames; the node WARNs above ``input.saturation_warn_fraction``).
Calibrated readings of any glove are checked against the physical range ``input.reading_min..
reading_max`` of ``config/node.yaml`` by the stream pipeline (:func:`reading_fault`).

:meth:`GloveCalibration.to_raw` is the inverse (model units -> counts in wiring order, rounded to
whole counts and clipped to ``[min_count, max_count]``; unmapped wiring channels read ``min_count``):
``apply(to_raw(u)) == u`` up to quantization, saturation and dead taxels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from biview_touch_ros.core.frame_faults import FrameError
from biview_touch_ros.core.schema import ConfigError, Field, Settings, check, fail
from biview_touch_ros.stream.wire_types import INTEGER_INPUT_TYPES, RAW_DTYPES, is_integer_input

if TYPE_CHECKING:
    from biview_touch_ros.core.layout import HandLayout

__all__ = ["FLOAT32_MAX", "INTEGER_INPUT_TYPES", "RAW_DTYPES", "GloveCalibration", "SaturationMeter",
           "is_integer_input", "layout_index_map", "load_calibration", "reading_fault"]

MAX_TAXELS = 1_000_000
#: the largest finite float32 (a reading above it is inf as the model's float32 input)
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: ADC ranges up to this many counts are checked at every count; larger ones on a grid, then bisected
DENSE_COUNTS = 1 << 16
#: the per-taxel keys: one number (every taxel) or a list of C numbers
PER_TAXEL: tuple[tuple[str, ...], ...] = (("linear", "offset"), ("linear", "gain"), ("power_law", "a"),
                                          ("power_law", "b"), ("power_law", "c"), ("saturation",))


def _per_taxel(item: Field, doc: str, nullable: bool = False) -> Field:
    return Field("list", item=item, min_len=1, nullable=nullable,
                 doc=f"{doc}: one number (every taxel) or a list of num_taxels numbers (canonical order)")


_FINITE = Field("float")
_POSITIVE = Field("float", lo=0.0, lo_open=True)
_INDEX = Field("int", lo=0, hi=MAX_TAXELS - 1)
INDEX_MAP = Field("list", item=_INDEX, min_len=1, unique=True, nullable=True,
                  doc="wiring index of each canonical taxel (canonical taxel i <- raw[index_map[i]], C entries); "
                      "null: identity, or the hand layout file's index_map")


@dataclass(frozen=True)
class _Arrays:
    """The calibration as per-taxel float64 / int64 arrays (built once, on first use)."""

    index: np.ndarray | None
    sat: np.ndarray
    live: np.ndarray
    dead: np.ndarray
    p0: np.ndarray  # linear: offset; power law: a
    p1: np.ndarray  # linear: gain;   power law: 1 / b (apply) and b (to_raw) below
    p2: np.ndarray  # power law: c
    b: np.ndarray


@dataclass(frozen=True)
class GloveCalibration(Settings):
    """A raw glove's calibration (counts in wiring order -> model input units in canonical order).

    The file format, units and the conversion: the module docstring. Attributes are the file's
    keys (``adc``, ``linear``, ``power_law`` are records; per-taxel values tuples of 1 or C entries);
    ``source`` is the file it was read from.
    """

    TABLE: ClassVar = {
        "name": Field("str", empty_ok=True, optional=True, default="", doc="what this calibration is for"),
        "wiring_width": Field("int", lo=1, hi=MAX_TAXELS, doc="W: raw values per message, in wiring order"),
        "num_taxels": Field("int", lo=1, hi=MAX_TAXELS, doc="C: canonical taxels (the hand layout's num_taxels)"),
        "index_map": INDEX_MAP,
        "adc": Field("map", doc="counts -> ADC units (U = offset + scale * count)", spec={
            "scale": Field("float", lo=0.0, lo_open=True, doc="ADC units per count (e.g. V per count)"),
            "offset": Field("float", doc="ADC units at count 0"),
            "min_count": Field("int", lo=-(2**31), hi=2**31 - 1, doc="lowest count the ADC produces"),
            "max_count": Field("int", lo=-(2**31), hi=2**31 - 1, doc="highest count the ADC produces"),
        }),
        "linear": Field("map", optional=True, doc="reading = (U - offset) * gain (instead of power_law)", spec={
            "offset": _per_taxel(_FINITE, "U at zero reading (ADC units)"),
            "gain": _per_taxel(_POSITIVE, "model units per ADC unit, > 0"),
        }),
        "power_law": Field("map", optional=True, doc="U = a * F**b + c, inverted: F = ((U - c) / a)**(1 / b); "
                           "U <= c reads 0 (instead of linear)", spec={
            "a": _per_taxel(_POSITIVE, "ADC units per (model unit)**b, > 0"),
            "b": _per_taxel(_POSITIVE, "exponent, > 0"),
            "c": _per_taxel(_FINITE, "U at zero load (ADC units)"),
        }),
        "saturation": _per_taxel(Field("int", lo=-(2**31), hi=2**31 - 1),
                                 "raw count at/above which a taxel is saturated (clamped and counted); "
                                 "null: adc.max_count", nullable=True),
        "dead": Field("list", item=_INDEX, unique=True, doc="canonical taxel indices that read 0 (broken taxels)"),
    }
    PATTERN: ClassVar[str] = "calibration_{name}.yaml"
    WHAT: ClassVar[str] = "glove calibration"

    name: str
    wiring_width: int
    num_taxels: int
    index_map: tuple[int, ...] | None
    adc: Any
    linear: Any
    power_law: Any
    saturation: tuple[int, ...] | None
    dead: tuple[int, ...]

    #: the file the calibration was read from (not a settings key, not compared)
    source: str = field(default="<dict>", compare=False)

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, doc: Any, source: str = "glove calibration") -> GloveCalibration:
        """Validate ``doc`` (a per-taxel number becomes a 1-entry list) and build the calibration.

        Raises:
            ConfigError: ``"<source>: <key path>: <problem>, expected <...>"``.
        """
        if isinstance(doc, dict):
            doc = _lists_of_scalars(doc, source)
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        return obj

    def validate(self, source: str) -> None:
        """Cross-key rules: one model, the index map, per-taxel lengths, the ADC range, saturation, dead taxels."""
        W, C = self.wiring_width, self.num_taxels
        if (self.linear is None) == (self.power_law is None):
            both = "both are given" if self.linear is not None else "neither is given"
            raise fail(source, "linear", f"{both}; expected exactly one of linear (reading = (U - offset) * gain) "
                                         "or power_law (U = a * F**b + c)")
        if self.index_map is None:
            if W != C:
                raise fail(source, "index_map", f"null (identity) needs wiring_width == num_taxels, got "
                                                f"wiring_width {W} and num_taxels {C}; expected a list of {C} "
                                                "wiring indices (or the hand layout file's index_map)")
        else:
            _check_index_map(self.index_map, W, C, source, "index_map")
        model = "linear" if self.linear is not None else "power_law"
        rec = self.linear if self.linear is not None else self.power_law
        for key in ("offset", "gain") if model == "linear" else ("a", "b", "c"):
            _check_length(getattr(rec, key), C, source, f"{model}.{key}")
        lo, hi = self.adc.min_count, self.adc.max_count
        if lo >= hi:
            raise fail(source, "adc.max_count", f"{hi} is not above adc.min_count {lo}; expected "
                                                "min_count < max_count (the ADC's count range)")
        if self.saturation is not None:
            _check_length(self.saturation, C, source, "saturation")
            for i, s in enumerate(self.saturation):
                if not lo < s <= hi:
                    raise fail(source, f"saturation[{i}]" if len(self.saturation) > 1 else "saturation",
                               f"count {s} outside the ADC range, expected a count in ({lo}, {hi}] "
                               "(adc.min_count, adc.max_count]")
        for i, d in enumerate(self.dead):
            if d >= C:
                raise fail(source, f"dead[{i}]", f"taxel {d} out of range, expected a canonical index in [0, {C})")
        self._check_float32(source)

    def _float32(self, counts: np.ndarray) -> np.ndarray:
        """(N,) counts -> (N, C) float32 readings as :meth:`apply` gives them (no clamping, no range check)."""
        x = np.broadcast_to(np.asarray(counts, np.float64)[:, None], (len(counts), self.num_taxels))
        with np.errstate(all="ignore"):
            return self._convert(np.array(x)).astype(np.float32)

    def _check_float32(self, source: str) -> None:
        """Refuse a conversion whose float32 reading is not finite somewhere in ``[min_count, max_count]``.

        Monotone per taxel (module docstring): the two ends decide; the first bad count is then searched
        for the message (every count up to :data:`DENSE_COUNTS` of them, else a grid and bisection).
        """
        lo, hi = self.adc.min_count, self.adc.max_count
        ends = self._float32(np.array([lo, hi]))
        bad = ~np.isfinite(ends).all(axis=0)
        if not bad.any():
            return
        taxel = int(np.flatnonzero(bad)[0])
        count = self._first_overflow(taxel, lo, hi)
        value = float(self._float32(np.array([count]))[0, taxel])
        if self.linear is not None:
            key, what = "linear.gain", f"offset {self._arrays.p0[taxel]:g}, gain {self._arrays.p1[taxel]:g}"
        else:
            ar = self._arrays
            key = "power_law.b" if ar.b[taxel] < 1 else "power_law.a"
            what = f"a {ar.p0[taxel]:g}, b {ar.b[taxel]:g}, c {ar.p2[taxel]:g}"
        if self.num_taxels > 1 and len(getattr(self.linear or self.power_law, key.split(".")[1])) > 1:
            key = f"{key}[{taxel}]"
        raise fail(source, key, f"taxel {taxel} ({what}) reads {value} at count {count}, inside the ADC range "
                                f"[{lo}, {hi}]: the conversion overflows float32 (max {FLOAT32_MAX:.3g}); "
                                "expected a calibration whose readings are finite float32 over the whole ADC range")

    def _first_overflow(self, taxel: int, lo: int, hi: int) -> int:
        """The lowest count in ``[lo, hi]`` whose float32 reading of ``taxel`` is not finite (one exists)."""
        def finite(counts: np.ndarray) -> np.ndarray:
            return np.isfinite(self._float32(counts)[:, taxel])

        if hi - lo + 1 <= DENSE_COUNTS:
            counts = np.arange(lo, hi + 1, dtype=np.int64)
            return int(counts[np.flatnonzero(~finite(counts))[0]])
        grid = np.unique(np.linspace(lo, hi, DENSE_COUNTS + 1).round().astype(np.int64))
        ok = finite(grid)
        j = int(np.flatnonzero(~ok)[0])
        if j == 0:
            return int(grid[0])
        a, b = int(grid[j - 1]), int(grid[j])  # finite at a, not at b: monotone in between
        while b - a > 1:
            m = (a + b) // 2
            a, b = (m, b) if finite(np.array([m]))[0] else (a, m)
        return b

    # ------------------------------------------------------------------ derived
    @property
    def model(self) -> str:
        """``"linear"`` or ``"power_law"``."""
        return "linear" if self.linear is not None else "power_law"

    @cached_property
    def _arrays(self) -> _Arrays:
        C = self.num_taxels

        def per(values: tuple[float, ...]) -> np.ndarray:
            return np.broadcast_to(np.asarray(values, dtype=np.float64), (C,)).copy()

        sat = per(self.saturation if self.saturation is not None else (self.adc.max_count,)).astype(np.int64)
        dead = np.zeros(C, dtype=bool)
        dead[list(self.dead)] = True
        index = None if self.index_map is None else np.asarray(self.index_map, dtype=np.int64)
        if self.linear is not None:
            p0, p1, p2 = per(self.linear.offset), per(self.linear.gain), np.zeros(C)
            b = np.ones(C)
        else:
            b = per(self.power_law.b)
            p0, p1, p2 = per(self.power_law.a), 1.0 / b, per(self.power_law.c)
        return _Arrays(index, sat, ~dead, dead, p0, p1, p2, b)

    def _convert(self, x: np.ndarray) -> np.ndarray:
        """Counts (already clamped, canonical order, float64 (N, C)) -> model units, dead taxels 0."""
        ar = self._arrays
        u = self.adc.offset + self.adc.scale * x
        if self.linear is not None:
            out = (u - ar.p0) * ar.p1
        else:
            d = np.maximum(u - ar.p2, 0.0) / ar.p0
            out = np.power(d, ar.p1)
        out[:, ar.dead] = 0.0
        return out

    # ------------------------------------------------------------------ conversion
    def apply(self, raw: np.ndarray) -> np.ndarray:
        """(W,) or (N, W) integer counts in wiring order -> (C,) / (N, C) float32 model units in canonical order.

        Raises:
            ValueError: ``raw`` is not (W,) / (N, W) or not integer.
        """
        return self.apply_counted(raw)[0]

    def apply_counted(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray | int]:
        """:meth:`apply`, and how many (live) taxels of each frame were saturated: (N,) int64 (an int for (W,)).

        Raises:
            FrameError: ``out_of_range``: a count outside ``[adc.min_count, adc.max_count]`` (of the first such
                frame of a batch; :meth:`apply_screened` drops those frames instead), naming the wiring channel.
            ValueError: ``raw`` is not (W,) / (N, W) or not integer.
        """
        out, saturated, faults = self.apply_screened(raw)
        if faults:
            raise FrameError("out_of_range", faults[min(faults)])
        if np.asarray(raw).ndim == 1:
            return out[0], int(saturated[0])
        return out, saturated

    def apply_screened(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
        """(W,) / (N, W) counts -> ``((N, C) float32 readings, (N,) int64 saturated, {row: why out_of_range})``.

        A row with a count outside ``[adc.min_count, adc.max_count]`` (or, defensively, a reading that is
        not a finite float32) is not converted: its readings are 0 and the dict says what was wrong.
        """
        a = np.asarray(raw)
        if a.ndim not in (1, 2) or a.shape[-1] != self.wiring_width:
            raise ValueError(f"{self.source}: expected (W,) or (N, W) counts with W = {self.wiring_width} "
                             f"(wiring_width), got shape {a.shape}")
        if a.dtype.kind not in "iu":
            raise ValueError(f"{self.source}: expected integer ADC counts, got dtype {a.dtype}")
        ar = self._arrays
        x = a.reshape(-1, self.wiring_width).astype(np.int64)
        if ar.index is not None:
            x = x[:, ar.index]
        lo, hi = self.adc.min_count, self.adc.max_count
        outside = (x < lo) | (x > hi)
        bad_rows = np.flatnonzero(outside.any(axis=1))
        faults = {int(i): self._range_text(x[i], outside[i]) for i in bad_rows.tolist()}
        if bad_rows.size:
            x[bad_rows] = lo
        saturated = ((x >= ar.sat) & ar.live).sum(axis=1).astype(np.int64)
        x = np.minimum(x, ar.sat)
        with np.errstate(over="ignore", invalid="ignore"):
            out = self._convert(x.astype(np.float64)).astype(np.float32)
        for i in np.flatnonzero(~np.isfinite(out).all(axis=1)).tolist():  # cannot happen after validate()
            faults.setdefault(int(i), f"{self.source}: frame converts to a reading that is not a finite float32")
        if faults:
            rows = np.fromiter(faults, np.int64, len(faults))
            out[rows] = 0.0
            saturated[rows] = 0
        return out, saturated, faults

    def _range_text(self, x: np.ndarray, outside: np.ndarray) -> str:
        """Why one frame's counts (canonical order) are out of the ADC range: how many, the first, the range."""
        i = int(np.flatnonzero(outside)[0])
        channel = i if self._arrays.index is None else int(self._arrays.index[i])
        return (f"{int(outside.sum())} count(s) outside the ADC range [{self.adc.min_count}, {self.adc.max_count}] "
                f"of {self.source}, first {int(x[i])} on wiring channel {channel} (taxel {i}); expected counts "
                "this ADC can produce")

    def to_raw(self, units: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`apply`: (C,) / (N, C) model units (canonical) -> (W,) / (N, W) int64 counts (wiring).

        Counts are rounded and clipped to ``[adc.min_count, adc.max_count]`` (a power-law reading below
        0 is 0); wiring channels no canonical taxel maps to read ``adc.min_count``. Cast the result to
        the message's dtype (:data:`RAW_DTYPES`) after :meth:`check_input_type`.

        Raises:
            ValueError: ``units`` is not (C,) / (N, C) or holds NaN / inf.
        """
        u = np.asarray(units, dtype=np.float64)
        single = u.ndim == 1
        C, W = self.num_taxels, self.wiring_width
        if u.ndim not in (1, 2) or u.shape[-1] != C:
            raise ValueError(f"{self.source}: expected (C,) or (N, C) readings with C = {C} (num_taxels), "
                             f"got shape {u.shape}")
        if not np.isfinite(u).all():
            raise ValueError(f"{self.source}: to_raw needs finite readings")
        u = u.reshape(-1, C)
        ar = self._arrays
        if self.linear is not None:
            adc = u / ar.p1 + ar.p0
        else:
            with np.errstate(over="ignore"):
                adc = ar.p0 * np.power(np.maximum(u, 0.0), ar.b) + ar.p2
        lo, hi = self.adc.min_count, self.adc.max_count
        counts = np.clip(np.rint((adc - self.adc.offset) / self.adc.scale), lo, hi).astype(np.int64)
        if ar.index is None:
            out = counts
        else:
            out = np.full((u.shape[0], W), lo, dtype=np.int64)
            out[:, ar.index] = counts
        return out[0] if single else out

    # ------------------------------------------------------------------ fitting the rest
    def check_input_type(self, input_type: str, what: str = "input_type") -> None:
        """The ADC range must fit the integer type of ``input_type`` (a 12-bit ADC does not fit UInt8).

        Raises:
            ConfigError: ``input_type`` is not an integer type, or its range cannot hold the counts.
        """
        if input_type not in RAW_DTYPES:
            raise ConfigError(f"{self.source}: a calibration converts raw integer counts; {what} {input_type!r} is "
                              f"not one of {list(INTEGER_INPUT_TYPES)}")
        info = np.iinfo(RAW_DTYPES[input_type])
        lo, hi = self.adc.min_count, self.adc.max_count
        if lo < info.min or hi > info.max:
            raise ConfigError(f"{self.source}: adc: the count range [{lo}, {hi}] does not fit {what} {input_type} "
                              f"({INTEGER_INPUT_TYPES[input_type]}, counts in [{info.min}, {info.max}]); expected "
                              "a calibration for this glove's ADC or another input type")

    def check_layout(self, layout: HandLayout) -> GloveCalibration:
        """Check the calibration against the hand layout; returns the calibration to use.

        ``num_taxels`` must equal the layout's C. A layout file may declare ``index_map`` (a key
        :class:`~biview_touch_ros.core.layout.HandLayout` ignores): used when the calibration's is null
        (the returned calibration carries it), refused when both are given and differ.

        Raises:
            ConfigError: naming the calibration (and layout) file, the key and what was expected.
        """
        C = layout.num_taxels
        if self.num_taxels != C:
            raise fail(self.source, "num_taxels", f"{self.num_taxels} does not fit the hand layout "
                       f"{layout.source or layout.name} ({C} taxels); expected num_taxels {C} (a calibration "
                       "for this layout's glove)")
        from_layout = layout_index_map(layout)
        if from_layout is None:
            return self
        _check_index_map(from_layout, self.wiring_width, C, layout.source, "index_map",
                         f" (wiring_width {self.wiring_width} of {self.source})")
        if self.index_map is None:
            return self.replace(self.source, index_map=list(from_layout))
        if tuple(self.index_map) != tuple(from_layout):
            first = next(i for i, (a, b) in enumerate(zip(self.index_map, from_layout, strict=True)) if a != b)
            raise fail(self.source, "index_map", f"differs from the index_map of the hand layout {layout.source} "
                       f"(first at canonical taxel {first}: {self.index_map[first]} vs {from_layout[first]}); "
                       "expected it in one of the two files, or the same in both")
        return self

    @property
    def live_taxels(self) -> int:
        """Taxels that are not dead (the ones saturation is counted on)."""
        return self.num_taxels - len(self.dead)

    def describe(self) -> dict[str, Any]:
        """JSON-able summary for logs and summaries (file, model, W, C, index map, dead taxels)."""
        return {"source": self.source, "name": self.name, "model": self.model, "wiring_width": self.wiring_width,
                "num_taxels": self.num_taxels, "index_map": "identity" if self.index_map is None else "given",
                "adc_range": [self.adc.min_count, self.adc.max_count], "dead": list(self.dead)}


# ------------------------------------------------------------------------------------------ helpers


def _lists_of_scalars(doc: dict[str, Any], source: str) -> dict[str, Any]:
    """A copy of ``doc`` whose per-taxel numbers are 1-entry lists (bounds checked under the key's own path)."""
    out = dict(doc)
    for path in PER_TAXEL:
        parent: Any = out
        for k in path[:-1]:
            parent = parent.get(k) if isinstance(parent, dict) else None
        if not isinstance(parent, dict):
            continue
        key = path[-1]
        value = parent.get(key)
        if value is None or isinstance(value, (list, tuple)):
            continue
        dotted = ".".join(path)
        f = GloveCalibration.TABLE[path[0]]
        for k in path[1:]:
            f = f.table[k]
        assert f.item is not None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {dotted}: expected a number (every taxel) or a list of num_taxels "
                              f"numbers, got {value!r}")
        try:
            value = check(value, f.item, dotted)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        if len(path) > 1:
            parent = dict(parent)
            parent[key] = [value]
            out[path[0]] = parent
        else:
            out[key] = [value]
    return out


def _check_length(values: tuple[Any, ...], C: int, source: str, key: str) -> None:
    if len(values) not in (1, C):
        raise fail(source, key, f"expected one number (every taxel) or a list of {C} (num_taxels), got "
                                f"{len(values)} entries")


def _check_index_map(index_map: tuple[int, ...] | list[int], W: int, C: int, source: str, key: str,
                     where: str = "") -> None:
    if len(index_map) != C:
        raise fail(source, key, f"expected {C} entries (one wiring index per canonical taxel, num_taxels), got "
                                f"{len(index_map)}")
    for i, v in enumerate(index_map):
        if not 0 <= v < W:
            raise fail(source, f"{key}[{i}]", f"wiring index {v} out of range, expected an index in [0, {W}) "
                                              f"(wiring_width){where}")


def layout_index_map(layout: HandLayout) -> tuple[int, ...] | None:
    """The hand layout's ``index_map`` (wiring index of each canonical taxel, read and checked by
    :class:`~biview_touch_ros.core.layout.HandLayout`); None when its file has none."""
    return layout.index_map


def load_calibration(path: str | os.PathLike | None, *, input_type: str | None = None,
                     layout: HandLayout | None = None, option: str = "calibration_path") -> GloveCalibration | None:
    """The one way node, ``replay`` and ``windows`` get their calibration.

    Args:
        path: a calibration YAML, a shipped short name (``"example"`` -> ``config/calibration_example.yaml``),
            or ``""`` / None for none.
        input_type: the input type it serves (node); an integer type needs a calibration, and its range
            must hold the ADC's counts. None (offline): the bag's topic types decide later.
        layout: checked against (and its file's ``index_map`` taken, :meth:`GloveCalibration.check_layout`).
        option: the parameter / option that names the file (error messages).

    Returns:
        the calibration, or None when ``path`` is empty (allowed unless ``input_type`` is an integer type).

    Raises:
        ConfigError: an integer input type without a calibration, an invalid file (naming file and key
            path), a missing file, or a calibration that does not fit the type or the layout.
    """
    if path is None or str(path) == "":
        if input_type is not None and is_integer_input(input_type):
            raise ConfigError(f"input_type {input_type} carries raw ADC counts ({INTEGER_INPUT_TYPES[input_type]}) "
                              f"and needs a calibration: set {option} to a calibration YAML (counts -> the model's "
                              "input units; example: config/calibration_example.yaml)")
        return None
    try:
        cal = GloveCalibration.load(path)
        if input_type is not None and is_integer_input(input_type):
            cal.check_input_type(input_type)
        if layout is not None:
            cal = cal.check_layout(layout)
    except (ConfigError, FileNotFoundError) as exc:
        raise ConfigError(f"{option}: {exc}") from None
    return cal


# ------------------------------------------------------------------------------------------ checks of frames


def reading_fault(frame: np.ndarray, lo: float, hi: float) -> tuple[str, str] | None:
    """Whether a (C,) calibrated frame is something a glove can report: None, or ``(reason, what was wrong)``.

    ``non_finite``: a NaN / inf reading; ``out_of_range``: a reading outside ``[lo, hi]`` (the physical range,
    ``input.reading_min`` / ``reading_max`` of ``config/node.yaml``). Cheap on good frames (one min / max).
    """
    f = np.asarray(frame)
    if not f.size or (float(np.min(f)) >= lo and float(np.max(f)) <= hi):  # NaN compares False: checked below
        return None
    finite = np.isfinite(f)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        return "non_finite", f"{bad.size} NaN/inf reading(s), first at taxel {int(bad[0])}; expected finite readings"
    bad = np.flatnonzero((f < lo) | (f > hi))
    i = int(bad[0])
    return "out_of_range", (f"{bad.size} reading(s) outside the physical range [{lo:g}, {hi:g}] "
                            f"(input.reading_min, input.reading_max), first {float(f[i]):.4g} at taxel {i}")


class SaturationMeter:
    """The fraction of one glove's live taxel readings that were saturated over its last ``window`` frames.

    ``add(saturated, live)`` per frame (counts from :meth:`GloveCalibration.apply_counted`); :attr:`fraction`
    is ``sum(saturated) / sum(live)`` over the frames kept (0 before any). :meth:`persistent` is true once a
    whole window of frames was seen and the fraction is above ``warn_fraction``. Bounded memory (one ring).

    Args:
        window: frames kept (>= 1).
        warn_fraction: threshold in [0, 1] of :meth:`persistent`.
    """

    def __init__(self, window: int, warn_fraction: float) -> None:
        if int(window) < 1 or not 0.0 <= float(warn_fraction) <= 1.0:
            raise ValueError(f"SaturationMeter: window must be >= 1 and warn_fraction in [0, 1], got {window!r}, "
                             f"{warn_fraction!r}")
        self.window = int(window)
        self.warn_fraction = float(warn_fraction)
        self._ring = np.zeros((self.window, 2), dtype=np.int64)
        self._n = 0
        self._sum = np.zeros(2, dtype=np.int64)

    def add(self, saturated: int, live: int) -> None:
        """One frame: ``saturated`` of its ``live`` taxel readings were saturated."""
        row = self._ring[self._n % self.window]
        self._sum -= row
        row[:] = (int(saturated), int(live))
        self._sum += row
        self._n += 1

    @property
    def frames(self) -> int:
        """Frames in the window now (0..window)."""
        return min(self._n, self.window)

    @property
    def fraction(self) -> float:
        """Saturated share (0..1) of the live readings over the frames kept."""
        return float(self._sum[0]) / float(self._sum[1]) if self._sum[1] > 0 else 0.0

    def persistent(self) -> bool:
        """A full window of frames was seen and its saturated fraction is above ``warn_fraction``."""
        return self._n >= self.window and self.fraction > self.warn_fraction
