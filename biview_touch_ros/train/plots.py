"""PNG plots of training and evaluation results (matplotlib, Agg backend: no display needed).

Every function takes plain numbers (lists / arrays / dicts from the run's JSON files), writes one
PNG and returns its path.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import SymLogNorm  # noqa: E402

__all__ = [
    "plot_confusion",
    "plot_convergence",
    "plot_dependence_maps",
    "plot_grouped_bars",
    "plot_intervention_drops",
    "plot_label_efficiency",
    "plot_loss_curve",
]

LOSS_TERMS = ("loss", "comp", "sync", "layout")


def _save(fig: plt.Figure, path: str | os.PathLike) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def plot_loss_curve(records: Sequence[Mapping], path: str | os.PathLike, title: str = "pretraining") -> Path:
    """Loss terms and collapse diagnostics against the step, from metrics-log records.

    Args:
        records: JSONL records with ``step`` and any of ``loss``, ``comp``, ``sync``, ``layout``,
            ``zt_std_ratio``, ``zhat_std_ratio``.
        path: output PNG.
    """
    rows = [r for r in records if "step" in r and "loss" in r]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = [r["step"] for r in rows]
    for key in LOSS_TERMS:
        ys = [r.get(key) for r in rows]
        if any(y is not None for y in ys):
            ax1.plot(steps, [np.nan if y is None else y for y in ys], label=key)
    ax1.set_xlabel("step")
    ax1.set_ylabel("loss (E units)")
    ax1.set_title(title)
    ax1.legend(fontsize=8)
    for key, label in (("zt_std_ratio", "target Z_T"), ("zhat_std_ratio", "prediction Z_hat")):
        ys = [r.get(key) for r in rows]
        if any(y is not None for y in ys):
            ax2.plot(steps, [np.nan if y is None else y for y in ys], label=label)
    ax2.set_xlabel("step")
    ax2.set_ylabel("batch std x sqrt(d)")
    ax2.set_title("collapse diagnostics")
    ax2.legend(fontsize=8)
    return _save(fig, path)


def _smooth(ys: Sequence[float], width: int) -> np.ndarray:
    """Trailing moving average (NaN-aware) over ``width`` log points."""
    y = np.asarray([np.nan if v is None else v for v in ys], dtype=float)
    if width <= 1 or y.size == 0:
        return y
    out = np.empty_like(y)
    for i in range(y.size):
        seg = y[max(0, i - width + 1):i + 1]
        out[i] = np.nanmean(seg) if np.isfinite(seg).any() else np.nan
    return out


def plot_convergence(records: Sequence[Mapping], path: str | os.PathLike, title: str = "convergence") -> Path:
    """Four panels against the epoch: ranking gaps, target spread + teacher init weight, online probe.

    Args:
        records: metrics-log records: step lines with ``epoch``, ``gap_sync`` (E^Delta - E^+),
            ``gap_layout`` (E^pi - E^+), ``zt_std_ratio``, ``zhat_std_ratio``,
            ``teacher_init_fraction``; ``online_probe`` events with ``probe_<task>`` and
            ``probe_<task>_random_init``.
        path: output PNG.
    """
    rows = [r for r in records if "loss" in r and "step" in r]
    probes = [r for r in records if r.get("event") == "online_probe"]
    x = [r.get("epoch", r["step"]) for r in rows]
    width = max(1, len(rows) // 60)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    ax = axes[0]
    for key, label in (("gap_sync", "sync gap E^Δ − E^+"), ("gap_layout", "layout gap E^π − E^+")):
        ys = [r.get(key) for r in rows]
        if any(v is not None for v in ys):
            ax.plot(x, _smooth(ys, width), label=label)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_title("counterfactual gaps (smoothed)")
    ax.set_xlabel("epoch")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax = axes[1]
    for key, label in (("zt_std_ratio", "target Z_T"), ("zhat_std_ratio", "prediction Z_hat")):
        ys = [r.get(key) for r in rows]
        if any(v is not None for v in ys):
            ax.plot(x, _smooth(ys, width), label=label)
    ax.set_title("spread across windows (collapse -> 0)")
    ax.set_xlabel("epoch")
    ax.legend(fontsize=8)
    ax = axes[2]
    ys = [r.get("teacher_init_fraction") for r in rows]
    if any(v is not None for v in ys):
        ax.semilogy(x, [np.nan if v is None else max(v, 1e-12) for v in ys])
    ax.set_title("teacher weight on its random init")
    ax.set_xlabel("epoch")
    ax = axes[3]
    px = [r.get("epoch", r["step"]) for r in probes]
    tasks = sorted({k[len("probe_"):] for r in probes for k in r if k.startswith("probe_")
                    and not k.endswith("_random_init")})
    for i, task in enumerate(tasks):
        color = f"C{i}"
        ax.plot(px, [r.get(f"probe_{task}", np.nan) for r in probes], "o-", color=color, ms=3, label=task)
        ax.plot(px, [r.get(f"probe_{task}_random_init", np.nan) for r in probes], "--", color=color, lw=1,
                label=f"{task}, random init")
    ax.set_title("online probe (balanced acc., val subset)")
    ax.set_xlabel("epoch")
    if tasks:
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


def plot_label_efficiency(
    curves: Mapping[str, Mapping[str, Sequence[tuple[float, float, float]]]], path: str | os.PathLike
) -> Path:
    """Balanced accuracy vs label budget, one panel per task, one line per method.

    Args:
        curves: task -> method -> [(budget fraction, mean, error-bar half-width), ...] (fractions).
    """
    tasks = list(curves)
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(4.2 * max(1, len(tasks)), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=False):
        for method, pts in curves[task].items():
            pts = sorted(pts)
            if not pts:
                continue
            x = [100 * p[0] for p in pts]
            m = np.array([p[1] for p in pts], dtype=float) * 100
            s = np.array([p[2] for p in pts], dtype=float) * 100
            ax.errorbar(x, m, yerr=s, marker="o", capsize=3, label=method)
        ax.set_xscale("log")
        ax.set_xticks([5, 10, 25, 100])
        ax.set_xticklabels(["5", "10", "25", "100"])
        ax.set_xlabel("label budget (% of train sessions)")
        ax.set_ylabel("balanced accuracy (%)")
        ax.set_title(task)
        ax.legend(fontsize=7)
    return _save(fig, path)


def plot_confusion(matrix: Sequence[Sequence[int]], classes: Sequence[str], path: str | os.PathLike,
                   title: str) -> Path:
    """Row-normalized confusion matrix (rows = true class) with counts annotated."""
    cm = np.asarray(matrix, dtype=float)
    rows = cm.sum(axis=1, keepdims=True)
    norm = np.divide(cm, rows, out=np.zeros_like(cm), where=rows > 0)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(classes), 0.8 + 0.7 * len(classes)))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", fontsize=7,
                    color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xticks(range(len(classes)), classes, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(classes)), classes, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def plot_dependence_maps(maps: Mapping[str, tuple[np.ndarray, np.ndarray]], region_names: Sequence[str],
                         path: str | os.PathLike, titles: Mapping[str, str] | None = None) -> Path:
    """Measured dependence maps next to ground-truth coupling, one row per direction.

    Args:
        maps: direction label (e.g. ``"L<-R"``) -> (measured (K, K), ground truth (K, K)); rows =
            target region, columns = source region.
        titles: optional per-direction subtitle (e.g. the Spearman rho).
    """
    dirs = list(maps)
    fig, axes = plt.subplots(max(1, len(dirs)), 2, figsize=(9, 4.2 * max(1, len(dirs))), squeeze=False)
    for row, d in zip(axes, dirs, strict=False):
        measured, truth = (np.asarray(a, dtype=float) for a in maps[d])
        lim = float(np.nanmax(np.abs(measured))) or 1.0
        row[0].imshow(measured, cmap="RdBu_r", norm=SymLogNorm(linthresh=lim / 20, vmin=-lim, vmax=lim))
        row[0].set_title(f"{d} measured (adjusted){'  ' + titles[d] if titles and d in titles else ''}", fontsize=9)
        tl = float(np.nanmax(np.abs(truth))) or 1.0
        row[1].imshow(truth, cmap="RdBu_r", vmin=-tl, vmax=tl)
        row[1].set_title(f"{d} ground-truth coupling", fontsize=9)
        for ax in row:
            ax.set_xticks(range(len(region_names)), region_names, rotation=90, fontsize=6)
            ax.set_yticks(range(len(region_names)), region_names, fontsize=6)
            ax.set_xlabel("source region")
            ax.set_ylabel("target region")
    return _save(fig, path)


def plot_intervention_drops(drops: Mapping[str, Mapping[str, float]], columns: Sequence[str],
                            path: str | os.PathLike, title: str) -> Path:
    """Heat map of balanced-accuracy drops (pp) vs correct pairing: rows = interventions, columns =
    target visibility (or task); ``drops[row][col]`` in percentage points."""
    rows = list(drops)
    data = np.array([[drops[r].get(c, np.nan) for c in columns] for r in rows], dtype=float)
    lim = float(np.nanmax(np.abs(data))) if np.isfinite(data).any() else 1.0
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(columns), 0.9 + 0.45 * len(rows)))
    ax.imshow(data, cmap="Reds", vmin=min(0.0, -lim), vmax=max(lim, 1e-6))
    for i in range(len(rows)):
        for j in range(len(columns)):
            if np.isfinite(data[i, j]):
                ax.text(j, i, f"{data[i, j]:.1f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(columns)), columns, fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def plot_grouped_bars(values: Mapping[str, Mapping[str, tuple[float, float, float]]], path: str | os.PathLike,
                      title: str, ylabel: str) -> Path:
    """Grouped bars with error bars: ``values[group][series] = (mean, ci_low, ci_high)`` (NaN = not run).

    One cluster per group (e.g. coupled / uncoupled tasks), one bar per series (method).
    """
    groups = list(values)
    series = sorted({s for g in groups for s in values[g]}, key=lambda s: list(
        dict.fromkeys(s2 for g in groups for s2 in values[g])).index(s))
    width = 0.8 / max(1, len(series))
    fig, ax = plt.subplots(figsize=(2.0 + 1.1 * len(groups) * max(1, len(series)) * 0.5, 3.6))
    for j, name in enumerate(series):
        pts = [values[g].get(name, (np.nan, np.nan, np.nan)) for g in groups]
        m = np.array([p[0] for p in pts], dtype=float)
        lo = np.array([p[1] for p in pts], dtype=float)
        hi = np.array([p[2] for p in pts], dtype=float)
        err = np.vstack([np.where(np.isfinite(lo), m - lo, 0.0), np.where(np.isfinite(hi), hi - m, 0.0)])
        ax.bar(np.arange(len(groups)) + (j - (len(series) - 1) / 2) * width, np.nan_to_num(m), width,
               yerr=err, capsize=3, label=name)
    ax.axhline(0.0, color="black", linewidth=0.6)
    ax.set_xticks(range(len(groups)), groups, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, path)
