"""``biview-touch probe``: frozen-backbone readouts and raw baselines on identical label subsets.

For every method, every label budget (session-level, nested 5/10/25 % of the train sessions by
default) and every head seed, a readout is trained on exactly the same windows and scored on the
evaluation splits:

* frozen methods: one per ``--backbone NAME=CHECKPOINT`` and readout protocol (``config/probe.yaml``
  ``readouts`` per decoder kind; the within-hand baseline gets ``per_hand`` and ``bilateral``).
  The backbone's features R are computed once per split and cached as a memmap under
  ``OUT/features/NAME/`` (reused while the checkpoint file is unchanged);
* supervised baselines (``raw_mlp``, ``dual_cnn``) trained end to end from normalized raw windows.

Outputs under ``OUT``: ``probe.json`` (settings, methods, budget sessions, one record per trained
readout), ``heads/<method>/b<pct>_s<seed>.pt`` (weights, ``weights_only``-loadable) and
``predictions/<method>/b<pct>_s<seed>_<split>.npz`` (probabilities / newtons per window + window
index). ``--export FILE`` writes a Predictor-ready checkpoint: a backbone plus its bilateral heads.
Metrics are computed by ``biview-touch evaluate``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from biview_touch_ros.layout import HandLayout
from biview_touch_ros.model.checkpoint import CheckpointError, build_model, load_checkpoint, save_checkpoint
from biview_touch_ros.model.heads import ALL_TASKS
from biview_touch_ros.train.baselines import BASELINES, build_baseline
from biview_touch_ros.train.batches import gather_windows
from biview_touch_ros.train.cachedata import CacheView, open_cache
from biview_touch_ros.train.config import (
    SettingsError,
    as_choice,
    as_float,
    as_int,
    check_keys,
    read_yaml,
)
from biview_touch_ros.train.features import encode_split_features
from biview_touch_ros.train.fit import FitSettings, fit_module, predict_module
from biview_touch_ros.train.readouts import READOUTS, make_readout
from biview_touch_ros.train.runlog import provenance, write_json

PROBE_FILE = "probe.json"
_KEYS = ("budgets", "budget_seed", "head_seeds", "tasks", "eval_splits", "max_eval_windows", "steps", "batch_size",
         "lr", "weight_decay", "class_weighting", "class_weight_cap", "loss_weights", "feature_dtype",
         "feature_batch", "compute_dtype", "readouts", "baselines", "export")


class ProbeError(RuntimeError):
    """Probing cannot run (bad backbone argument, empty subset, ...)."""


# ---------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ProbeSettings:
    """``config/probe.yaml`` (see the file for each key)."""

    budgets: tuple[float, ...]
    budget_seed: int | None
    head_seeds: tuple[int, ...]
    tasks: tuple[str, ...]
    eval_splits: tuple[str, ...]
    max_eval_windows: int
    fit: FitSettings
    feature_dtype: str
    feature_batch: int
    compute_dtype: str
    readouts: dict[str, tuple[str, ...]]
    baselines: dict[str, dict]
    export_budget: float
    export_seed: int
    source: str = "<dict>"

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> ProbeSettings:
        """Load ``path`` or the shipped ``config/probe.yaml``."""
        doc, source = read_yaml(path or "probe", "{name}.yaml")
        return cls.from_dict(doc, source)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "probe settings") -> ProbeSettings:
        """Validate every key; raises :class:`SettingsError`."""
        check_keys(doc, _KEYS, source)
        budgets = doc["budgets"]
        if (not isinstance(budgets, list) or not budgets
                or not all(isinstance(b, (int, float)) and not isinstance(b, bool) and 0 < b <= 1 for b in budgets)):
            raise SettingsError(f"{source}: 'budgets' must be a non-empty list of fractions in (0, 1], got {budgets!r}")
        seeds = doc["head_seeds"]
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
            raise SettingsError(f"{source}: 'head_seeds' must be a non-empty list of integers >= 0, got {seeds!r}")
        tasks = doc["tasks"]
        if not isinstance(tasks, list) or not tasks or any(t not in ALL_TASKS for t in tasks):
            raise SettingsError(f"{source}: 'tasks' must be a non-empty subset of {list(ALL_TASKS)}, got {tasks!r}")
        splits = doc["eval_splits"]
        if not isinstance(splits, list) or not splits or not all(isinstance(s, str) for s in splits):
            raise SettingsError(f"{source}: 'eval_splits' must be a non-empty list of split names, got {splits!r}")
        lw = doc["loss_weights"]
        if not isinstance(lw, dict) or set(lw) - set(ALL_TASKS):
            raise SettingsError(f"{source}: 'loss_weights' must map task names {list(ALL_TASKS)} to numbers,"
                                f" got {lw!r}")
        for t in lw:
            as_float(lw, t, f"{source}: loss_weights")
        ro = doc["readouts"]
        if not isinstance(ro, dict) or set(ro) != {"cross", "dense", "within"}:
            raise SettingsError(f"{source}: 'readouts' must map each decoder kind cross/dense/within to a list")
        for kind, lst in ro.items():
            if not isinstance(lst, list) or not lst or any(r not in READOUTS for r in lst):
                raise SettingsError(f"{source}: readouts.{kind} must be a non-empty list of {list(READOUTS)}, "
                                    f"got {lst!r}")
        bl = doc["baselines"]
        if not isinstance(bl, dict) or set(bl) - set(BASELINES):
            raise SettingsError(f"{source}: 'baselines' keys must be among {list(BASELINES)}, got {list(bl or {})}")
        if "raw_mlp" in bl:
            check_keys(bl["raw_mlp"], ("token_dim",), f"{source}: baselines.raw_mlp")
            as_int(bl["raw_mlp"], "token_dim", f"{source}: baselines.raw_mlp", 1)
        if "dual_cnn" in bl:
            check_keys(bl["dual_cnn"], ("channels", "kernel", "fusion_hidden"), f"{source}: baselines.dual_cnn")
        ex = doc["export"]
        if not isinstance(ex, dict):
            raise SettingsError(f"{source}: 'export' must be a mapping with budget and seed")
        check_keys(ex, ("budget", "seed"), f"{source}: export")
        bseed = doc["budget_seed"]
        if bseed is not None and (isinstance(bseed, bool) or not isinstance(bseed, int) or bseed < 0):
            raise SettingsError(f"{source}: 'budget_seed' must be null or an integer >= 0, got {bseed!r}")
        fit = FitSettings(
            steps=as_int(doc, "steps", source, 1), batch_size=as_int(doc, "batch_size", source, 1),
            lr=as_float(doc, "lr", source, 0.0, 1.0, low_open=True),
            weight_decay=as_float(doc, "weight_decay", source, 0.0, 10.0),
            class_weighting=as_choice(doc, "class_weighting", source, ("balanced", "none")),
            class_weight_cap=as_float(doc, "class_weight_cap", source, 1.0),
            loss_weights={t: float(lw.get(t, 1.0)) for t in ALL_TASKS},
        )
        return cls(
            budgets=tuple(sorted(float(b) for b in budgets)), budget_seed=bseed,
            head_seeds=tuple(int(s) for s in seeds), tasks=tuple(tasks), eval_splits=tuple(splits),
            max_eval_windows=as_int(doc, "max_eval_windows", source, 0), fit=fit,
            feature_dtype=as_choice(doc, "feature_dtype", source, ("float16", "float32")),
            feature_batch=as_int(doc, "feature_batch", source, 1),
            compute_dtype=as_choice(doc, "compute_dtype", source, ("float32", "bfloat16")),
            readouts={k: tuple(v) for k, v in ro.items()}, baselines={k: dict(v) for k, v in bl.items()},
            export_budget=as_float(ex, "budget", f"{source}: export", 0.0, 1.0, low_open=True),
            export_seed=as_int(ex, "seed", f"{source}: export", 0), source=source,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON record of the settings (stored in ``probe.json``)."""
        return {
            "budgets": list(self.budgets), "budget_seed": self.budget_seed, "head_seeds": list(self.head_seeds),
            "tasks": list(self.tasks), "eval_splits": list(self.eval_splits),
            "max_eval_windows": self.max_eval_windows, "fit": dict(self.fit.__dict__),
            "feature_dtype": self.feature_dtype, "compute_dtype": self.compute_dtype,
            "readouts": {k: list(v) for k, v in self.readouts.items()}, "baselines": self.baselines,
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


# ---------------------------------------------------------------------------------------- features
class FeatureStore:
    """Frozen features of one backbone, cached per key (split / training subset) as memmaps.

    Files: ``DIR/<key>.npy`` (M, 2, P, K, d_d) + ``DIR/<key>.index.npy`` (M,); a cache entry is
    reused only when its index equals the requested one and the checkpoint's size / mtime match.
    """

    def __init__(self, root: Path, model: nn.Module, view: CacheView, ckpt_path: Path, settings: ProbeSettings,
                 progress: bool) -> None:
        self.root, self.model, self.view, self.settings, self.progress = root, model, view, settings, progress
        st = ckpt_path.stat()
        self.stamp = np.array([st.st_size, st.st_mtime_ns], dtype=np.int64)
        root.mkdir(parents=True, exist_ok=True)

    def get(self, key: str, index: np.ndarray) -> np.ndarray:
        """Features of windows ``index`` (computed on first use)."""
        f, fi, fs = self.root / f"{key}.npy", self.root / f"{key}.index.npy", self.root / f"{key}.stamp.npy"
        if f.exists() and fi.exists() and fs.exists():
            if np.array_equal(np.load(fi), index) and np.array_equal(np.load(fs), self.stamp):
                return np.load(f, mmap_mode="r")
        cfg = self.model.cfg
        shape = (len(index), 2, cfg.num_patches, self.model.num_regions, cfg.d_d)
        tmp = f.with_name(f.name + ".tmp.npy")
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(self.settings.feature_dtype), shape=shape)
        dtype = torch.bfloat16 if self.settings.compute_dtype == "bfloat16" else torch.float32
        encode_split_features(self.model, self.view.left, self.view.right, index, out,
                              batch_size=self.settings.feature_batch, dtype=dtype, progress=self.progress,
                              desc=f"features {self.root.name}/{key}")
        out.flush()
        del out
        os.replace(tmp, f)
        np.save(fi, index)
        np.save(fs, self.stamp)
        return np.load(f, mmap_mode="r")


def feature_source(feats: np.ndarray, rows_map: np.ndarray | None = None):
    """Source for :func:`fit_module`: rows -> (r_lr, r_rl) float32 tensors from cached features."""

    def src(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        r = rows if rows_map is None else rows_map[rows]
        x = torch.from_numpy(np.asarray(feats[r], dtype=np.float32))
        return x[:, 0], x[:, 1]

    return src


def raw_source(view: CacheView, index: np.ndarray, mean: np.ndarray, std: np.ndarray,
               preload: bool = False):
    """Source: rows -> normalized raw (left_n, right_n) of windows ``index[rows]``."""
    cached = None
    if preload:
        cached = ((gather_windows(view.left, index) - mean) / std, (gather_windows(view.right, index) - mean) / std)

    def src(rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        if cached is not None:
            return torch.from_numpy(cached[0][rows]), torch.from_numpy(cached[1][rows])
        idx = index[rows]
        return (torch.from_numpy((gather_windows(view.left, idx) - mean) / std),
                torch.from_numpy((gather_windows(view.right, idx) - mean) / std))

    return src


def eval_index(view: CacheView, split: str, cap: int) -> np.ndarray:
    """Windows of ``split``, evenly thinned to at most ``cap`` (0 = all)."""
    idx = view.split_indices(split)
    if cap and idx.size > cap:
        idx = idx[np.linspace(0, idx.size - 1, cap).round().astype(np.int64)]
    return idx


def _save_predictions(path: Path, index: np.ndarray, preds: Mapping[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, index=index, **preds)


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


# ---------------------------------------------------------------------------------------- probe run
def run_probe(cache: str | Path, out: str | Path, backbones: Mapping[str, Path], baselines: Sequence[str],
              settings: ProbeSettings, layout: HandLayout | None = None, progress: bool = True,
              log=print) -> dict[str, Any]:
    """Train and score every (method, budget, seed); returns the ``probe.json`` record."""
    layout = layout or HandLayout.default()
    view = open_cache(cache, layout)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bseed = settings.budget_seed
    budget_index = {b: view.budget_indices(b, bseed) for b in settings.budgets}
    for b, idx in budget_index.items():
        if idx.size == 0:
            raise ProbeError(f"label budget {b:g} selects no windows in {cache}")
    largest = budget_index[max(settings.budgets)]
    evals = {s: eval_index(view, s, settings.max_eval_windows) for s in settings.eval_splits}
    missing = [s for s, i in evals.items() if i.size == 0]
    for s in missing:
        log(f"probe: eval split {s!r} has no windows in this cache; skipped")
        evals.pop(s)
    record: dict[str, Any] = {
        "cache": view.identity(), "settings": settings.to_dict(), "methods": {}, "runs": [],
        "budgets": {str(b): {"sessions": view.budget_sessions(b, bseed), "windows": int(budget_index[b].size)}
                    for b in settings.budgets},
        "eval_splits": {s: int(i.size) for s, i in evals.items()},
        "provenance": provenance(),
    }
    tasks = settings.tasks
    for name, ckpt_path in backbones.items():
        try:
            ckpt = load_checkpoint(ckpt_path)
        except CheckpointError as exc:
            raise ProbeError(f"--backbone {name}: {exc}") from exc
        model = build_model(ckpt, layout).eval()
        for p in model.parameters():
            p.requires_grad_(False)
        cfg = ckpt.config
        store = FeatureStore(out / "features" / name, model, view, Path(ckpt_path), settings, progress)
        t0 = time.perf_counter()
        train_feats = store.get("train_budget", largest)
        eval_feats = {s: store.get(s, idx) for s, idx in evals.items()}
        feat_seconds = time.perf_counter() - t0
        for readout in settings.readouts[cfg.decoder]:
            multi = len(settings.readouts[cfg.decoder]) > 1
            m = Method(f"{name}/{readout}" if multi else name, "frozen", name, readout)
            record["methods"][m.name] = {
                "kind": "frozen", "backbone": str(ckpt_path), "decoder": cfg.decoder, "readout": readout,
                "variant": ckpt.provenance.get("variant"), "model_config": cfg.name,
                "backbone_parameters": int(sum(p.numel() for p in model.parameters())),
                "feature_seconds": round(feat_seconds, 2),
                "readout_parameters": make_readout(readout, cfg, cfg.num_patches, model.num_regions, tasks,
                                                   0).param_counts(),
            }
            for b in settings.budgets:
                rows = np.searchsorted(largest, budget_index[b])
                labels = view.labels(budget_index[b])
                for seed in settings.head_seeds:
                    head = make_readout(readout, cfg, cfg.num_patches, model.num_regions, tasks, seed)
                    info = fit_module(head, feature_source(train_feats, rows), labels, tasks, settings.fit, seed)
                    rec = _finish_run(out, m, b, seed, head, info, {"readout": readout, "tasks": list(tasks),
                                                                    "model_config": cfg.to_dict()},
                                      {s: (evals[s], feature_source(f)) for s, f in eval_feats.items()})
                    record["runs"].append(rec)
                    log(f"probe {m.name} {budget_tag(b)} seed {seed}: {info['rows']} windows, "
                        f"loss {info['final_loss']:.3f} ({info['seconds']:.1f} s)")
        write_json(out / PROBE_FILE, record)
    for bname in baselines:
        if bname not in settings.baselines:
            raise ProbeError(f"baseline {bname!r} has no settings block in {settings.source}")
        cfg = _baseline_model_config(backbones)
        m = Method(bname, "supervised", None, bname)
        proto = build_baseline(bname, cfg, view.num_taxels, settings.baselines[bname], tasks, 0)
        record["methods"][m.name] = {"kind": "supervised", "baseline": bname, "settings": settings.baselines[bname],
                                     "parameters": int(sum(p.numel() for p in proto.parameters())),
                                     "param_counts": proto.param_counts()}
        for b in settings.budgets:
            idx = budget_index[b]
            mean, std = _raw_stats(view, idx)
            labels = view.labels(idx)
            src = raw_source(view, idx, mean, std, preload=True)
            for seed in settings.head_seeds:
                net = build_baseline(bname, cfg, view.num_taxels, settings.baselines[bname], tasks, seed)
                info = fit_module(net, src, labels, tasks, settings.fit, seed)
                rec = _finish_run(out, m, b, seed, net, info,
                                  {"baseline": bname, "settings": settings.baselines[bname],
                                   "tasks": list(tasks), "input_mean": mean.tolist(),
                                   "input_std": std.tolist(), "model_config": cfg.to_dict()},
                                  {s: (i, raw_source(view, i, mean, std)) for s, i in evals.items()})
                record["runs"].append(rec)
                log(f"probe {m.name} {budget_tag(b)} seed {seed}: {info['rows']} windows, "
                    f"loss {info['final_loss']:.3f} ({info['seconds']:.1f} s)")
        write_json(out / PROBE_FILE, record)
    write_json(out / PROBE_FILE, record)
    return record


def _baseline_model_config(backbones: Mapping[str, Path]):
    """Model config whose window / patches / heads budget the raw baselines match (first backbone's)."""
    from biview_touch_ros.model.config import ModelConfig

    for path in backbones.values():
        return load_checkpoint(path).config
    return ModelConfig.load("small")


def _finish_run(out: Path, m: Method, budget: float, seed: int, module: nn.Module, info: dict, extra: dict,
                evals: Mapping[str, tuple[np.ndarray, Any]]) -> dict[str, Any]:
    tag = f"{budget_tag(budget)}_s{seed}"
    head_file = out / "heads" / m.slug / f"{tag}.pt"
    head_file.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"method": m.name, "kind": m.kind, "budget": budget, "seed": seed, **extra,
                "state_dict": {k: v.detach().cpu() for k, v in module.state_dict().items()}}, head_file)
    preds = {}
    for split, (idx, src) in evals.items():
        p = out / "predictions" / m.slug / f"{tag}_{split}.npz"
        _save_predictions(p, idx, predict_module(module, src, len(idx)))
        preds[split] = str(p.relative_to(out))
    return {"method": m.name, "kind": m.kind, "budget": budget, "seed": seed,
            "heads": str(head_file.relative_to(out)), "predictions": preds,
            "train_windows": info["rows"], "train_seconds": round(info["seconds"], 2),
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

    If the probe run already trained exactly those heads for backbone ``name`` (bilateral readout,
    all five tasks, export budget and seed), they are reused as they are; otherwise they are trained
    now (on the probe's cached features when the export budget is one of the probed subsets).
    """
    from biview_touch_ros.model.heads import ReadoutHeads

    ckpt = load_checkpoint(backbone)
    model = build_model(ckpt, layout).eval()
    if model.cfg.decoder == "within":
        raise ProbeError("--export needs a cross-hand backbone (cross or dense decoder), not the within-hand baseline")
    heads = ReadoutHeads(ckpt.config, ckpt.config.num_patches, model.num_regions, tasks=ALL_TASKS,
                         seed=settings.export_seed)
    methods = {name, f"{name}/bilateral"} if name else set()
    done = [r for r in record.get("runs", []) if r["method"] in methods and abs(r["budget"] - settings.export_budget)
            < 1e-9 and r["seed"] == settings.export_seed]
    idx = view.budget_indices(settings.export_budget, settings.budget_seed)
    blob = torch.load(probe_dir / done[0]["heads"], map_location="cpu", weights_only=True) if done else None
    if blob is not None and blob.get("readout") == "bilateral" and tuple(blob.get("tasks", ())) == ALL_TASKS:
        heads.load_state_dict(blob["state_dict"], strict=True)
        rows, how = len(idx), f"reused {done[0]['heads']}"
    else:
        root = probe_dir / "features" / (name or "export")
        store = FeatureStore(root, model, view, Path(backbone), settings, progress=False)
        largest = view.budget_indices(max(settings.budgets), settings.budget_seed)
        if settings.export_budget <= max(settings.budgets) and np.isin(idx, largest).all():
            src = feature_source(store.get("train_budget", largest), np.searchsorted(largest, idx))
        else:
            src = feature_source(store.get(f"export_{budget_tag(settings.export_budget)}", idx))
        info = fit_module(heads, src, view.labels(idx), ALL_TASKS, settings.fit, settings.export_seed)
        rows, how = info["rows"], f"trained in {info['seconds']:.1f} s, loss {info['final_loss']:.3f}"
    log(f"export heads: {rows} windows ({budget_tag(settings.export_budget)}, seed {settings.export_seed}): {how}")
    prov = dict(ckpt.provenance)
    prov.update(kind="backbone + readout heads", backbone=str(backbone), heads_budget=settings.export_budget,
                heads_seed=settings.export_seed, heads_windows=rows, heads_spec=heads.spec(),
                heads_sessions=view.budget_sessions(settings.export_budget, settings.budget_seed),
                probe=provenance(cache=view.identity()))
    return save_checkpoint(path, model, layout, heads=heads, provenance=prov)


# ---------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``biview-touch probe``."""
    parser.add_argument("cache", help="window cache directory")
    parser.add_argument("--out", required=True, help="probe directory (features, heads, predictions, probe.json)")
    parser.add_argument("--backbone", action="append", default=[], metavar="NAME=CHECKPOINT",
                        help="a pretrained backbone to probe (repeat for several methods)")
    parser.add_argument("--baselines", nargs="*", default=None, metavar="NAME",
                        help=f"supervised baselines to train ({', '.join(BASELINES)}; default: all in the settings)")
    parser.add_argument("--config", default=None, help="probe settings YAML (default: config/probe.yaml)")
    parser.add_argument("--export", default=None, metavar="FILE",
                        help="also write a Predictor checkpoint (backbone + heads) to FILE")
    parser.add_argument("--export-backbone", default=None, metavar="NAME",
                        help="backbone to export (default: the first --backbone)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    parser.add_argument("--no-progress", action="store_true")


def main(args: argparse.Namespace) -> int:
    """Entry point of ``biview-touch probe``."""
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        settings = ProbeSettings.load(args.config)
        backbones = parse_backbones(args.backbone)
        baselines = list(settings.baselines) if args.baselines is None else list(args.baselines)
        unknown = [b for b in baselines if b not in BASELINES]
        if unknown:
            raise ProbeError(f"unknown baseline(s) {unknown}; choose from {', '.join(BASELINES)}")
        if not backbones and not baselines:
            raise ProbeError("nothing to probe: give --backbone NAME=CHECKPOINT and/or --baselines")
        layout = HandLayout.default()
        record = run_probe(args.cache, args.out, backbones, baselines, settings, layout, progress=not args.no_progress)
        if args.export:
            name = args.export_backbone or next(iter(backbones), None)
            if name not in backbones:
                raise ProbeError(f"--export-backbone {name!r} is not one of the --backbone names {list(backbones)}")
            path = export_checkpoint(args.export, backbones[name], Path(args.out), open_cache(args.cache, layout),
                                     settings, layout, record, name=name)
            print(f"exported {path}")
    except (ProbeError, SettingsError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"biview-touch probe: {exc}", file=sys.stderr)
        return 2
    with contextlib.suppress(Exception):
        print(f"probe: {len(record['runs'])} readouts trained; results in {Path(args.out) / PROBE_FILE}")
    return 0
