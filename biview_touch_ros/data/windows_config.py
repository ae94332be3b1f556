"""``config/windows.yaml`` -> :class:`WindowsConfig`: how ``biview-touch windows`` turns bags into a window cache.

The frame -> pair -> window settings are the inference node's (:class:`~biview_touch_ros.stream.settings.StreamSettings`
of ``node_config``, i.e. ``config/node.yaml``) with the cache's own T (``window``, or the model
config's) and stride S, and so is the rate tolerance (node.yaml ``frame_rate_tolerance``, the one
rate rule :func:`~biview_touch_ros.stream.pipeline.rate_mismatch` of node, replay and cache); the rest
(frame rate, topics, label matching tolerances, budgets, write chunk) is the cache's. Every value
is declared once in :attr:`WindowsConfig.TABLE`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import Field, Settings, fail, thaw
from biview_touch_ros.data.bagio import DEFAULT_TOPICS
from biview_touch_ros.stream.settings import STRIDE, WINDOW, StreamSettings

__all__ = ["WindowsConfig", "load_windows_config"]

_TOPICS = {
    role: Field("str", doc=f"{role.replace('_', ' ')} glove taxel topic") if role in ("left", "right") else
    Field("str", nullable=True, doc=f"{role.replace('_', ' ')} topic; null: none (its labels are -1)")
    for role in DEFAULT_TOPICS
}


def shipped_or_path(name: str, key: str, source: str) -> Path:
    """``config/<name>``, or ``name`` itself when it is an absolute path (a missing file is a ConfigError)."""
    try:
        return Path(name) if Path(name).is_absolute() else config_path(name)
    except FileNotFoundError as exc:
        raise fail(source, key, f"{name!r} not found: {exc}") from None


def model_window(model_config: str, source: str) -> int:
    """T of ``model_config`` (through :meth:`ModelConfig.load`, the model config's own loader)."""
    from biview_touch_ros.model.config import ModelConfig

    mpath = shipped_or_path(model_config, "model_config", source)
    try:
        return int(ModelConfig.load(mpath).window)
    except ValueError as exc:  # the model config's ConfigError
        raise fail(source, "window", f"null, and model config {mpath} gives none: {exc}") from None


@dataclass(frozen=True)
class WindowsConfig(Settings):
    """Resolved ``config/windows.yaml`` (see the file for the meaning of each key).

    ``window`` is always T here (a ``null`` in the file is replaced by the model config's window).
    Besides the keys: :attr:`stream`, the :class:`StreamSettings` the cache is windowed with
    (``node_config``'s, with this T and stride), and :attr:`source`, the file.
    """

    TABLE: ClassVar = {
        "model_config": Field("str", doc="model config (config/<name> or an absolute path) whose window is T"),
        "node_config": Field("str", doc="node parameters (config/<name> or an absolute path) whose sync and "
                             "stale.timeout_s pair and restart the windows, as in the node and the replay, and "
                             "whose frame_rate_tolerance bounds a bag's paired-frame rate against rate_hz"),
        "window": Field("int", lo=WINDOW.lo, hi=WINDOW.hi, optional=True,
                        doc="T, frames per window (null: model_config's window)"),
        "stride": STRIDE,
        "rate_hz": Field("float", lo=0.0, lo_open=True, doc="nominal glove frame rate (Hz): frame <-> ms "
                         "conversion for horizons and wrist motion"),
        "topics": Field("map", spec=_TOPICS, doc="bag topic of each role (a role left out: its default topic)"),
        "force_match_ms": Field("float", lo=0.0, doc="a taxel frame's force sample must be stamped within this (ms)"),
        "pose_max_gap_ms": Field("float", lo=0.0, lo_open=True,
                                 doc="wrist poses are interpolated only between samples at most this far apart (ms)"),
        "budgets": Field("map", doc="session-level label budgets (biview_touch_ros.data.budgets)", spec={
            "fractions": Field("list", item=Field("float", lo=0.0, lo_open=True, hi=1.0), min_len=1,
                               doc="fractions of the train sessions"),
            "seed": Field("int", lo=0, doc="budget draw seed"),
        }),
        "write_chunk_windows": Field("int", lo=1, doc="windows buffered in RAM before each write to the cache"),
    }
    FILE: ClassVar[str] = "windows.yaml"
    WHAT: ClassVar[str] = "windows config"

    model_config: str
    node_config: str
    window: int
    stride: int
    rate_hz: float
    topics: Any
    force_match_ms: float
    pose_max_gap_ms: float
    budgets: Any
    write_chunk_windows: int

    #: the file the settings were read from (set by :meth:`from_dict`; not a settings key, not compared)
    source: str = field(default="<dict>", compare=False)
    #: the stream settings the cache is windowed with (set on construction; not a settings key)
    stream: ClassVar[StreamSettings]

    def __post_init__(self) -> None:
        super().__post_init__()
        path = shipped_or_path(self.node_config, "node_config", "windows config")
        object.__setattr__(self, "stream", StreamSettings.from_node_config(path, window=self.window,
                                                                           stride=self.stride))

    @classmethod
    def from_dict(cls, doc: Any, source: str = "windows config") -> WindowsConfig:
        """Validate ``doc`` (a null ``window``: the model config's; a topic role left out: its default topic).

        Raises:
            ConfigError: naming ``source``, the key path, the value and what was expected.
        """
        if isinstance(doc, dict):
            doc = dict(doc)
            if doc.get("window") is None and isinstance(doc.get("model_config"), str) and doc["model_config"]:
                doc["window"] = model_window(doc["model_config"], source)
            if isinstance(doc.get("topics"), dict):
                doc["topics"] = {**DEFAULT_TOPICS, **doc["topics"]}
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        return obj

    def validate(self, source: str) -> None:
        """The window restart gap must be longer than one frame."""
        if self.window is None:
            raise fail(source, "window", "null and no model_config to take it from")
        gap_ms = self.stream.stale_gap_ns / 1e6
        if gap_ms * self.rate_hz / 1000.0 <= 1.0:
            raise fail(source, "node_config", f"the window restart gap (stale.timeout_s of {self.node_config}, "
                       f"{gap_ms:g} ms) is not longer than one frame at rate_hz {self.rate_hz:g} Hz (every frame "
                       "would restart the windows)")

    def overridden(self, *, stride: int | None = None, window: int | None = None,
                   topics: dict[str, str | None] | None = None) -> WindowsConfig:
        """A copy with command-line overrides of S, T and per-role topics (``None``: keep the file's).

        Raises:
            ConfigError: an override out of bounds or an unknown topic role (naming the file).
        """
        changes: dict[str, Any] = {k: v for k, v in (("stride", stride), ("window", window)) if v is not None}
        given = {r: t for r, t in (topics or {}).items() if t is not None}
        if given:
            changes["topics"] = {**thaw(self.topics), **given}
        return self.replace(self.source, **changes) if changes else self

    @property
    def budget_fractions(self) -> tuple[float, ...]:
        """The label budget fractions, ascending, without repeats."""
        return tuple(sorted(set(self.budgets.fractions)))

    @property
    def budget_seed(self) -> int:
        """The budget draw seed."""
        return int(self.budgets.seed)

    def meta_record(self) -> dict[str, Any]:
        """The settings as a cache's ``meta.json`` records them (``config``; JSON-able, times in ms).

        The layout of caches built before the stream settings moved to ``node_config`` (readers of
        existing caches rely on it, e.g. ``budget_seed``), plus ``node_config``.
        """
        s = self.stream
        return {
            "window": self.window, "stride": self.stride, "rate_hz": self.rate_hz,
            "rate_tolerance": s.rate_tolerance, "topics": thaw(self.topics),
            "slop_ms": s.slop_ns / 1e6, "regression_tolerance_ms": s.regression_tolerance_ns / 1e6,
            "window_gap_ms": s.stale_gap_ns / 1e6, "force_match_ms": self.force_match_ms,
            "pose_max_gap_ms": self.pose_max_gap_ms, "budget_fractions": list(self.budget_fractions),
            "budget_seed": self.budget_seed, "write_chunk_windows": self.write_chunk_windows,
            "model_config": self.model_config, "node_config": self.node_config, "source": self.source,
        }


def load_windows_config(path: str | os.PathLike | None = None, *, stride: int | None = None, window: int | None = None,
                        topics: dict[str, str | None] | None = None) -> WindowsConfig:
    """``config/windows.yaml`` (or ``path``) with overrides of S, T and topics (:meth:`WindowsConfig.overridden`).

    Raises:
        ConfigError: unknown / missing keys or bad values, naming the file and the key.
    """
    return WindowsConfig.load(path).overridden(stride=stride, window=window, topics=topics)
