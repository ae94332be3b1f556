"""Each metric against a hand computation (numbers worked out in the comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from biview_touch_ros.train import metrics as M
from biview_touch_ros.train.scoring import aggregate, score, score_target_hands


def test_balanced_accuracy_with_a_missing_class_and_missing_labels():
    # classes present in y_true: 0, 1, 2 (class 3 never occurs, -1 = missing label, dropped)
    y = np.array([0, 0, 1, 1, 1, 2, -1, -1])
    p = np.array([0, 1, 1, 1, 0, 3, 2, 2])
    # recalls: class 0 1/2, class 1 2/3, class 2 0/1 -> (0.5 + 0.6667 + 0) / 3
    assert M.balanced_accuracy(y, p) == pytest.approx((0.5 + 2 / 3 + 0.0) / 3)
    assert M.accuracy(y, p) == pytest.approx(3 / 6)
    assert math.isnan(M.balanced_accuracy(np.array([-1, -1]), np.array([0, 1])))


def test_macro_f1_counts_predicted_only_classes():
    y = np.array([0, 0, 1, 1])
    p = np.array([0, 1, 1, 2])
    # class 0: tp 1 fp 0 fn 1 -> 2/3; class 1: tp 1 fp 1 fn 1 -> 1/2; class 2: tp 0 fp 1 -> 0
    assert M.macro_f1(y, p) == pytest.approx((2 / 3 + 0.5 + 0.0) / 3)


def test_average_precision_with_ties_is_order_independent():
    y = np.array([1, 0, 1, 0, 1])
    s = np.array([0.9, 0.9, 0.5, 0.5, 0.1])
    # thresholds 0.9: P=1/2 R=1/3; 0.5: P=2/4 R=2/3; 0.1: P=3/5 R=1 -> AP = (0.5 + 0.5 + 0.6) / 3
    expected = (0.5 + 0.5 + 0.6) / 3
    assert M.average_precision(y, s) == pytest.approx(expected)
    order = np.array([1, 0, 3, 2, 4])  # swap the tied samples
    assert M.average_precision(y[order], s[order]) == pytest.approx(expected)
    # perfect ranking -> 1; missing labels dropped; no positive -> NaN
    assert M.average_precision(np.array([1, 1, 0, -1]), np.array([0.8, 0.7, 0.1, 0.9])) == pytest.approx(1.0)
    assert math.isnan(M.average_precision(np.array([0, 0]), np.array([0.2, 0.4])))
    with pytest.raises(ValueError, match="0/1"):
        M.average_precision(np.array([2, 0]), np.array([0.1, 0.2]))


def test_regression_errors_drop_missing_targets():
    y = np.array([1.0, 2.0, -1.0, 4.0])
    p = np.array([2.0, 2.0, 9.0, 1.0])
    # errors 1, 0, 3 (the -1 target is missing)
    assert M.mae(y, p) == pytest.approx(4 / 3)
    assert M.rmse(y, p) == pytest.approx(math.sqrt(10 / 3))


def test_spearman_with_ties_and_confusion_matrix():
    # ranks a = [1, 2.5, 2.5, 4], b = [1, 3, 2, 4] -> r = 4.5 / sqrt(4.5 * 5)
    assert M.spearman([1, 2, 2, 3], [1, 3, 2, 4]) == pytest.approx(4.5 / math.sqrt(4.5 * 5))
    assert math.isnan(M.spearman([1, 1, 1], [1, 2, 3]))
    cm = M.confusion_matrix(np.array([0, 1, 1, -1]), np.array([1, 1, 0, 0]), 3)
    assert cm.tolist() == [[0, 1, 0], [1, 1, 0], [0, 0, 0]]
    with pytest.raises(ValueError, match="outside"):
        M.confusion_matrix(np.array([0, 5]), np.array([0, 0]), 3)


def test_mean_spread_uses_the_sample_std():
    r = M.mean_spread([0.5, 0.7, 0.9])
    assert r["mean"] == pytest.approx(0.7) and r["std"] == pytest.approx(0.2) and r["n"] == 3
    assert M.mean_spread([0.4])["std"] == 0.0


def _toy_preds():
    # 3 windows, H = 1 horizon
    phase = np.zeros((3, 2, 6))
    phase[0, 0, 2] = phase[1, 0, 2] = phase[2, 0, 0] = 1  # left: onset, onset, no_contact
    phase[:, 1, 1] = 1  # right: always stable_contact
    return {
        "phase": phase,
        "contact": np.array([[0.9, 0.2], [0.8, 0.7], [0.1, 0.6]]),
        "transition": np.array([[[0.9], [0.1]], [[0.2], [0.3]], [[0.6], [0.8]]]),
        "wrist": np.eye(4)[[0, 3, 3]],
        "force": np.array([[1.0, 2.0], [3.0, 4.0], [0.0, 1.0]]),
    }


def _toy_labels():
    return {
        "phase": np.array([[2, 1], [0, 1], [0, 3]]),
        "contact": np.array([[1, 0], [1, 1], [0, 1]]),
        "transition": np.array([[[1], [0]], [[0], [-1]], [[1], [1]]]),
        "wrist": np.array([0, 3, 1]),
        "force": np.array([[1.5, 2.0], [3.0, -1.0], [0.0, 2.0]], dtype=np.float32),
    }


def test_score_pools_hands_and_thresholds_binary_tasks():
    s = score(_toy_preds(), _toy_labels(), (500,))
    # phase (hands pooled): true [2,1,0,1,0,3], pred [2,1,2,1,0,1]: recalls c0 1/2, c1 2/2, c2 1/1, c3 0/1
    assert s["phase.bacc"] == pytest.approx((0.5 + 1 + 1 + 0) / 4)
    # contact: true [1,0,1,1,0,1], pred(>=.5) [1,0,1,1,0,1] -> perfect
    assert s["contact.bacc"] == 1.0
    # wrist: true [0,3,1] pred [0,3,3] -> recalls 1, 1, 0
    assert s["wrist.bacc"] == pytest.approx(2 / 3)
    # transition: labels [1,0,0,-,1,1], scores [.9,.1,.2,.3,.6,.8] -> ranking perfect, AP 1, prevalence 3/5
    assert s["transition.500ms.auprc"] == pytest.approx(1.0)
    assert s["transition.500ms.prevalence"] == pytest.approx(3 / 5)
    # force: |.5|,0,0,(missing),0,1 -> MAE 1.5/5
    assert s["force.mae"] == pytest.approx(1.5 / 5)


def test_score_target_hands_reads_each_hand_from_its_own_run():
    preds, labels = _toy_preds(), _toy_labels()
    wrong = {k: (1 - v if k != "force" else v + 10) for k, v in preds.items()}
    # run 0 (target left) is correct for the left hand, its right-hand outputs are garbage and must be ignored
    run0 = {k: np.concatenate([preds[k][:, :1], wrong[k][:, 1:]], axis=1) if k != "wrist" else preds[k]
            for k in preds}
    run1 = {k: np.concatenate([wrong[k][:, :1], preds[k][:, 1:]], axis=1) if k != "wrist" else preds[k]
            for k in preds}
    pooled = score_target_hands({0: run0, 1: run1}, labels, (500,))
    ref = score(preds, labels, (500,))
    for k in ("phase.bacc", "contact.bacc", "force.mae", "transition.500ms.auprc"):
        assert pooled[k] == pytest.approx(ref[k]), k
    assert pooled["wrist.bacc"] == pytest.approx(ref["wrist.bacc"])
    agg = aggregate([ref, pooled])
    assert agg["phase.bacc"]["n"] == 2 and agg["phase.bacc"]["std"] == pytest.approx(0.0)
