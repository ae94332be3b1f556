"""``config/evaluate.yaml``: :class:`EvaluateSettings` of ``biview-touch evaluate`` and its section tables."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch

from biview_touch_ros.core.schema import Field, Record, Settings
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.train.interventions import INTERVENTIONS, VISIBILITIES

#: metrics kept per run for the per-task tables and the paired claims
RUN_METRICS = ("phase.bacc", "contact.bacc", "wrist.bacc", "force.mae", "hidden_load.r2", "hidden_load.mae")


def _names(doc: str, choices: Sequence[str] | None = None) -> Field:
    """A list of names (any names, or entries of ``choices``); may be empty."""
    return Field("list", item=Field("str") if choices is None else Field("choice", choices=tuple(choices)), doc=doc)


def _budget(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, hi=1.0, doc=doc)


@dataclass(frozen=True, init=False)
class AblationPair(Record):
    """``{with: NAME, without: NAME}``: the backbone names of one ablation pair.

    ``with`` is a Python keyword, so the attribute is :attr:`with_` (the file key stays ``with``).
    """

    TABLE: ClassVar[dict[str, Field]] = {
        "with": Field("str", doc="backbone name trained with the loss term"),
        "without": Field("str", doc="backbone name trained without it"),
    }

    with_: str
    without: str

    def __init__(self, **keys: str) -> None:
        object.__setattr__(self, "with_", keys["with"])
        object.__setattr__(self, "without", keys["without"])

    def to_dict(self) -> dict[str, Any]:
        """``{"with": ..., "without": ...}`` (the file's keys)."""
        return {"with": self.with_, "without": self.without}


INTERVENTIONS_TABLE: dict[str, Field] = {
    "methods": _names("backbones that get the full grid (absent ones are skipped); the ablation partners always"
                      " get paired + temporal_shift / region_permutation at full visibility"),
    "split": Field("str", doc="eval split the interventions run on"),
    "budget": _budget("label budget of the fixed heads (every draw x head seed, per visibility)"),
    "max_windows": Field("int", lo=0, doc="evenly spaced subset of the split (0 = all)"),
    "visibilities": _names("target visibilities of the grid", VISIBILITIES),
    "names": _names("interventions of the grid (train/interventions.py)", INTERVENTIONS),
    "same_task": Field("bool", doc="cross-session donors come from the same task (falls back to any task)"),
    "shift_frames": Field("int", lo=0, doc="whole-source temporal shift (frames)"),
    "seed": Field("int", lo=0, doc="seed of the donors, permutations and visibility masks"),
}
TRANSITIONS_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split of the future-transition stage (the held-out task)"),
    "names": _names("source-context conditions", INTERVENTIONS),
}
FORCE_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split of the force stage"),
    "visibilities": _names("target masks besides full visibility", VISIBILITIES),
}
DEPENDENCE_TABLE: dict[str, Field] = {
    "methods": _names("backbones that get dependence maps"),
    "tasks": _names("tasks mapped ([] = every task)"),
    "windows_per_group": Field("int", lo=2, doc="windows per (task, active hand) group, evenly spaced"),
    "controls": Field("int", lo=0, doc="random-initialisation control models"),
    "repeats": Field("int", lo=0, doc="split-half repeats"),
    "batch_size": Field("int", lo=1, doc="windows per forward"),
    "seed": Field("int", lo=0, doc="seed of the controls and the split halves"),
}
CALIBRATION_TABLE: dict[str, Field] = {
    "split": Field("str", doc="split the calibrated heads are scored on (fitted on validation sessions)"),
    "budget": _budget("label budget of the calibrated heads"),
    "methods": _names("backbone names ([] = every frozen method)"),
}
CLAIMS_TABLE: dict[str, Field] = {
    "split": Field("str", doc="eval split of the claims"),
    "visibility": Field("choice", choices=VISIBILITIES, doc="target visibility of the label-efficiency claims"),
    "budget": _budget("label budget of the label-efficiency claims"),
    "random_init": Field("str", doc="method name of the random-init control row written by probe"),
    "coupling_metric": Field("choice", choices=RUN_METRICS, doc="metric of the coupled / uncoupled claims"),
    "no_gain_margin": Field("float", lo=0.0, doc="pp: 'no gain on uncoupled tasks' holds when the CI's upper end"
                                                 " is below this"),
    "calibration_tasks": _names("tasks of the calibration claims", ("phase", "contact", "transition", "wrist")),
    "hidden_load_metric": Field("choice", choices=("hidden_load.r2",), optional=True, default="hidden_load.r2",
                                doc="metric of the hidden-load claims (R², difference in R² units)"),
    "hidden_load_visibilities": Field("list", item=Field("choice", choices=VISIBILITIES[1:]), optional=True,
                                      default=("region",),
                                      doc="masked target visibilities the hidden-load claims are made at (one"
                                          " claim entry per visibility; hand = only the other hand shows the load)"),
    "hidden_load_no_gain_margin": Field("float", lo=0.0, optional=True, default=0.02,
                                        doc="R²: 'no hidden-load gain on uncoupled tasks' holds when the CI's upper"
                                            " end is below this"),
    "hidden_load_source_interventions": Field(
        "list", item=Field("choice", choices=INTERVENTIONS[1:]), optional=True,
        default=("temporal_shift", "cross_session_matched_phase"),
        doc="interventions of the hidden_load_needs_synchronized_source claim (one entry per intervention and"
            " hidden-load visibility): R² with the synchronized source minus R² with this source"),
}


@dataclass(frozen=True)
class EvaluateSettings(Settings):
    """``config/evaluate.yaml`` (see the file, and each field's ``doc``, for the meaning of every key).

    Sections are frozen records: ``settings.interventions.seed``, ``settings.sync_ablation.with_``.
    """

    TABLE: ClassVar[dict[str, Field]] = {
        "main_method": Field("str", doc="backbone name (from `probe --backbone NAME=...`) the report headlines"),
        "reference_methods": _names("frozen SSL baselines for the relative-gain claim"),
        "sync_ablation": Field("map", record=AblationPair, doc="backbone names of the L_sync ablation pair"),
        "layout_ablation": Field("map", record=AblationPair, doc="backbone names of the L_layout ablation pair"),
        "compute_dtype": Field("choice", choices=COMPUTE_DTYPES, doc="dtype of the intervention forwards"),
        "batch_size": Field("int", lo=1, doc="windows per forward"),
        "interventions": Field("map", spec=INTERVENTIONS_TABLE, doc="source-context interventions x visibility"),
        "transitions": Field("map", spec=TRANSITIONS_TABLE, doc="future contact transitions on the held-out task"),
        "force": Field("map", spec=FORCE_TABLE, doc="force regression under target masking"),
        "dependence": Field("map", spec=DEPENDENCE_TABLE, doc="per-region dependence maps vs ground-truth coupling"),
        "calibration": Field("map", spec=CALIBRATION_TABLE, doc="temperature per head, fitted on validation"),
        "claims": Field("map", spec=CLAIMS_TABLE, doc="claims.json (train/claims.py): holds is computed from the CI"),
    }
    WHAT: ClassVar[str] = "evaluate settings"

    main_method: str
    reference_methods: tuple[str, ...]
    sync_ablation: AblationPair
    layout_ablation: AblationPair
    compute_dtype: str
    batch_size: int
    interventions: Any
    transitions: Any
    force: Any
    dependence: Any
    calibration: Any
    claims: Any

    @classmethod
    def default_name(cls) -> str:
        """``config/evaluate.yaml``."""
        return "evaluate"

    @classmethod
    def from_dict(cls, doc: Any, source: str = "evaluate settings") -> EvaluateSettings:
        """Validate every key and sub-key against :attr:`TABLE`; raises :class:`ConfigError` naming ``source``."""
        return super().from_dict(doc, source)

    @property
    def dtype(self) -> torch.dtype:
        """Compute dtype of the intervention forwards."""
        return torch.bfloat16 if self.compute_dtype == "bfloat16" else torch.float32
