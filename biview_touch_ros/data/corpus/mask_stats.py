"""Does the pretraining mask leave the other hand anything to add? A corpus statistic per mask rate.

A single masked region is predicted almost perfectly from the rest of its own hand, whereas the
coupling-target regions masked *together* are where the other hand helps (``corpus_stats.json``).
The completion objective only rewards reading the other hand where the own hand's visible context
falls short, so this module measures that incentive directly for the functional masks pretraining
draws (``model/masking.py``): a primary functional group of the layout (uniform) plus distractor
regions masked independently with probability ``p``, at least one region left visible, for
several ``p``.

For each task, role (active / support as the target hand) and mask draw, a ridge regression
predicts the primary group's summed region signal (lag 0) from the target hand's *visible*
regions (own) or those plus every region of the other hand (own + other), at the lags of
``stats.ridge_lag_s`` (same signals, standardization, penalty and session halves as
``data/corpus/stats.py``'s ``completion``). Reported per task and p: mean R^2 (own), R^2
(own + other) and their gain over the draws, and the means over coupled / uncoupled tasks.
A gain near 0 at the pretraining p says the objective is satisfiable from the target hand alone.

Shapes: K regions, G functional groups, L lags, n samples.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from biview_touch_ros.data.corpus.stats import (
    ROLES,
    PreparedSession,
    layout_of,
    load_corpus_signals,
    prepare_by_task,
    ridge_lags,
    ridge_r2,
    role_design,
    session_halves,
    written_config,
)

__all__ = ["format_markdown", "masking_incentive", "sample_masks"]


def sample_masks(group_regions: np.ndarray, p: float, draws: int, rng: np.random.Generator) -> list[tuple[np.ndarray,
                                                                                                        np.ndarray]]:
    """``draws`` (primary (K,) bool, hidden (K,) bool) masks like ``sample_functional_mask`` draws per window.

    Args:
        group_regions: (G, K) bool functional groups (``HandLayout.group_region_mask()``).
        p: distractor probability per region outside the primary group.
    """
    G, K = group_regions.shape
    out = []
    for _ in range(draws):
        primary = group_regions[rng.integers(G)]
        u = rng.random(K)
        hidden = primary | ((u < p) & ~primary)
        if hidden.all():  # keep one region visible: the distractor closest to staying visible
            cand = np.flatnonzero(~primary)
            hidden[cand[np.argmax(u[cand])]] = False
        out.append((primary.copy(), hidden))
    return out


def _task_incentive(sessions: list[PreparedSession], sc: Any, rate: float, masks: list[tuple[np.ndarray,
                    np.ndarray]], K: int) -> dict[str, float] | None:
    lags = ridge_lags(sc, rate)
    halves = session_halves(sessions)
    if not halves["fit"] or not halves["score"]:
        return None
    L = len(lags)
    own_cols = np.arange(L * K).reshape(L, K)  # [lag, region]
    other_cols = L * K + np.arange(L * K)
    y_col = own_cols[lags.index(0)]  # lag-0 own regions: the targets
    r2s: dict[str, list[float]] = {"own": [], "own_other": []}
    for role in ROLES:
        d = role_design(halves, role, lags, sc.frame_step)
        if d is None:
            return None
        for primary, hidden in masks:
            yf, ys = d.x_fit[:, y_col[primary]].sum(axis=1), d.x_score[:, y_col[primary]].sum(axis=1)
            if ys.std() < sc.min_target_std:
                continue
            own = own_cols[:, ~hidden].ravel()
            for name, cols in (("own", own), ("own_other", np.concatenate([own, other_cols]))):
                r2s[name].append(ridge_r2(d, cols, yf, ys, sc.ridge_alpha))
    if not r2s["own"]:
        return None
    own, both = float(np.mean(r2s["own"])), float(np.mean(r2s["own_other"]))
    return {"r2_own": round(own, 4), "r2_own_other": round(both, 4), "gain": round(both - own, 4),
            "n": len(r2s["own"])}


def masking_incentive(corpus_dir: str | Path, p_values: list[float], draws: int = 40, seed: int = 0,
                      log=print) -> dict[str, Any]:
    """The statistic of the module docstring for every task of a written corpus and every ``p``."""
    man, signals = load_corpus_signals(corpus_dir)
    full = written_config(man, str(Path(corpus_dir) / "corpus.json"))  # the config the bags were written with
    sc, rate = full.stats, float(full.glove.rate_hz)
    layout = layout_of(man)
    prepared = prepare_by_task(signals, full)
    groups = layout.group_region_mask()
    tasks = man.get("tasks", {})
    out: dict[str, Any] = {"format": "biview_touch_mask_incentive", "corpus": str(corpus_dir), "draws": draws,
                           "seed": seed, "p_values": list(p_values), "groups": list(layout.group_names),
                           "per_task": {}, "summary": {}}
    for p in p_values:
        masks = sample_masks(groups, p, draws, np.random.default_rng([seed, int(round(p * 1000))]))
        key = f"{p:g}"
        for task, ps in sorted(prepared.items()):
            res = _task_incentive(ps, sc, rate, masks, layout.num_regions)
            out["per_task"].setdefault(task, {"coupled": bool(tasks.get(task, {}).get("coupled", False))})[key] = res
        for label, coupled in (("coupled", True), ("uncoupled", False)):
            rows = [v[key] for v in out["per_task"].values() if v["coupled"] == coupled and v.get(key)]
            if rows:
                out["summary"].setdefault(label, {})[key] = {
                    k: round(float(np.mean([r[k] for r in rows])), 4) for k in ("r2_own", "r2_own_other", "gain")}
        log(f"mask incentive p={key}: " + ", ".join(
            f"{lab} gain {out['summary'].get(lab, {}).get(key, {}).get('gain', float('nan')):+.3f}"
            for lab in ("coupled", "uncoupled")))
    return out


def format_markdown(res: dict[str, Any]) -> str:
    """Markdown tables of :func:`masking_incentive`'s result: gain per task and p, then the summary."""
    ps = [f"{p:g}" for p in res["p_values"]]
    lines = [f"Other-hand R² gain for the primary group (ridge, own visible regions vs + other hand), "
             f"{res['draws']} mask draws per p; corpus `{res['corpus']}`.", "",
             "| task | coupled | " + " | ".join(f"p = {p}" for p in ps) + " |",
             "|---|---|" + "---|" * len(ps)]
    for task, row in res["per_task"].items():
        cells = []
        for p in ps:
            r = row.get(p)
            cells.append("n/a" if not r else f"{r['gain']:+.3f} ({r['r2_own']:.2f} → {r['r2_own_other']:.2f})")
        lines.append(f"| {task} | {'yes' if row['coupled'] else 'no'} | " + " | ".join(cells) + " |")
    for label, by_p in res["summary"].items():
        cells = [f"{by_p[p]['gain']:+.3f} ({by_p[p]['r2_own']:.2f} → {by_p[p]['r2_own_other']:.2f})"
                 if p in by_p else "n/a" for p in ps]
        lines.append(f"| **mean, {label}** | | " + " | ".join(cells) + " |")
    return "\n".join(lines)
