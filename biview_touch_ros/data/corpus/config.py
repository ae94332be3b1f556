"""Corpus config: load ``config/corpus_*.yaml`` (with ``extends``), apply overrides, validate.

The file's sections are declared in :data:`CORPUS_TABLE` and read into :class:`CorpusSettings`
(a frozen dataclass; every section is a frozen record, ``cfg.glove.rate_hz``). Task entries are
kept as given (deep-frozen, for the digest and the manifest) and validated against their family's
parameter spec by :mod:`biview_touch_ros.data.corpus.tasks`. Units are in the key names: ``_s``
seconds, ``_m`` metres, ``_rad`` radians, ``_n`` newtons, ``_hz`` hertz. ``[lo, hi]`` values are
uniform ranges.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.resources import config_path, load_settings
from biview_touch_ros.core.schema import ConfigError, Field, Settings, check, fail, thaw

F = Field

_QOS = F("map", spec={
    "reliability": F("choice", choices=("reliable", "best_effort")),
    "durability": F("choice", choices=("volatile", "transient_local")),
    "depth": F("int", lo=1, hi=10000),
})

_HOME = F("map", spec={
    "position_m": F("vec", n=3, lo=-5.0, hi=5.0),
    "rpy_rad": F("vec", n=3, lo=-7.0, hi=7.0),
})


def stream_table(**extras: Field) -> dict[str, Field]:
    """The table of a recorded device stream (glove, tracker): the common clock, delivery and QoS
    fields, then the stream's own ``extras`` (topics, frame ids, noise, ...)."""
    return {
        "rate_hz": F("float", lo=1.0, hi=2000.0, doc="sample rate (Hz)"),
        "clock_offset_s": F("range", lo=0.0, hi=1.0, doc="phase of the device's sample clock in a session (s)"),
        "stamp_jitter_s": F("float", lo=0.0, hi=0.1, doc="std of the header stamp jitter (s)"),
        "stamp_jitter_max_s": F("float", lo=0.0, hi=0.1, doc="stamp jitter clip (s), below half a period"),
        "transport_delay_s": F("range", lo=0.0, hi=1.0, doc="bag log time = stamp + this delay (s)"),
        "drop_rate": F("float", lo=0.0, hi=0.5, doc="probability of an independent frame drop"),
        "qos": _QOS,
        **extras,
    }


#: Declared layout of the corpus YAML (everything except the per-family task parameters).
CORPUS_TABLE: dict[str, Field] = {
    "corpus": F("map", spec={
        "name": F("str"),
        "seed": F("int", lo=0, hi=2**63 - 1),
        "hours": F("float", lo=1e-4, hi=10000.0, doc="target recorded hours (at least one session per task x role)"),
        "participants": F("int", lo=2, hi=999),
        "storage": F("choice", choices=("mcap", "sqlite3")),
        "layout": F("str", doc="hand layout file (config/ name or path)"),
        "session_duration_s": F("range", lo=5.0, hi=36000.0),
        "start_epoch_s": F("int", lo=0, hi=4_000_000_000),
        "session_gap_s": F("range", lo=0.0, hi=1e6),
        "idle_start_s": F("range", lo=0.5, hi=60.0),
        "idle_end_s": F("range", lo=0.5, hi=60.0),
        "cycle_gap_s": F("range", lo=0.2, hi=60.0),
    }),
    "splits": F("map", spec={
        "heldout_task": F("str", doc="task name held out entirely (split heldout_task)"),
        "test_participants": F("int", lo=1, hi=998),
        "val_fraction": F("float", lo=0.0, hi=0.5),
        "test_coverage": F("choice", choices=("none", "task", "task_role"),
                           doc="test participants get >= 1 session of every non-held-out task (x role)"),
    }),
    "glove": F("map", spec=stream_table(
        topics=F("map", spec={k: F("str") for k in ("left_taxels", "right_taxels", "left_force", "right_force")}),
        frame_ids=F("map", spec={"left": F("str"), "right": F("str")}),
        burst_rate_hz=F("float", lo=0.0, hi=10.0, doc="onsets of dropout bursts per second"),
        burst_frames=F("int_range", lo=1, hi=10000, doc="frames lost per burst"),
    )),
    "tracker": F("map", spec=stream_table(
        topics=F("map", spec={"left": F("str"), "right": F("str")}),
        frame_id=F("str"),
        position_noise_m=F("float", lo=0.0, hi=0.05),
        rotation_noise_rad=F("float", lo=0.0, hi=0.5),
        home=F("map", spec={"left": _HOME, "right": _HOME}),
    )),
    "participant": F("map", spec={
        "gain": F("range", lo=0.05, hi=20.0),
        "force_scale": F("range", lo=0.05, hi=20.0),
        "speed": F("range", lo=0.1, hi=10.0),
        "tremor_pos_m": F("range", lo=0.0, hi=0.01),
        "tremor_rot_rad": F("range", lo=0.0, hi=0.1),
        "force_tremor": F("range", lo=0.0, hi=0.3),
    }),
    "contact": F("map", spec={
        "touch_s": F("range", lo=0.0, hi=5.0),
        "touch_fraction": F("range", lo=0.0, hi=1.0),
        "release_s": F("range", lo=0.0, hi=5.0),
        "blob_sigma_m": F("range", lo=1e-4, hi=0.2),
        "blob_floor": F("float", lo=0.0, hi=1.0),
        "blob_jitter_m": F("float", lo=0.0, hi=0.05),
        "tremor_hz": F("range", lo=0.01, hi=100.0),
        "tremor_components": F("int", lo=1, hi=64),
        "coupling_gate_n": F("float", lo=1e-3, hi=100.0),
    }),
    "wrist_load": F("map", spec={
        "mass_kg": F("range", lo=0.0, hi=20.0, doc="held object mass per session and carrying role (task default)"),
        "gravity_m_s2": F("float", lo=0.0, hi=100.0),
        "normal": F("vec", n=3, lo=-1.0, hi=1.0, doc="hand-canonical grasp normal at the home pose"),
        "gate_n": F("float", lo=1e-3, hi=100.0, doc="carrying force (N) at which the load passes fully"),
    }),
    "choreography": F("map", spec={
        "support_jitter_s": F("range", lo=-5.0, hi=5.0, doc="per-event timing offset of the support role"),
    }),
    "stats": F("map", doc="corpus_stats.json settings (not part of the bag content digest)", spec={
        "smooth_s": F("float", lo=0.0, hi=5.0, doc="moving-average window of the region signals"),
        "baseline_quantile": F("float", lo=0.0, hi=0.5, doc="per-session region baseline quantile"),
        "xcorr_max_lag_s": F("float", lo=0.0, hi=5.0),
        "ridge_lag_s": F("range", lo=-5.0, hi=5.0, doc="other-hand feature lags (s), both signs"),
        "ridge_lag_step_s": F("float", lo=1e-3, hi=5.0),
        "ridge_alpha": F("float", lo=0.0, hi=1e6, doc="ridge penalty per standardized feature"),
        "frame_step": F("int", lo=1, hi=1000, doc="use every n-th frame as a ridge sample"),
        "min_target_std": F("float", lo=0.0, hi=100.0, doc="targets with a smaller scored std are skipped"),
        "highpass_s": F("float", lo=0.05, hi=60.0, doc="wrist trace: moving-average detrend window"),
        "contact_n": F("float", lo=0.0, hi=100.0, doc="wrist trace: hand force (N) counting as holding"),
    }),
    "motion": F("map", spec={
        "reach_direction": F("vec", n=3, lo=-1.0, hi=1.0, doc="hand-canonical (medial, forward, up) reach direction"),
        "tremor_hz": F("range", lo=0.01, hi=100.0),
        "tremor_components": F("int", lo=1, hi=64),
    }),
    "sensor": F("map", spec={
        "f0_n": F("float", lo=1e-3, hi=1000.0),
        "f0_spread": F("float", lo=0.0, hi=2.0),
        "crosstalk": F("float", lo=0.0, hi=1.0),
        "crosstalk_radius_m": F("float", lo=0.0, hi=0.2),
        "crosstalk_sigma_m": F("float", lo=1e-4, hi=0.2),
        "offset": F("range", lo=0.0, hi=1.0),
        "drift_per_min": F("float", lo=0.0, hi=1.0),
        "common_drift": F("float", lo=0.0, hi=1.0),
        "common_drift_period_s": F("range", lo=1.0, hi=1e6),
        "noise_std": F("float", lo=0.0, hi=1.0),
        "dead_fraction": F("range", lo=0.0, hi=1.0),
        "saturated_fraction": F("range", lo=0.0, hi=1.0),
        "adc_bits": F("int", lo=0, hi=32, doc="quantization bits of the reading (0 = none)"),
    }),
    "tasks": F("list", min_len=1, item=F("any_map"), doc="task programs (see tasks.py)"),
}

#: the stream sections (tables built by :func:`stream_table`)
STREAMS = ("glove", "tracker")

#: CLI / API override name -> dotted config key.
OVERRIDE_KEYS: dict[str, str] = {
    "hours": "corpus.hours",
    "participants": "corpus.participants",
    "seed": "corpus.seed",
    "storage": "corpus.storage",
    "rate_hz": "glove.rate_hz",
}

DEFAULT_CONFIG = "corpus_small.yaml"


def check_stream(stream: Any, path: str, source: str) -> None:
    """The stream's stamp jitter clip must stay below half its sample period (stamps keep increasing)."""
    half = 0.5 / stream.rate_hz
    if stream.stamp_jitter_max_s >= half:
        raise fail(source, f"{path}.stamp_jitter_max_s",
                   f"{stream.stamp_jitter_max_s} must be below half the sample period ({half:.6f} s at"
                   f" {path}.rate_hz={stream.rate_hz}) to keep stamps increasing")


@dataclass(frozen=True)
class CorpusSettings(Settings):
    """A validated corpus config (:data:`CORPUS_TABLE`); every section is a frozen record.

    ``tasks`` holds the task entries as written (deep-frozen mappings); :func:`.tasks.parse_tasks`
    validates them against their families and returns typed :class:`~.tasks.TaskSpec` objects.
    """

    TABLE: ClassVar[Mapping[str, Field]] = CORPUS_TABLE
    PATTERN: ClassVar[str] = "corpus_{name}.yaml"
    WHAT: ClassVar[str] = "corpus config"

    corpus: Any
    splits: Any
    glove: Any
    tracker: Any
    participant: Any
    contact: Any
    wrist_load: Any
    choreography: Any
    stats: Any
    motion: Any
    sensor: Any
    tasks: tuple[Mapping[str, Any], ...]

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<corpus config>") -> CorpusSettings:
        """Validate a (merged) corpus mapping; an ``extends`` line left in it is checked and dropped."""
        if isinstance(doc, dict) and "extends" in doc:
            doc = dict(doc)
            base = doc.pop("extends")
            if base is not None:
                try:
                    check(base, F("str"), "extends")
                except ConfigError as exc:
                    raise ConfigError(f"{source}: {exc}") from None
        return super().from_dict(doc, source)

    @classmethod
    def load(cls, name_or_path: str | os.PathLike | None = None,
             overrides: Mapping[str, Any] | None = None) -> CorpusSettings:
        """Read a corpus YAML (a path or a shipped ``config/`` name, ``extends`` resolved), apply overrides."""
        path = _resolve(name_or_path if name_or_path not in (None, "") else DEFAULT_CONFIG)
        return cls.from_dict(apply_overrides(load_raw(path), overrides), str(path))

    @classmethod
    def default_name(cls) -> str:
        """The config written when none is named."""
        return DEFAULT_CONFIG

    def validate(self, source: str) -> None:
        """Cross-field rules: stream jitter vs period, a reach direction, lag 0, a unit normal, a training split."""
        for sect in STREAMS:
            check_stream(getattr(self, sect), sect, source)
        if not any(self.motion.reach_direction):
            raise fail(source, "motion.reach_direction",
                       f"{list(self.motion.reach_direction)} is the zero vector, expected a direction")
        lo, hi = self.stats.ridge_lag_s
        if not lo <= 0.0 <= hi:
            raise fail(source, "stats.ridge_lag_s", f"[{lo}, {hi}] must include 0 (the target's own frame)")
        normal = self.wrist_load.normal
        if abs(sum(x * x for x in normal) - 1.0) > 1e-3:
            raise fail(source, "wrist_load.normal", f"{list(normal)} must be a unit vector")
        n_test = self.splits.test_participants
        if n_test >= self.corpus.participants:
            raise fail(source, "splits.test_participants",
                       f"{n_test} leaves no training participant (corpus.participants={self.corpus.participants})")


def _resolve(name: str | os.PathLike, relative_to: Path | None = None) -> Path:
    p = Path(name).expanduser()
    if p.exists():
        return p
    if relative_to is not None and (relative_to / p).exists():
        return relative_to / p
    try:
        return config_path(p.name)
    except FileNotFoundError as exc:
        raise ConfigError(f"corpus config {str(name)!r} not found ({exc})") from exc


def load_raw(path: str | os.PathLike) -> dict[str, Any]:
    """Read a corpus YAML and everything it ``extends`` (deep-merged, child wins); unvalidated."""
    return load_settings(_resolve(path), ConfigError)


def apply_overrides(doc: dict[str, Any], overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """Set ``overrides`` (names of :data:`OVERRIDE_KEYS`; ``None`` values are skipped) in a copy."""
    out = json.loads(json.dumps(doc))
    for name, value in (overrides or {}).items():
        if value is None:
            continue
        if name not in OVERRIDE_KEYS:
            raise ConfigError(f"unknown override {name!r} (known: {', '.join(OVERRIDE_KEYS)})")
        node = out
        *parents, leaf = OVERRIDE_KEYS[name].split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return out


def load_corpus_config(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> CorpusSettings:
    """Load, override and validate a corpus config file (:meth:`CorpusSettings.load`)."""
    return CorpusSettings.load(path, overrides)


#: config sections that do not change what is written into the bags (left out of the digest)
NON_CONTENT_SECTIONS = ("stats",)


def config_digest(cfg: CorpusSettings | Mapping[str, Any]) -> str:
    """Stable short hash of a validated config, or of ``{"config": cfg, ...}`` (key order independent,
    without :data:`NON_CONTENT_SECTIONS`); computed on the plain (:func:`~biview_touch_ros.core.schema.thaw`) form."""
    doc = {k: v for k, v in thaw(cfg).items() if k not in NON_CONTENT_SECTIONS}
    if "config" in doc and isinstance(doc["config"], dict):
        doc["config"] = {k: v for k, v in doc["config"].items() if k not in NON_CONTENT_SECTIONS}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def corpus_layout(name: str) -> HandLayout:
    """The hand layout ``corpus.layout`` names: a file path, else a shipped ``config/`` name.

    Raises:
        ConfigError: no such file; LayoutError: the file is not a valid layout.
    """
    p = Path(name)
    try:
        return HandLayout.from_file(p if p.exists() else config_path(name))
    except FileNotFoundError as exc:
        raise ConfigError(f"corpus.layout: hand layout {name!r} not found: {exc}") from exc
