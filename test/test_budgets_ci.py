"""Label budgets stratified by task x role with independent draws, the CI helper, and claims from CIs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biview_touch_ros.data.budgets import (
    BudgetError,
    budget_order,
    carve_validation,
    num_strata,
    ordered_budget,
    session_budget,
    stratum_of,
)
from biview_touch_ros.train.claims import _claim, paired_difference
from biview_touch_ros.train.metrics import mean_ci, t_quantile

TASKS = [f"t{i}" for i in range(9)]


def _sessions(n: int = 480) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        task = TASKS[int(rng.integers(len(TASKS)))]
        split = "test" if i % 7 == 0 else "train"
        out.append({"session_id": f"S{i:04d}", "task": task, "split": split,
                    "roles": {"active": "left" if rng.random() < 0.5 else "right"}})
    return out


def test_budgets_cover_every_task_and_role_at_every_budget_and_are_nested():
    sessions = _sessions()
    strata = num_strata(sessions)
    assert strata == 18
    by_id = {s["session_id"]: s for s in sessions}
    fr = (0.05, 0.10, 0.25)
    n_train = sum(s["split"] == "train" for s in sessions)
    assert round(0.05 * n_train) >= strata  # the corpus is large enough for 5 % to hold every stratum
    draws = []
    for d in range(3):
        b = session_budget(sessions, fr, seed=11, draw=d)
        assert b[0.05] < b[0.10] < b[0.25]  # nested within a draw
        for f in fr:
            assert {stratum_of(by_id[s]) for s in b[f]} == {stratum_of(s) for s in sessions if s["split"] == "train"}
            assert all(by_id[s]["split"] == "train" for s in b[f])
        draws.append(b[0.05])
    assert draws[0] != draws[1] != draws[2] != draws[0]  # independent draws
    assert session_budget(sessions, fr, seed=11, draw=0) == session_budget(sessions, fr, seed=11)
    # every prefix at least as long as the number of strata covers them all
    order = budget_order(sessions, seed=3, draw=1)
    assert len({stratum_of(by_id[s]) for s in order[:strata]}) == strata
    with pytest.raises(BudgetError, match="draw must be >= 0"):
        budget_order(sessions, seed=3, draw=-1)


def test_validation_is_carved_from_the_labelled_sessions_only():
    sessions = _sessions()
    ordered = ordered_budget(sessions, 0.05, seed=5, draw=2)
    fit, val = carve_validation(ordered, 0.2)
    assert set(fit) | set(val) == set(ordered) and not set(fit) & set(val)
    assert fit == ordered[:len(fit)] and len(val) == round(0.2 * len(ordered))  # fit is a prefix: keeps coverage
    assert carve_validation(ordered[:1], 0.2) == (ordered[:1], [])  # one session: nothing to carve
    assert carve_validation(ordered[:2], 0.2) == (ordered[:1], ordered[1:2])
    with pytest.raises(BudgetError, match="validation fraction"):
        carve_validation(ordered, 1.0)


def test_t_quantiles_match_tables():
    for df, q in ((1, 12.7062), (2, 4.3027), (4, 2.7764), (10, 2.2281), (30, 2.0423)):
        assert t_quantile(0.975, df) == pytest.approx(q, abs=2e-3), df
    assert t_quantile(0.025, 4) == pytest.approx(-2.7764, abs=2e-3)


def test_ci_on_a_hand_made_sample():
    ci = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    half = 2.7764 * math.sqrt(2.5) / math.sqrt(5)
    assert ci["mean"] == 3.0 and ci["n"] == 5
    assert ci["ci_low"] == pytest.approx(3 - half, abs=2e-3) and ci["ci_high"] == pytest.approx(3 + half, abs=2e-3)
    # clustered (seeds nested in draws): the interval is over the three draw means 2, 4, 6
    cl = mean_ci([1.0, 3.0, 3.0, 5.0, 5.0, 7.0], clusters=[0, 0, 1, 1, 2, 2])
    half = 4.3027 * 2.0 / math.sqrt(3)
    assert cl["mean"] == 4.0 and cl["clusters"] == 3 and "3 draw means" in cl["method"]
    assert cl["ci_low"] == pytest.approx(4 - half, abs=3e-3) and cl["ci_high"] == pytest.approx(4 + half, abs=3e-3)
    assert cl["ci_high"] - cl["ci_low"] > mean_ci([1.0, 3.0, 3.0, 5.0, 5.0, 7.0])["ci_high"] - \
        mean_ci([1.0, 3.0, 3.0, 5.0, 5.0, 7.0])["ci_low"]  # honest: wider than pretending 6 independent runs
    one = mean_ci([0.7])
    assert one["mean"] == 0.7 and math.isnan(one["ci_low"])
    assert mean_ci([float("nan"), 1.0, 3.0])["n"] == 2
    with pytest.raises(ValueError, match="cluster labels"):
        mean_ci([1.0, 2.0], clusters=[0])


def test_claims_hold_only_from_their_interval():
    rv = {"a": {"test": {"region": {"0.05": [{"draw": d, "seed": s, "all": {"phase.bacc": 0.6 + 0.01 * d + 0.001 * s}}
                                             for d in range(3) for s in range(3)]}}},
          "b": {"test": {"region": {"0.05": [{"draw": d, "seed": s, "all": {"phase.bacc": 0.5 + 0.012 * d}}
                                             for d in range(3) for s in range(3)]}}}}
    st = paired_difference({"run_values": rv}, "a", "b", "test", "region", "0.05", "phase.bacc")
    assert st["n"] == 9 and st["mean"] == pytest.approx(100 * (0.1 - 0.002 + 0.001), abs=1e-9)
    c = _claim("x", "q", "a", "b", "m", st, "greater")
    assert c["holds"] is True and c["ci_low"] > 0
    assert _claim("x", "q", "a", "b", "m", st, "less")["holds"] is False
    assert _claim("x", "q", "a", "b", "m", st, "no_gain", margin=2.0)["holds"] is False
    wide = {"mean": 1.0, "ci_low": -3.0, "ci_high": 5.0, "n": 3, "method": "t"}
    assert _claim("x", "q", "a", "b", "m", wide, "greater")["holds"] is False
    missing = _claim("x", "q", "a", "b", "m", None, "greater")
    assert missing["holds"] is None and "not computable" in missing["detail"]
    assert paired_difference({"run_values": rv}, "a", "nope", "test", "region", "0.05", "phase.bacc") is None


def test_a_prefix_as_long_as_the_task_count_holds_every_task():
    sessions = _sessions()
    by_id = {s["session_id"]: s for s in sessions}
    for d in range(4):
        order = budget_order(sessions, seed=7, draw=d)
        assert {by_id[s]["task"] for s in order[:len(TASKS)]} == set(TASKS)
