"""Probe protocol (``biview-touch probe``): frozen-backbone readouts and raw baselines on identical label subsets.

Protocol (every number of it in ``config/probe.yaml``):

* **Budgets**: session-level, nested 5/10/25 % of the train sessions, stratified by task x role
  (``data/budgets.py``), drawn ``budget_draws`` times independently; each draw's labelled sessions
  are split into fit and validation sessions (``val_fraction``, the tail of the budget order).
* **Methods**: one per ``--backbone NAME=CHECKPOINT`` and readout protocol (``readouts`` per decoder
  kind; the within-hand baseline gets ``per_hand`` and ``bilateral``), a **random-init control**
  (``random_init``: the first backbone's architecture and input normalization with freshly
  initialised, never trained weights, written to ``OUT/controls/random_init.pt``), and supervised
  baselines (``raw_mlp``, ``dual_cnn``) trained end to end from normalized raw windows.
* **Target visibility** (``visibilities``): ``full`` (both hands visible; both hands' labels
  scored), ``region`` (one functional group of the target hand hidden) and ``hand`` (the whole
  target hand hidden). Under a masked visibility every window gives two samples, one per target
  hand, labelled with the target hand's per-hand labels only; the masks depend only on (window,
  target hand, ``visibility_seed``), so every method sees the same hidden tokens (raw baselines
  get the hidden taxel patches zeroed, the normalized mean).
* **Probe-only task** ``hidden_load`` (``tasks``): the mean raw reading of the target hand's hidden
  taxel-time cells (``data/hidden_load.py``), computed from the cache's raw windows and the same
  deterministic masks the features use; fitted like ``force`` (per hand, standardized) under the
  masked visibilities only (under ``full`` nothing is hidden: the task is left out of those heads).
  It never enters ``--export`` (the exported heads are always the five shipped tasks).
* **Fitting**: AdamW with early stopping on the validation sessions' loss (``eval_every``,
  ``patience``, ``max_steps``); the learning rate is chosen from ``lr_grid`` on validation with the
  first head seed of draw 0 for each (method, visibility, budget) and reused for the other draws
  and seeds. No test or held-out window is read before scoring.

Frozen features are computed once per (backbone, visibility, sample set) and cached as memmaps
under ``OUT/features/NAME/``. Outputs under ``OUT``: ``probe.json`` (settings, methods, every
draw's budget sessions, one record per trained readout with steps used, best step and chosen lr),
``heads/<method>/<vis>_d<draw>_b<pct>_s<seed>.pt`` (``weights_only``-loadable) and
``predictions/<method>/<same>_<split>.npz`` (probabilities / newtons per sample + window index +
target hand). ``--export FILE`` writes a Predictor-ready checkpoint: a backbone plus its bilateral
heads (full visibility, draw 0), temperature-calibrated on the validation sessions. Metrics are
computed by ``biview-touch evaluate``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.core.schema import Field, Settings, fail, thaw
from biview_touch_ros.core.vocab import COMPUTE_DTYPES
from biview_touch_ros.model.heads import ALL_TASKS
from biview_touch_ros.serving.checkpoint import CheckpointError, build_model, load_checkpoint, save_checkpoint
from biview_touch_ros.train.baselines import BASELINES, build_baseline
from biview_touch_ros.train.batches import gather_windows
from biview_touch_ros.train.cachedata import CacheView, open_cache
from biview_touch_ros.train.features import encode_sample_features
from biview_touch_ros.train.fit import FitSettings, fit_module, fit_with_lr_choice, predict_module
from biview_touch_ros.train.interventions import VISIBILITIES
from biview_touch_ros.train.readouts import PROBE_ONLY_TASKS, PROBE_TASKS, READOUTS, make_readout
from biview_touch_ros.train.runlog import provenance, write_json

PROBE_FILE = "probe.json"
#: relative tolerance of the control-vs-backbone input-statistics check: the same cache split, seed and
#: stats_windows give the same statistics up to float rounding, but a corpus generated on another CPU class
#: (AVX2 vs AVX-512) differs in the last bits (measured: ~1e-7 relative in the statistics)
STATS_RTOL = 1e-5
RANDOM_INIT = "random_init"


class ProbeError(RuntimeError):
    """Probing cannot run (bad backbone argument, empty subset, ...)."""


# ---------------------------------------------------------------------------------------- settings
def _fraction(doc: str) -> Field:
    return Field("float", lo=0.0, lo_open=True, hi=1.0, doc=doc)


#: ``baselines.raw_mlp`` (train/baselines.py:RawMLP)
RAW_MLP_TABLE: dict[str, Field] = {
    "token_dim": Field("int", lo=1, doc="per-(hand, patch) projection width h (capacity-matched to the heads)"),
}
#: ``baselines.dual_cnn`` (train/baselines.py:DualBranchCNN)
DUAL_CNN_TABLE: dict[str, Field] = {
    "channels": Field("list", item=Field("int", lo=1), n=2, doc="[c1, c2] conv widths of each hand's branch"),
    "kernel": Field("int", lo=1, doc="temporal kernel size (frames, odd)"),
    "fusion_hidden": Field("int", lo=1, doc="width of the fusion MLP"),
}
_DECODERS = ("cross", "dense", "within")


@dataclass(frozen=True)
class ProbeSettings(Settings):
    """``config/probe.yaml`` (see the file, and each field's ``doc``, for the meaning of every key).

    Derived views: :attr:`fit` (the optimizer settings of one head), :attr:`random_init_seed`
    (``None`` when the control is disabled), :attr:`export_budget` / :attr:`export_seed`,
    :attr:`baseline_names` and :meth:`baseline_settings`, :meth:`readouts_for`; :meth:`to_record`
    is the settings record stored in ``probe.json``. ``budgets`` are kept in ascending order.
    """

    TABLE: ClassVar[dict[str, Field]] = {
        "budgets": Field("list", item=_fraction("label budget"), min_len=1,
                         doc="fractions of TRAIN sessions in (0, 1] (nested within a draw; task x role stratified)"),
        "budget_seed": Field("int", lo=0, nullable=True,
                             doc="seed of the budget order; null = the cache's budget seed (windows.yaml)"),
        "budget_draws": Field("int", lo=1, doc="independent draws of the labelled sessions"),
        "head_seeds": Field("list", item=Field("int", lo=0), min_len=1,
                            doc="independently initialised heads per (method, visibility, draw, budget)"),
        "tasks": Field("list", item=Field("choice", choices=PROBE_TASKS), min_len=1, unique=True,
                       doc="tasks the heads are trained on (a distinct subset of the shipped ALL_TASKS plus the"
                           " probe-only hidden_load, which is fitted under masked visibilities only)"),
        "eval_splits": Field("list", item=Field("str"), min_len=1,
                             doc="splits the trained heads are scored on (missing splits are skipped)"),
        "max_eval_windows": Field("int", lo=0, doc="cap per eval split (evenly spaced subset; 0 = all windows)"),
        "visibilities": Field("list", item=Field("choice", choices=VISIBILITIES), min_len=1, unique=True,
                              doc="target visibility conditions (full / region / hand)"),
        "visibility_seed": Field("int", lo=0, doc="seed of the region masks (one fixed mask per window and hand)"),
        "val_fraction": Field("float", lo=0.0, hi=0.9,
                              doc="of each budget's labelled sessions, held out for early stopping and the lr"),
        "max_steps": Field("int", lo=1, doc="optimizer steps at most per head training"),
        "eval_every": Field("int", lo=1, doc="steps between validation-loss evaluations"),
        "patience": Field("int", lo=1, doc="evaluations without improvement before stopping"),
        "lr_grid": Field("list", item=_fraction("learning rate"), min_len=1,
                         doc="AdamW learning rates in (0, 1]; chosen on validation (draw 0, first head seed)"),
        "batch_size": Field("int", lo=1, doc="samples per optimizer step"),
        "weight_decay": Field("float", lo=0.0, hi=10.0, doc="AdamW weight decay"),
        "class_weighting": Field("choice", choices=("balanced", "none"),
                                 doc="balanced (inverse class frequency in the subset) | none"),
        "class_weight_cap": Field("float", lo=1.0, doc="largest class / positive weight"),
        "loss_weights": Field("map", spec={t: Field("float", lo=0.0, optional=True, default=1.0,
                                                    doc=f"weight of the {t} loss (default 1)") for t in PROBE_TASKS},
                              doc="per-task loss weights (tasks left out weigh 1)"),
        "feature_dtype": Field("choice", choices=("float16", "float32"), doc="storage of the cached frozen features"),
        "feature_batch": Field("int", lo=1, doc="samples per backbone forward when caching features"),
        "compute_dtype": Field("choice", choices=COMPUTE_DTYPES, doc="dtype of the backbone forwards"),
        "readouts": Field("map", spec={k: Field("list", item=Field("choice", choices=READOUTS), min_len=1,
                                                doc=f"readout protocols of {k}-decoder backbones")
                                       for k in _DECODERS},
                          doc="readout protocols per backbone decoder kind (train/readouts.py)"),
        "baselines": Field("map", spec={
            "raw_mlp": Field("map", spec=RAW_MLP_TABLE, optional=True, doc="raw-input MLP (absent = not offered)"),
            "dual_cnn": Field("map", spec=DUAL_CNN_TABLE, optional=True, doc="dual-branch CNN (absent = not offered)"),
        }, doc="supervised raw-input baselines offered (same subsets, protocol and optimizer)"),
        "random_init": Field("map", spec={
            "enabled": Field("bool", doc="train the random-init control row"),
            "seed": Field("int", lo=0, doc="initialisation seed of the control"),
        }, doc="control: the first backbone's architecture and input statistics, never trained"),
        "export": Field("map", spec={
            "budget": _fraction("label budget of the exported heads (1.0 = every train session)"),
            "seed": Field("int", lo=0, doc="head seed of the exported heads"),
        }, doc="heads shipped inside the exported checkpoint (--export), temperature-calibrated"),
    }
    WHAT: ClassVar[str] = "probe settings"

    budgets: tuple[float, ...]
    budget_seed: int | None
    budget_draws: int
    head_seeds: tuple[int, ...]
    tasks: tuple[str, ...]
    eval_splits: tuple[str, ...]
    max_eval_windows: int
    visibilities: tuple[str, ...]
    visibility_seed: int
    val_fraction: float
    max_steps: int
    eval_every: int
    patience: int
    lr_grid: tuple[float, ...]
    batch_size: int
    weight_decay: float
    class_weighting: str
    class_weight_cap: float
    loss_weights: Any
    feature_dtype: str
    feature_batch: int
    compute_dtype: str
    readouts: Any
    baselines: Any
    random_init: Any
    export: Any

    #: the file the settings were read from (set by :meth:`from_dict`; not a settings key)
    source: ClassVar[str] = "<dict>"

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "budgets", tuple(sorted(self.budgets)))

    @classmethod
    def default_name(cls) -> str:
        """``config/probe.yaml``."""
        return "probe"

    @classmethod
    def from_dict(cls, doc: Any, source: str = "probe settings") -> ProbeSettings:
        """Validate every key against :attr:`TABLE`; raises :class:`ConfigError` naming ``source``."""
        obj = super().from_dict(doc, source)
        object.__setattr__(obj, "source", source)
        return obj

    def validate(self, source: str) -> None:
        """Cross-field rules: the dual-branch CNN's kernel is odd; a probe-only task needs a masked visibility."""
        probe_only = [t for t in self.tasks if t in PROBE_ONLY_TASKS]
        if probe_only and set(self.visibilities) <= {"full"}:
            raise fail(source, "tasks", f"{probe_only} need a masked target visibility (region or hand) in"
                                        f" visibilities, got {list(self.visibilities)}: under full nothing is hidden")
        cnn = self.baselines.dual_cnn
        if cnn is not None and cnn.kernel % 2 == 0:
            raise fail(source, "baselines.dual_cnn.kernel", f"{cnn.kernel} is even, expected an odd kernel size")

    @property
    def fit(self) -> FitSettings:
        """Optimization settings of one head (learning rate: the first of :attr:`lr_grid`)."""
        return FitSettings(max_steps=self.max_steps, batch_size=self.batch_size, lr=float(self.lr_grid[0]),
                           weight_decay=self.weight_decay, class_weighting=self.class_weighting,
                           class_weight_cap=self.class_weight_cap,
                           loss_weights={t: getattr(self.loss_weights, t) for t in PROBE_TASKS},
                           eval_every=self.eval_every, patience=self.patience)

    @property
    def random_init_seed(self) -> int | None:
        """Seed of the random-init control, or None when ``random_init.enabled`` is false."""
        return self.random_init.seed if self.random_init.enabled else None

    @property
    def export_budget(self) -> float:
        """Label budget of the exported heads."""
        return self.export.budget

    @property
    def export_seed(self) -> int:
        """Head seed of the exported heads."""
        return self.export.seed

    @property
    def baseline_names(self) -> tuple[str, ...]:
        """The baselines with a settings block (in :data:`BASELINES` order)."""
        return tuple(b for b in BASELINES if getattr(self.baselines, b) is not None)

    def baseline_settings(self, name: str) -> dict[str, Any]:
        """Plain settings block of baseline ``name`` (for :func:`build_baseline` and the records)."""
        block = getattr(self.baselines, name, None) if name in BASELINES else None
        if block is None:
            raise ProbeError(f"baseline {name!r} has no settings block in {self.source}")
        return block.to_dict()

    def readouts_for(self, decoder: str) -> tuple[str, ...]:
        """Readout protocols of a backbone with decoder kind ``decoder``."""
        return getattr(self.readouts, decoder)

    def tasks_at(self, visibility: str) -> tuple[str, ...]:
        """Tasks fitted under ``visibility``: every task, less the probe-only ones under ``full``."""
        if visibility == "full":
            return tuple(t for t in self.tasks if t not in PROBE_ONLY_TASKS)
        return self.tasks

    def to_record(self) -> dict[str, Any]:
        """JSON record of the settings (stored in ``probe.json``)."""
        return {
            "budgets": list(self.budgets), "budget_seed": self.budget_seed, "budget_draws": self.budget_draws,
            "head_seeds": list(self.head_seeds), "tasks": list(self.tasks), "eval_splits": list(self.eval_splits),
            "max_eval_windows": self.max_eval_windows, "visibilities": list(self.visibilities),
            "visibility_seed": self.visibility_seed, "val_fraction": self.val_fraction,
            "lr_grid": list(self.lr_grid), "fit": dict(self.fit.__dict__),
            "feature_dtype": self.feature_dtype, "compute_dtype": self.compute_dtype,
            "readouts": thaw(self.readouts), "baselines": {b: self.baseline_settings(b) for b in self.baseline_names},
            "random_init": {"enabled": self.random_init.enabled, "seed": self.random_init_seed},
            "export": {"budget": self.export_budget, "seed": self.export_seed}, "source": self.source,
        }


# ---------------------------------------------------------------------------------------- methods
@dataclass(frozen=True)
class Method:
    """One row of the label-efficiency table.

    Attributes:
        name: display name (``biview``, ``within/per_hand``, ``raw_mlp``, ...).
        kind: ``frozen`` (readout on a frozen backbone) or ``supervised`` (raw baseline).
        backbone: backbone name (frozen) or None.
        readout: readout protocol (frozen) or the baseline name (supervised).
    """

    name: str
    kind: str
    backbone: str | None
    readout: str

    @property
    def slug(self) -> str:
        """File-system name."""
        return self.name.replace("/", "__")


def parse_backbones(items: Sequence[str]) -> dict[str, Path]:
    """``["NAME=PATH", ...]`` -> ordered {name: path}; errors name the bad item."""
    out: dict[str, Path] = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep or not name or not path:
            raise ProbeError(f"--backbone {it!r}: expected NAME=CHECKPOINT, e.g. biview=runs/cross/checkpoint.pt")
        if name in out or name in BASELINES:
            raise ProbeError(f"--backbone name {name!r} is repeated or clashes with a baseline name")
        if not all(c.isalnum() or c in "_-." for c in name):
            raise ProbeError(f"--backbone name {name!r}: use letters, digits, '_', '-', '.' only")
        out[name] = Path(path)
    return out


def budget_tag(fraction: float) -> str:
    """``0.05`` -> ``"b5"`` (percent, up to one decimal)."""
    pct = round(100 * fraction, 1)
    return f"b{int(pct)}" if pct == int(pct) else f"b{pct}"


# ---------------------------------------------------------------------------------------- samples
@dataclass(frozen=True)
class SampleSet:
    """(window, target hand) samples under one target-visibility condition.

    Attributes:
        visibility: ``full`` | ``region`` | ``hand``.
        window: (M,) int64 window index per sample.
        target: (M,) int8 target hand (-1 = full visibility, both hands scored; 0 left, 1 right).
        mask: (M, P, K) bool hidden target tokens, or None (full visibility).
    """

    visibility: str
    window: np.ndarray
    target: np.ndarray
    mask: np.ndarray | None

    def __len__(self) -> int:
        return int(self.window.size)

    @property
    def key(self) -> np.ndarray:
        """(M,) int64 identity of each sample (for feature-cache checks)."""
        return self.window.astype(np.int64) * 3 + (self.target.astype(np.int64) + 1)

    def subset(self, rows: np.ndarray) -> SampleSet:
        """The samples at ``rows``."""
        return SampleSet(self.visibility, self.window[rows], self.target[rows],
                         None if self.mask is None else self.mask[rows])

    def rows_of(self, windows: np.ndarray) -> np.ndarray:
        """Sample rows whose window is in ``windows`` (ascending rows)."""
        return np.flatnonzero(np.isin(self.window, windows))


class VisibilityMasks:
    """Deterministic target masks per (window, target hand): the same hidden tokens for every method.

    ``region``: one functional group hidden over the whole window (``interventions.visibility_mask``
    drawn once for all 2N (window, hand) slots of the cache from ``seed``); ``hand``: everything.
    """

    def __init__(self, layout: HandLayout, num_windows: int, num_patches: int, seed: int) -> None:
        from biview_touch_ros.train.interventions import visibility_mask

        self.num_patches, self.num_regions = num_patches, layout.num_regions
        region = visibility_mask("region", layout, 2 * num_windows, num_patches, seed)
        self._region = region.numpy().reshape(num_windows, 2, num_patches, layout.num_regions)

    def samples(self, index: np.ndarray, visibility: str) -> SampleSet:
        """Samples of windows ``index`` under ``visibility`` (masked: all left targets, then all right)."""
        index = np.asarray(index, dtype=np.int64)
        if visibility == "full":
            return SampleSet("full", index, np.full(index.size, -1, np.int8), None)
        win = np.concatenate([index, index])
        tgt = np.concatenate([np.zeros(index.size, np.int8), np.ones(index.size, np.int8)])
        return SampleSet(visibility, win, tgt, self.mask_of(win, tgt, visibility))

    def mask_of(self, window: np.ndarray, target: np.ndarray, visibility: str) -> np.ndarray:
        """(M, P, K) hidden tokens of the (window, target hand) samples under a masked ``visibility``."""
        window, target = np.asarray(window, dtype=np.int64), np.asarray(target, dtype=np.int64)
        if visibility == "hand":
            return np.ones((window.size, self.num_patches, self.num_regions), dtype=bool)
        if visibility == "region":
            if window.size and (target.min() < 0 or target.max() > 1):
                raise ProbeError("region masks need target hands 0 / 1, got a full-visibility sample (-1)")
            return self._region[window, target]
        raise ProbeError(f"no mask for target visibility {visibility!r}")


def hidden_load_labels(view: CacheView, samples: SampleSet, layout: HandLayout, patch_len: int,
                       chunk: int = 256) -> np.ndarray:
    """(M, 2) float32 ``hidden_load`` label of each sample (``data/hidden_load.py``), in raw reading units.

    The target hand's column holds the mean raw reading of its hidden cells under the sample's mask;
    the other hand's column, every full-visibility sample and a sample with nothing hidden are NaN
    (missing).
    """
    from biview_touch_ros.data.hidden_load import hidden_load

    out = np.full((len(samples), 2), np.nan, dtype=np.float32)
    if samples.mask is None:
        return out
    for hand, side in ((0, view.left), (1, view.right)):
        rows = np.flatnonzero(samples.target == hand)
        for i in range(0, rows.size, chunk):
            r = rows[i:i + chunk]
            out[r, hand] = hidden_load(gather_windows(side, samples.window[r]), samples.mask[r],
                                       layout.region_of_taxel, patch_len)
    return out


class HiddenLoadTargets:
    """``hidden_load`` labels of saved prediction samples (``biview-touch evaluate``), recomputed from the
    probe record's ``targets.hidden_load`` (patch layout and mask seed) with the probe's own masks and
    :func:`hidden_load_labels`; memoized per sample set (every run of a split x visibility shares one).
    """

    def __init__(self, view: CacheView, layout: HandLayout, record: Mapping[str, Any]) -> None:
        self.view, self.layout = view, layout
        self.spec = (record.get("targets") or {}).get("hidden_load")
        self.masks = (VisibilityMasks(layout, len(view), int(self.spec["num_patches"]),
                                      int(self.spec["visibility_seed"])) if self.spec else None)
        self._memo: dict[tuple, np.ndarray] = {}

    @property
    def enabled(self) -> bool:
        """Whether the probe run fitted ``hidden_load``."""
        return self.spec is not None

    def labels(self, index: np.ndarray, target: np.ndarray | None, visibility: str) -> np.ndarray | None:
        """(n, 2) labels of the samples (window ``index``, ``target`` hand), or None (not probed / ``full``)."""
        if self.masks is None or visibility == "full" or target is None:
            return None
        index, target = np.asarray(index, dtype=np.int64), np.asarray(target, dtype=np.int8)
        key = (visibility, index.tobytes(), target.tobytes())
        if key not in self._memo:
            smp = SampleSet(visibility, index, target, self.masks.mask_of(index, target, visibility))
            self._memo[key] = hidden_load_labels(self.view, smp, self.layout, int(self.spec["patch_len"]))
        return self._memo[key]


def _subset_labels(labels: Mapping[str, np.ndarray], rows: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[rows] for k, v in labels.items()}


# ---------------------------------------------------------------------------------------- features
class FeatureStore:
    """Frozen features of one backbone, cached per key (visibility x sample set) as memmaps.

    Files: ``DIR/<key>.npy`` (M, 2, P, K, d_d) + ``DIR/<key>.index.npy`` (M,) sample keys; a cache
    entry is reused only when its samples equal the requested ones and the checkpoint's size /
    mtime match.
    """

    def __init__(self, root: Path, model: nn.Module, view: CacheView, ckpt_path: Path, settings: ProbeSettings,
                 progress: bool) -> None:
        self.root, self.model, self.view, self.settings, self.progress = root, model, view, settings, progress
        st = ckpt_path.stat()
        self.stamp = np.array([st.st_size, st.st_mtime_ns], dtype=np.int64)
        root.mkdir(parents=True, exist_ok=True)

    def get(self, key: str, samples: SampleSet) -> np.ndarray:
        """Features of ``samples`` (computed on first use)."""
        f, fi, fs = self.root / f"{key}.npy", self.root / f"{key}.index.npy", self.root / f"{key}.stamp.npy"
        ident = samples.key
        if f.exists() and fi.exists() and fs.exists():
            if np.array_equal(np.load(fi), ident) and np.array_equal(np.load(fs), self.stamp):
                return np.load(f, mmap_mode="r")
        cfg = self.model.cfg
        shape = (len(samples), 2, cfg.num_patches, self.model.num_regions, cfg.d_d)
        tmp = f.with_name(f.name + ".tmp.npy")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(self.settings.feature_dtype), shape=shape)
        dtype = torch.bfloat16 if self.settings.compute_dtype == "bfloat16" else torch.float32
        encode_sample_features(self.model, self.view.left, self.view.right, samples.window, samples.target,
                               samples.mask, out, batch_size=self.settings.feature_batch, dtype=dtype,
                               progress=self.progress, desc=f"features {self.root.name}/{key}")
        out.flush()
        del out
        os.replace(tmp, f)
        np.save(fi, ident)
        np.save(fs, self.stamp)
        return np.load(f, mmap_mode="r")


def feature_source(feats: np.ndarray, rows_map: np.ndarray | None = None):
    """Source for :func:`fit_module`: rows -> (r_lr, r_rl) float32 tensors from cached features."""

    def src(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        r = rows if rows_map is None else rows_map[rows]
        x = torch.from_numpy(np.asarray(feats[r], dtype=np.float32))
        return x[:, 0], x[:, 1]

    return src


def taxel_time_mask(mask: np.ndarray, layout: HandLayout, window: int) -> np.ndarray:
    """(M, P, K) hidden tokens -> (M, T, C) hidden taxel-frames (patch p = frames [p T/P, (p+1) T/P))."""
    P = mask.shape[1]
    frame_patch = np.arange(window) * P // window
    return mask[:, frame_patch][:, :, layout.region_of_taxel]


def raw_source(view: CacheView, samples: SampleSet | np.ndarray, mean: np.ndarray, std: np.ndarray,
               preload: bool = False, layout: HandLayout | None = None):
    """Source: rows -> normalized raw (left_n, right_n) of the samples, hidden target taxels zeroed.

    ``samples`` may be a plain window index (full visibility). Zero is the training mean after
    normalization, i.e. a hidden taxel carries no information.
    """
    if not isinstance(samples, SampleSet):
        samples = SampleSet("full", np.asarray(samples, np.int64), np.full(len(samples), -1, np.int8), None)
    lay = layout or HandLayout.default()

    def load(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = samples.window[rows]
        xl = (gather_windows(view.left, idx) - mean) / std
        xr = (gather_windows(view.right, idx) - mean) / std
        if samples.mask is not None:
            hide = taxel_time_mask(samples.mask[rows], lay, view.window)
            tgt = samples.target[rows]
            xl[(tgt == 0)[:, None, None] & hide] = 0.0
            xr[(tgt == 1)[:, None, None] & hide] = 0.0
        return xl.astype(np.float32), xr.astype(np.float32)

    cached = load(np.arange(len(samples))) if preload else None

    def src(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        if cached is not None:
            return torch.from_numpy(cached[0][rows]), torch.from_numpy(cached[1][rows])
        a, b = load(rows)
        return torch.from_numpy(a), torch.from_numpy(b)

    return src


def eval_index(view: CacheView, split: str, cap: int) -> np.ndarray:
    """Windows of ``split``, evenly thinned to at most ``cap`` (0 = all)."""
    idx = view.split_indices(split)
    if cap and idx.size > cap:
        idx = idx[np.linspace(0, idx.size - 1, cap).round().astype(np.int64)]
    return idx


def _save_predictions(path: Path, samples: SampleSet, preds: Mapping[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, index=samples.window, target=samples.target, **preds)


def _raw_stats(view: CacheView, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    acc = np.zeros(view.num_taxels)
    acc2 = np.zeros(view.num_taxels)
    n = 0
    for chunk in np.array_split(index, max(1, index.size // 128)):
        for arr in (view.left, view.right):
            x = gather_windows(arr, chunk).reshape(-1, view.num_taxels).astype(np.float64)
            acc, acc2, n = acc + x.sum(0), acc2 + (x * x).sum(0), n + x.shape[0]
    mean = acc / n
    std = np.sqrt(np.maximum(acc2 / n - mean ** 2, 0))
    return mean.astype(np.float32), np.maximum(std, max(1e-6, 0.01 * float(np.median(std)))).astype(np.float32)


# ---------------------------------------------------------------------------------------- budgets
def budget_plan(view: CacheView, settings: ProbeSettings) -> dict[int, dict[float, dict[str, Any]]]:
    """Per draw and budget: the labelled sessions (budget order), their fit / validation parts, windows.

    Returns:
        draw -> budget -> {"sessions", "fit_sessions", "val_sessions", "fit_index", "val_index",
        "strata", "strata_covered"} (indices are ascending window indices).
    """
    from biview_touch_ros.data.budgets import carve_validation, num_strata, stratum_of

    strata_all = num_strata(view.sessions)
    by_id = {s["session_id"]: s for s in view.sessions}
    plan: dict[int, dict[float, dict[str, Any]]] = {}
    for d in range(settings.budget_draws):
        plan[d] = {}
        for b in settings.budgets:
            ordered = view.ordered_budget(b, settings.budget_seed, d)
            fit_s, val_s = carve_validation(ordered, settings.val_fraction)
            fit_idx, val_idx = view.session_index(fit_s), view.session_index(val_s)
            if fit_idx.size == 0:
                raise ProbeError(f"label budget {b:g} (draw {d}) selects no windows to fit on")
            plan[d][b] = {"sessions": sorted(ordered), "fit_sessions": sorted(fit_s), "val_sessions": sorted(val_s),
                          "fit_index": fit_idx, "val_index": val_idx, "strata": strata_all,
                          "strata_covered": len({stratum_of(by_id[s]) for s in ordered})}
    return plan


def random_init_checkpoint(reference: Path, out: Path, layout: HandLayout, seed: int) -> Path:
    """The random-init control: ``reference``'s architecture and input normalization, fresh weights.

    Written as a regular checkpoint (``provenance.variant = "random_init"``) so probing, evaluation
    and the interventions treat it like any backbone. A control already at ``out`` with the same
    weights, input statistics, layout and frame rate is kept as it is (not rewritten), so that a
    re-run shard, or a probe directory seeded with a copied control, reuses the features cached
    for it (the :class:`FeatureStore` stamp is the checkpoint's size and mtime).
    """
    from biview_touch_ros.model.biview import BiViewTouch

    ckpt = load_checkpoint(reference)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = BiViewTouch(ckpt.config, layout)
    model.set_input_stats(ckpt.model_state["input_mean"], ckpt.model_state["input_std"])
    if out.exists() and _same_control(out, model, layout, ckpt, seed):
        return out
    prov = {"variant": RANDOM_INIT, "kind": "random-init control (never trained)", "init_seed": int(seed),
            "reference_backbone": str(reference), "objective": ckpt.provenance.get("objective"),
            "train_config": {"steps": 0}}
    return save_checkpoint(out, model, layout, provenance=prov,
                           frame_rate_hz=ckpt.frame_rate_hz if ckpt.frame_rate_recorded else None)


def _same_control(path: Path, model: nn.Module, layout: HandLayout, reference: Any, seed: int) -> bool:
    """Whether the checkpoint at ``path`` is the random-init control that would be written now."""
    try:
        have = load_checkpoint(path)
    except CheckpointError:
        return False
    want = model.state_dict()
    rate = reference.frame_rate_hz if reference.frame_rate_recorded else None
    return (have.provenance.get("variant") == RANDOM_INIT and have.provenance.get("init_seed") == int(seed)
            and have.config == reference.config and have.layout.get("fingerprint") == layout.fingerprint()
            and (have.frame_rate_hz if have.frame_rate_recorded else None) == rate
            and have.model_state.keys() == want.keys()
            and all(torch.equal(have.model_state[k], want[k]) for k in want))


# ---------------------------------------------------------------------------------------- probe run
class _ProbeRun:
    """One :func:`run_probe` call: the budget plan, the labelled / eval samples and the record being written."""

    def __init__(self, view: CacheView, out: Path, settings: ProbeSettings, layout: HandLayout,
                 backbones: Mapping[str, Path], record_file: str, progress: bool, log) -> None:
        self.view, self.out, self.settings, self.layout = view, out, settings, layout
        self.record_file, self.progress, self.log = record_file, progress, log
        self.plan = budget_plan(view, settings)
        self.labelled = np.unique(np.concatenate([np.concatenate([p["fit_index"], p["val_index"]])
                                                  for per in self.plan.values() for p in per.values()]))
        evals = {s: eval_index(view, s, settings.max_eval_windows) for s in settings.eval_splits}
        for s in [s for s, i in evals.items() if i.size == 0]:
            log(f"probe: eval split {s!r} has no windows in this cache; skipped")
            evals.pop(s)
        self.cfg0 = _baseline_model_config(backbones)
        masks = VisibilityMasks(layout, len(view), self.cfg0.num_patches, settings.visibility_seed)
        self.lab_samples = {v: masks.samples(self.labelled, v) for v in settings.visibilities}
        self.eval_samples = {v: {s: masks.samples(i, v) for s, i in evals.items()} for v in settings.visibilities}
        self.lab_labels = {v: view.target_labels(smp.window, smp.target) for v, smp in self.lab_samples.items()}
        self.patch_len = view.window // self.cfg0.num_patches
        if "hidden_load" in settings.tasks:
            for v, smp in self.lab_samples.items():
                if v != "full":
                    self.lab_labels[v]["hidden_load"] = hidden_load_labels(view, smp, layout, self.patch_len)
        self.record = self._new_record(evals)
        self.chosen_lr: dict[tuple[str, str, float], float] = {}

    def _new_record(self, evals: Mapping[str, np.ndarray]) -> dict[str, Any]:
        settings, plan = self.settings, self.plan
        record: dict[str, Any] = {
            "cache": self.view.identity(), "settings": settings.to_record(), "methods": {}, "runs": [],
            "budgets": {str(d): {f"{b:g}": {k: v for k, v in p.items() if not k.endswith("_index")}
                                 | {"fit_windows": int(p["fit_index"].size), "val_windows": int(p["val_index"].size)}
                                 for b, p in per.items()} for d, per in plan.items()},
            "eval_splits": {s: int(i.size) for s, i in evals.items()},
            "provenance": provenance(),
        }
        if "hidden_load" in settings.tasks:  # what evaluate needs to recompute the labels (no cache change)
            record["targets"] = {"hidden_load": {
                "definition": "mean raw reading over the target hand's hidden taxel-time cells (data/hidden_load.py)",
                "units": "raw sensor reading", "num_patches": int(self.cfg0.num_patches),
                "patch_len": int(self.patch_len), "visibility_seed": int(settings.visibility_seed),
                "visibilities": [v for v in settings.visibilities if v != "full"]}}
        return record

    def write(self) -> None:
        write_json(self.out / self.record_file, self.record)

    def train_cells(self, m: Method, build, fit_source, eval_source, feats_desc: dict) -> None:
        """Every (visibility, draw, budget, seed) of method ``m``.

        ``fit_source(vis, rows)``: source of rows of the labelled samples; ``eval_source(vis, split)``:
        source of an eval split's samples; ``build(seed, tasks)``: a fresh readout / baseline.
        """
        settings = self.settings
        for vis in settings.visibilities:
            tasks = settings.tasks_at(vis)
            if not tasks:
                self.log(f"probe {m.name} {vis}: skipped, {list(settings.tasks)} are not defined under {vis}"
                         " visibility")
                continue
            smp, labs = self.lab_samples[vis], self.lab_labels[vis]
            desc = {**feats_desc, "tasks": list(tasks)}
            evs = {s: (smp_e, eval_source(vis, s)) for s, smp_e in self.eval_samples[vis].items()}
            for d, per in self.plan.items():
                for b, p in per.items():
                    fit_rows, val_rows = smp.rows_of(p["fit_index"]), smp.rows_of(p["val_index"])
                    train = (fit_source(vis, fit_rows), _subset_labels(labs, fit_rows))
                    val = (fit_source(vis, val_rows), _subset_labels(labs, val_rows)) if val_rows.size else None
                    for k, seed in enumerate(settings.head_seeds):
                        module, info = self._fit_cell(m, vis, b, k, seed, build, tasks, train, val)
                        val_eval = (smp.subset(val_rows), val[0]) if val is not None else None
                        rec = _finish_run(self.out, m, vis, d, b, seed, module, info, desc, evs, val_eval)
                        rec.update(fit_sessions=len(p["fit_sessions"]), val_sessions=len(p["val_sessions"]),
                                   val_windows=int(val_rows.size))
                        self.record["runs"].append(rec)
                        self.log(f"probe {m.name} {vis} d{d} {budget_tag(b)} s{seed}: {info['rows']} samples, "
                                 f"lr {info['lr']:g}, {info['steps']} steps (best {info['best_step']},"
                                 f" {info['stopped']}), val {_fmt_loss(info['best_val_loss'])}"
                                 f" ({info['seconds']:.1f} s)")
                self.write()

    def _fit_cell(self, m: Method, vis: str, b: float, k: int, seed: int, build, tasks: tuple[str, ...],
                  train: tuple, val: tuple | None) -> tuple[nn.Module, dict[str, Any]]:
        """One head: the lr is chosen on validation by the first head seed of a (method, visibility, budget)."""
        settings = self.settings
        cell = (m.name, vis, b)
        if cell not in self.chosen_lr and k == 0:
            module, info = fit_with_lr_choice(lambda s=seed, t=tasks: build(s, t), *train, tasks,
                                              settings.fit, settings.lr_grid, seed, val)
            self.chosen_lr[cell] = info["lr"]
        else:
            lr = self.chosen_lr.get(cell, settings.lr_grid[0])
            module = build(seed, tasks)
            info = fit_module(module, *train, tasks, settings.fit.with_lr(lr), seed, val=val)
            info["lr"] = lr
        return module, info

    def probe_backbone(self, name: str, ckpt_path: Path) -> None:
        """Cache the frozen features of one backbone and train its readouts."""
        settings, tasks = self.settings, self.settings.tasks
        try:
            ckpt = load_checkpoint(ckpt_path)
        except CheckpointError as exc:
            raise ProbeError(f"--backbone {name}: {exc}") from exc
        model = build_model(ckpt, self.layout).eval()
        for p_ in model.parameters():
            p_.requires_grad_(False)
        cfg = ckpt.config
        if cfg.num_patches != self.cfg0.num_patches:
            raise ProbeError(f"--backbone {name}: {cfg.num_patches} patches per window, the first backbone has"
                             f" {self.cfg0.num_patches}; probe backbones of one patch layout together")
        store = FeatureStore(self.out / "features" / name, model, self.view, Path(ckpt_path), settings, self.progress)
        t0 = time.perf_counter()
        feats = {v: store.get(f"labelled_{v}", self.lab_samples[v]) for v in settings.visibilities}
        efeats = {v: {s: store.get(f"{s}_{v}", smp) for s, smp in self.eval_samples[v].items()}
                  for v in settings.visibilities}
        feat_seconds = time.perf_counter() - t0

        def fit_source(vis, rows, feats=feats):
            return feature_source(feats[vis], rows)

        def eval_source(vis, split, efeats=efeats):
            return feature_source(efeats[vis][split])

        for readout in settings.readouts_for(cfg.decoder):
            multi = len(settings.readouts_for(cfg.decoder)) > 1
            m = Method(f"{name}/{readout}" if multi else name, "frozen", name, readout)
            self.record["methods"][m.name] = {
                "kind": "frozen", "backbone": str(ckpt_path), "decoder": cfg.decoder, "readout": readout,
                "variant": ckpt.provenance.get("variant"), "model_config": cfg.name,
                "control": name == RANDOM_INIT,
                "backbone_parameters": int(sum(p_.numel() for p_ in model.parameters())),
                "feature_seconds": round(feat_seconds, 2),
                "readout_parameters": make_readout(readout, cfg, cfg.num_patches, model.num_regions, tasks,
                                                   0).param_counts(),
            }

            def build(seed, tasks, readout=readout, cfg=cfg, model=model):
                return make_readout(readout, cfg, cfg.num_patches, model.num_regions, tasks, seed)

            self.train_cells(m, build, fit_source, eval_source, {"readout": readout, "tasks": list(tasks),
                                                                 "model_config": cfg.to_dict()})

    def probe_baseline(self, bname: str) -> None:
        """Train supervised baseline ``bname`` end to end from normalized raw windows."""
        settings, view, cfg0, tasks = self.settings, self.view, self.cfg0, self.settings.tasks
        block = settings.baseline_settings(bname)  # ProbeError when the settings offer no such baseline
        m = Method(bname, "supervised", None, bname)
        proto = build_baseline(bname, cfg0, view.num_taxels, block, tasks, 0)
        self.record["methods"][m.name] = {"kind": "supervised", "baseline": bname, "settings": block,
                                          "parameters": int(sum(p_.numel() for p_ in proto.parameters())),
                                          "param_counts": proto.param_counts()}
        mean, std = _raw_stats(view, self.labelled)  # statistics of the labelled windows only

        def raw_fit(vis, rows, mean=mean, std=std):
            return raw_source(view, self.lab_samples[vis].subset(rows), mean, std, preload=True, layout=self.layout)

        def raw_eval(vis, split, mean=mean, std=std):
            return raw_source(view, self.eval_samples[vis][split], mean, std, layout=self.layout)

        def build(seed, tasks, bname=bname, block=block):
            return build_baseline(bname, cfg0, view.num_taxels, block, tasks, seed)

        self.train_cells(m, build, raw_fit, raw_eval, {"baseline": bname, "settings": block,
                                                       "tasks": list(tasks), "input_mean": mean.tolist(),
                                                       "input_std": std.tolist(), "model_config": cfg0.to_dict()})


def run_probe(cache: str | Path, out: str | Path, backbones: Mapping[str, Path], baselines: Sequence[str],
              settings: ProbeSettings, layout: HandLayout | None = None, progress: bool = True,
              log=print, part: str | None = None, random_init: bool = True,
              random_init_from: Path | None = None) -> dict[str, Any]:
    """Train and score every (method, visibility, draw, budget, seed); returns the ``probe.json`` record.

    ``part``: write ``probe.part-<part>.json`` instead of ``probe.json`` (one shard of methods, run
    in its own process on the same OUT; :func:`merge_parts` joins the shards). ``random_init=False``
    leaves the random-init control to another shard. ``random_init_from``: build the control from
    this checkpoint's architecture and input statistics instead of the first backbone's (so a
    controls shard can run before the backbones it controls for are trained; :func:`merge_parts`
    checks that the statistics agree).
    """
    record_file = PROBE_FILE if part is None else part_file(part)
    layout = layout or HandLayout.default()
    view = open_cache(cache, layout)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    backbones = dict(backbones)
    if settings.random_init_seed is not None and (backbones or random_init_from is not None) and random_init:
        ref = random_init_from if random_init_from is not None else next(iter(backbones.values()))
        backbones[RANDOM_INIT] = random_init_checkpoint(Path(ref), out / "controls" / f"{RANDOM_INIT}.pt", layout,
                                                        settings.random_init_seed)
    run = _ProbeRun(view, out, settings, layout, backbones, record_file, progress, log)
    for name, ckpt_path in backbones.items():
        run.probe_backbone(name, ckpt_path)
    for bname in baselines:
        run.probe_baseline(bname)
    run.write()
    return run.record


def part_file(part: str) -> str:
    """Record file name of probe shard ``part``."""
    if not part or not all(c.isalnum() or c in "_-" for c in part):
        raise ProbeError(f"--part {part!r}: use letters, digits, '_' and '-' only")
    return f"probe.part-{part}.json"


def merge_parts(out: str | Path, log=print) -> dict[str, Any]:
    """Join the ``probe.part-*.json`` shards of ``out`` into ``probe.json``.

    The shards must share the cache, the settings and the budget draws (they were run with one
    settings file on one cache); a method trained by two shards is an error.
    """
    out = Path(out)
    parts = sorted(out.glob("probe.part-*.json"))
    if not parts:
        raise ProbeError(f"{out}: no probe.part-*.json shards to merge")
    recs = [(p, json.loads(p.read_text())) for p in parts]
    first_path, merged = recs[0]
    merged = {**merged, "methods": dict(merged["methods"]), "runs": list(merged["runs"]),
              "parts": [p.name for p, _ in recs]}
    for p, r in recs[1:]:
        for key in ("cache", "settings", "budgets", "eval_splits"):
            if r[key] != merged[key]:
                raise ProbeError(f"{p.name} and {first_path.name} differ in {key!r}: shards of one probe run must"
                                 " use the same cache and settings")
        clash = sorted(set(r["methods"]) & set(merged["methods"]))
        if clash:
            raise ProbeError(f"{p.name}: method(s) {clash} were also trained by another shard")
        merged["methods"].update(r["methods"])
        merged["runs"] += r["runs"]
    _check_control_stats(merged["methods"])
    write_json(out / PROBE_FILE, merged)
    log(f"probe: merged {len(parts)} shards ({len(merged['methods'])} methods, {len(merged['runs'])} runs) into"
        f" {out / PROBE_FILE}")
    return merged


def _check_control_stats(methods: Mapping[str, Any]) -> None:
    """The random-init control must share the input statistics of every frozen backbone of its config.

    (A controls shard may have built it from another checkpoint: ``--random-init-from``.)
    """
    control = [m for m in methods.values() if m.get("kind") == "frozen" and m.get("control")]
    if not control:
        return
    ref = load_checkpoint(control[0]["backbone"])
    for name, m in methods.items():
        if m.get("kind") != "frozen" or m.get("control") or m.get("model_config") != ref.config.name:
            continue
        other = load_checkpoint(m["backbone"])
        for key in ("input_mean", "input_std"):
            if not torch.allclose(ref.model_state[key], other.model_state[key], rtol=STATS_RTOL, atol=0.0):
                raise ProbeError(f"the random-init control ({control[0]['backbone']}) has another {key} than"
                                 f" backbone {name!r} ({m['backbone']}): build the control from a checkpoint"
                                 " trained on the same cache split, seed and stats_windows")


def _fmt_loss(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _baseline_model_config(backbones: Mapping[str, Path]):
    """Model config whose window / patches / heads budget the raw baselines match (first backbone's)."""
    from biview_touch_ros.model.config import ModelConfig

    for path in backbones.values():
        return load_checkpoint(path).config
    return ModelConfig.load("small")


def run_tag(visibility: str, draw: int, budget: float, seed: int) -> str:
    """File tag of one trained readout: ``<vis>_d<draw>_b<pct>_s<seed>``."""
    return f"{visibility}_d{draw}_{budget_tag(budget)}_s{seed}"


def _finish_run(out: Path, m: Method, visibility: str, draw: int, budget: float, seed: int, module: nn.Module,
                info: dict, extra: dict, evals: Mapping[str, tuple[SampleSet, Any]],
                val_eval: tuple[SampleSet, Any] | None = None) -> dict[str, Any]:
    tag = run_tag(visibility, draw, budget, seed)
    head_file = out / "heads" / m.slug / f"{tag}.pt"
    head_file.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"method": m.name, "kind": m.kind, "budget": budget, "seed": seed, "draw": draw,
                "visibility": visibility, **extra,
                "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()}}, head_file)
    preds = {}
    for split, (smp, src) in evals.items():
        p = out / "predictions" / m.slug / f"{tag}_{split}.npz"
        _save_predictions(p, smp, predict_module(module, src, len(smp)))
        preds[split] = str(p.relative_to(out))
    val_rel = None
    if val_eval is not None:  # validation-session predictions: what calibration is fitted on (never test)
        p = out / "predictions" / m.slug / f"{tag}_val.npz"
        _save_predictions(p, val_eval[0], predict_module(module, val_eval[1], len(val_eval[0])))
        val_rel = str(p.relative_to(out))
    return {"method": m.name, "val_predictions": val_rel, "kind": m.kind, "visibility": visibility, "draw": draw,
            "budget": budget, "seed": seed, "heads": str(head_file.relative_to(out)), "predictions": preds,
            "train_windows": info["rows"], "train_seconds": round(info["seconds"], 2),
            "steps": info["steps"], "best_step": info["best_step"], "stopped": info["stopped"],
            "best_val_loss": info["best_val_loss"], "lr": info["lr"], "lr_candidates": info.get("lr_candidates"),
            "final_loss": info["final_loss"], "final_terms": info["final_terms"]}


# ---------------------------------------------------------------------------------------- heads I/O
def load_head(probe_dir: str | Path, run: Mapping[str, Any], num_patches: int, num_regions: int,
              num_taxels: int) -> nn.Module:
    """Rebuild a trained readout / baseline from its ``heads/...pt`` file (``weights_only=True``)."""
    from biview_touch_ros.model.config import ModelConfig

    blob = torch.load(Path(probe_dir) / run["heads"], map_location="cpu", weights_only=True)
    cfg = ModelConfig.from_dict(blob["model_config"])
    if blob["kind"] == "frozen":
        module = make_readout(blob["readout"], cfg, num_patches, num_regions, blob["tasks"], None)
    else:
        module = build_baseline(blob["baseline"], cfg, num_taxels, blob["settings"], blob["tasks"], None)
    module.load_state_dict(blob["state_dict"], strict=True)
    return module.eval()


def export_checkpoint(path: str | Path, backbone: Path, probe_dir: Path, view: CacheView, settings: ProbeSettings,
                      layout: HandLayout, record: Mapping[str, Any], name: str | None = None, log=print) -> Path:
    """Backbone + bilateral ReadoutHeads (all five tasks) of the export budget / seed -> Predictor checkpoint.

    The heads are the probe's full-visibility, draw-0 heads of backbone ``name`` at the export budget
    and seed when the run trained exactly those (bilateral readout, all five tasks); otherwise they
    are trained now with the same protocol (early stopping and lr choice on the budget's validation
    sessions). Then one temperature per classification head is fitted on the validation sessions
    (``train/calibration.py``) and stored in the heads, so the node publishes calibrated
    probabilities; the before / after NLL and ECE on those sessions go into the provenance.
    """
    from biview_touch_ros.data.budgets import carve_validation
    from biview_touch_ros.train.calibration import calibrate

    ckpt = load_checkpoint(backbone)
    model = build_model(ckpt, layout).eval()
    if model.cfg.decoder == "within":
        raise ProbeError("--export needs a cross-hand backbone (cross or dense decoder), not the within-hand baseline")
    ordered = view.ordered_budget(settings.export_budget, settings.budget_seed, 0)
    fit_s, val_s = carve_validation(ordered, settings.val_fraction)
    fit_idx, val_idx = view.session_index(fit_s), view.session_index(val_s)
    masks = VisibilityMasks(layout, len(view), ckpt.config.num_patches, settings.visibility_seed)
    store = FeatureStore(probe_dir / "features" / (name or "export"), model, view, Path(backbone), settings,
                         progress=False)
    tag = budget_tag(settings.export_budget)
    val_smp = masks.samples(val_idx, "full")
    val = ((feature_source(store.get(f"export_val_{tag}", val_smp)), view.labels(val_idx))
           if val_idx.size else None)
    heads, rows = _export_heads(ckpt.config, model, probe_dir, view, settings, record, name, store, masks, fit_idx,
                                val, log)
    calib: dict[str, Any] = {"fitted_on": "none: the export budget has no validation sessions"}
    if val is not None:
        calib = {"fitted_on": f"{len(val_s)} validation sessions of the {tag} budget ({val_idx.size} windows)",
                 "tasks": calibrate(heads, val[0], val[1], int(val_idx.size))}
        log("export calibration: " + ", ".join(f"{t} T={c['temperature']:.2f} ECE {c['ece_before']:.3f}->"
                                               f"{c['ece_after']:.3f}" for t, c in calib["tasks"].items()))
    prov = dict(ckpt.provenance)
    prov.update(kind="backbone + readout heads", backbone=str(backbone), heads_budget=settings.export_budget,
                heads_seed=settings.export_seed, heads_windows=rows, heads_spec=heads.spec(),
                heads_sessions=sorted(fit_s), heads_val_sessions=sorted(val_s), calibration=calib,
                probe=provenance(cache=view.identity()))
    return _save_export(path, ckpt, model, heads, view, layout, prov)


def _export_heads(cfg: Any, model: nn.Module, probe_dir: Path, view: CacheView, settings: ProbeSettings,
                  record: Mapping[str, Any], name: str | None, store: FeatureStore, masks: VisibilityMasks,
                  fit_idx: np.ndarray, val: tuple | None, log) -> tuple[nn.Module, int]:
    """(heads, training windows) of the export: the probe's own when it trained exactly them, else trained now."""
    from biview_touch_ros.model.heads import ReadoutHeads

    def fresh(seed: int = settings.export_seed) -> ReadoutHeads:
        return ReadoutHeads(cfg, cfg.num_patches, model.num_regions, tasks=ALL_TASKS, seed=seed)

    tag = budget_tag(settings.export_budget)
    methods = {name, f"{name}/bilateral"} if name else set()
    done = [r for r in record.get("runs", []) if r["method"] in methods and r.get("visibility", "full") == "full"
            and r.get("draw", 0) == 0 and abs(r["budget"] - settings.export_budget) < 1e-9
            and r["seed"] == settings.export_seed]
    blob = torch.load(probe_dir / done[0]["heads"], map_location="cpu", weights_only=True) if done else None
    heads = fresh()
    if blob is not None and blob.get("readout") == "bilateral" and tuple(blob.get("tasks", ())) == ALL_TASKS:
        heads.load_state_dict(blob["state_dict"], strict=True)
        rows, how = int(done[0]["train_windows"]), f"reused {done[0]['heads']} (lr {done[0].get('lr')})"
    else:
        src = feature_source(store.get(f"export_fit_{tag}", masks.samples(fit_idx, "full")))
        heads, info = fit_with_lr_choice(fresh, src, view.labels(fit_idx), ALL_TASKS, settings.fit, settings.lr_grid,
                                         settings.export_seed, val)
        rows = info["rows"]
        how = (f"trained in {info['seconds']:.1f} s, lr {info['lr']:g}, {info['steps']} steps"
               f" (best {info['best_step']}), val loss {_fmt_loss(info['best_val_loss'])}")
    log(f"export heads: {rows} windows ({tag}, seed {settings.export_seed}): {how}")
    return heads, rows


def _save_export(path: str | Path, ckpt: Any, model: nn.Module, heads: nn.Module, view: CacheView,
                 layout: HandLayout, prov: dict[str, Any]) -> Path:
    """Write the export with the reference window every inference runtime is checked against."""
    from biview_touch_ros.serving.frozen import FrozenBiView
    from biview_touch_ros.serving.reference import compute_reference, default_window_index

    frozen = FrozenBiView(model, heads)
    ref_index = default_window_index(view.cache, frozen)
    reference = compute_reference(frozen, view.left[ref_index], view.right[ref_index],
                                  f"window {ref_index} of cache {view.path}")
    return save_checkpoint(path, model, layout, heads=heads, provenance=prov,
                           frame_rate_hz=ckpt.frame_rate_hz if ckpt.frame_rate_recorded else None,
                           reference=reference)
