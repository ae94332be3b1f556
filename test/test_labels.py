"""Label functions: every phase-table row and boundary, contact, transitions, wrist motion, config."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from biview_touch_ros.core.schema import ConfigError
from biview_touch_ros.data import labels as lb
from biview_touch_ros.data.labels import (
    BILATERAL,
    LEFT_ONLY,
    LOADING,
    NO_CONTACT,
    ONSET,
    PHASE_CLASSES,
    RELEASE,
    RIGHT_ONLY,
    STABLE_CONTACT,
    STATIONARY,
    UNLOADING,
    WRIST_CLASSES,
    LabelConfig,
    LabelError,
)

CFG = lb.default_config()
C = CFG.c
DOWN = -math.inf
UP = math.inf


def below(x: float) -> float:
    return float(np.nextafter(x, DOWN))


def above(x: float) -> float:
    return float(np.nextafter(x, UP))


# ---------------------------------------------------------------------------------------- config
def test_shipped_config_matches_the_paper() -> None:
    assert CFG.contact_threshold_newtons == 0.1 and C == math.log1p(0.1) == pytest.approx(math.log(1.1), rel=1e-15)
    assert CFG.delta == 0.1 and CFG.edge_frames == 15
    assert (CFG.wrist_window_ms, CFG.wrist_displacement_m, CFG.wrist_rotation_rad) == (500, 0.02, 0.15)
    assert CFG.horizons_ms == (100, 250, 500, 1000)
    assert PHASE_CLASSES == ("no_contact", "stable_contact", "onset", "loading", "unloading", "release")
    assert WRIST_CLASSES == ("stationary", "left_only", "right_only", "bilateral")


def _doc() -> dict:
    return {
        "phase": {"contact_threshold_newtons": 0.1, "delta": 0.1, "edge_frames": 15},
        "wrist": {"window_ms": 500, "displacement_m": 0.02, "rotation_rad": 0.15},
        "transition": {"horizons_ms": [100, 250], "smoothing_frames": 4},
    }


def test_config_validation_errors_name_the_key(tmp_path) -> None:
    assert LabelConfig.from_dict(_doc()).horizons_ms == (100.0, 250.0)
    bad = _doc()
    del bad["wrist"]["rotation_rad"]
    with pytest.raises(ConfigError, match=r"wrist.rotation_rad: missing required key"):
        LabelConfig.from_dict(bad)
    bad = _doc()
    bad["phase"]["edge_frames"] = 1.5
    with pytest.raises(ConfigError, match=r"phase.edge_frames: expected an integer in \[1, inf\), got 1.5"):
        LabelConfig.from_dict(bad)
    bad = _doc()
    bad["phase"]["delta"] = -0.1
    with pytest.raises(ConfigError, match=r"phase.delta: value -0.1 out of bounds, expected a value in \(0, inf\)"):
        LabelConfig.from_dict(bad)
    bad = _doc()
    bad["extra"] = {}
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['extra'\]"):
        LabelConfig.from_dict(bad)
    bad = _doc()
    bad["transition"]["horizons_ms"] = []
    with pytest.raises(ConfigError, match="transition.horizons_ms: expected at least 1 entry"):
        LabelConfig.from_dict(bad)
    p = tmp_path / "labels.yaml"
    p.write_text("phase: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        LabelConfig.from_file(p)
    with pytest.raises(FileNotFoundError):
        LabelConfig.from_file(tmp_path / "missing.yaml")


# ---------------------------------------------------------------------------------------- phase table
@pytest.mark.parametrize(
    ("E", "L", "phase"),
    [
        (0.0, 0.0, NO_CONTACT),
        (below(C), below(C), NO_CONTACT),  # just under c on both edges
        (C, C, STABLE_CONTACT),  # E == c and L == c count as contact
        (0.8, 0.8, STABLE_CONTACT),
        (0.125, 0.225, STABLE_CONTACT),  # L - E == delta exactly (asserted below) -> stable
        (0.225, 0.125, STABLE_CONTACT),  # L - E == -delta exactly -> stable
        (below(C), C, ONSET),  # E just under c, L == c
        (0.0, 2.0, ONSET),
        (0.125, above(0.225), LOADING),  # L - E just over delta
        (0.2, 1.5, LOADING),
        (above(0.225), 0.125, UNLOADING),  # L - E just under -delta
        (1.5, 0.2, UNLOADING),
        (C, below(C), RELEASE),  # E == c, L just under c
        (2.0, 0.0, RELEASE),
    ],
)
def test_phase_rule_rows_and_boundaries(E: float, L: float, phase: int) -> None:
    assert lb.phase_from_force(E, L) == phase
    assert isinstance(lb.phase_from_force(E, L), int)


def test_delta_boundary_values_are_exact() -> None:
    # the boundary rows above rely on these float facts; check them so the test cannot silently drift
    assert 0.225 - 0.125 == CFG.delta and 0.125 - 0.225 == -CFG.delta
    assert above(0.225) - 0.125 > CFG.delta and 0.125 - above(0.225) < -CFG.delta
    assert 0.125 >= C


def test_phase_from_force_is_vectorized_and_overridable() -> None:
    E = np.array([0.0, 1.0, 0.0, 0.2, 1.5, 2.0])
    L = np.array([0.0, 1.0, 2.0, 1.5, 0.2, 0.0])
    out = lb.phase_from_force(E, L)
    assert out.dtype == np.int64 and out.tolist() == [0, 1, 2, 3, 4, 5]
    assert lb.phase_from_force(E[:, None], L[None, :]).shape == (6, 6)
    # explicit c / delta override the config
    assert lb.phase_from_force(0.5, 0.5, c=0.6, delta=0.1) == NO_CONTACT
    assert lb.phase_from_force(0.5, 0.65, c=0.4, delta=0.2) == STABLE_CONTACT
    with pytest.raises(LabelError, match="finite"):
        lb.phase_from_force(np.nan, 0.3)


# ---------------------------------------------------------------------------------------- windows
def _window(first: float, last: float, middle: float = 7.0, T: int = 60) -> np.ndarray:
    """(T,) total force: `first` N for the first 15 frames, `last` N for the last 15, `middle` between."""
    f = np.full(T, middle)
    f[:15] = first
    f[-15:] = last
    return f


def test_hand_force_is_the_sum_over_taxels() -> None:
    rng = np.random.default_rng(0)
    per_taxel = rng.random((60, 290)).astype(np.float32)
    total = lb.hand_force(per_taxel)
    assert total.shape == (60,) and total.dtype == np.float64
    np.testing.assert_allclose(total, per_taxel.astype(np.float64).sum(axis=1))
    with pytest.raises(LabelError, match=r"force must be >= 0 newtons.*index \[3, 7\]"):
        bad = per_taxel.copy()
        bad[3, 7] = -0.5
        lb.hand_force(bad)
    with pytest.raises(LabelError, match=r"NaN or inf \(first at index \[1, 2\]\)"):
        bad = per_taxel.copy()
        bad[1, 2] = np.nan
        lb.hand_force(bad)


def test_edge_means_uses_first_and_last_15_frames() -> None:
    E, L = lb.edge_means(_window(1.0, 3.0))
    assert E == pytest.approx(math.log(2.0), rel=1e-15) and L == pytest.approx(math.log(4.0), rel=1e-15)
    batch = np.stack([_window(1.0, 3.0), _window(0.0, 0.5)])
    Eb, Lb = lb.edge_means(batch)
    np.testing.assert_allclose(Eb, [math.log(2.0), 0.0])
    np.testing.assert_allclose(Lb, [math.log(4.0), math.log(1.5)])
    with pytest.raises(LabelError, match="has 10 frames, needs at least edge=15"):
        lb.edge_means(np.ones(10))


@pytest.mark.parametrize(
    ("first", "last", "phase"),
    [(0.0, 0.0, NO_CONTACT), (1.0, 1.0, STABLE_CONTACT), (0.0, 1.0, ONSET),
     (0.5, 2.0, LOADING), (2.0, 0.5, UNLOADING), (1.0, 0.0, RELEASE)],
)
def test_window_phase_from_total_and_per_taxel(first: float, last: float, phase: int) -> None:
    total = _window(first, last)
    assert lb.window_phase(total) == phase
    per_taxel = np.repeat(total[:, None] / 290.0, 290, axis=1).astype(np.float32)
    assert lb.window_phase(per_taxel) == phase
    assert lb.window_contact(total) == (last > 0)


def test_window_contact_threshold_is_inclusive() -> None:
    # a threshold whose log1p survives the 15-frame mean exactly, so L == c is constructible
    t = 0.10000000000000013
    cfg = dataclasses.replace(CFG, contact_threshold_newtons=t)
    at = _window(0.0, t)
    assert lb.edge_means(at)[1] == cfg.c  # precondition: L == c exactly
    assert lb.window_contact(at, config=cfg) is True
    under = _window(0.0, t - 1e-15)
    assert lb.edge_means(under)[1] < cfg.c
    assert lb.window_contact(under, config=cfg) is False
    assert lb.window_phase(at, config=cfg) == ONSET and lb.window_phase(under, config=cfg) == NO_CONTACT


def test_window_shape_errors() -> None:
    with pytest.raises(LabelError, match=r"\(T,\) total force or \(T, C\) per-taxel force, got shape \(2, 60, 3\)"):
        lb.window_phase(np.zeros((2, 60, 3)))
    with pytest.raises(LabelError, match="real numeric"):
        lb.window_contact(np.array(["a"] * 60))


def test_force_target_is_mean_total_over_last_edge_frames() -> None:
    f = _window(1.0, 2.0)
    f[-1] = 5.0
    assert lb.force_target(f) == pytest.approx((14 * 2.0 + 5.0) / 15)
    per_taxel = np.repeat(f[:, None] / 10.0, 10, axis=1)
    assert lb.force_target(per_taxel) == pytest.approx(lb.force_target(f))
    with pytest.raises(LabelError, match="needs at least 15"):
        lb.force_target(np.ones(5))


# ---------------------------------------------------------------------------------------- transitions
def test_horizon_frames() -> None:
    assert lb.horizon_frames([100, 250, 500, 1000], 60.0) == (6, 15, 30, 60)
    assert lb.horizon_frames(None, 60.0) == (6, 15, 30, 60)  # from config/labels.yaml
    assert lb.horizon_frames([100, 250], 30.0) == (3, 8)  # 7.5 frames rounds half up
    with pytest.raises(LabelError, match="shorter than one frame"):
        lb.horizon_frames([5], 60.0)
    with pytest.raises(LabelError, match="rate_hz must be a positive"):
        lb.horizon_frames([100], 0)


def test_per_frame_contact_state_is_window_contact_of_the_window_ending_there() -> None:
    rng = np.random.default_rng(4)
    # forces hovering around the threshold so both states and many switches occur
    stream = np.clip(rng.normal(0.1, 0.08, size=(400, 12)), 0, None) / 12.0 * rng.choice([0, 1, 3], size=(400, 1))
    states = lb.contact_states(stream)
    assert 0.1 < states.mean() < 0.9
    for t in range(59, 400):
        assert states[t] == lb.window_contact(stream[t - 59 : t + 1]), t


def _step_stream(n: int, on: list[tuple[int, int]]) -> np.ndarray:
    """(n,) total force, 1 N inside the given [start, stop) frame ranges, 0 elsewhere."""
    f = np.zeros(n)
    for a, b in on:
        f[a:b] = 1.0
    return f


def test_future_transition_boundaries_with_raw_states() -> None:
    t, h = 20, 6
    change_at_end = _step_stream(40, [(t + h, 40)])  # state flips exactly at frame t + h
    assert lb.future_transition(change_at_end, t, h, smoothing_frames=1) is True
    change_after = _step_stream(40, [(t + h + 1, 40)])  # flips at t + h + 1: outside (t, t + h]
    assert lb.future_transition(change_after, t, h, smoothing_frames=1) is False
    change_at_t = _step_stream(40, [(t, 40)])  # flips at t itself: not in the future
    assert lb.future_transition(change_at_t, t, h, smoothing_frames=1) is False
    # t + h == N - 1 is known; one more frame is not
    assert lb.future_transition(change_at_end, 40 - 1 - h, h, smoothing_frames=1) is False
    assert lb.future_transition(change_at_end, 40 - h, h, smoothing_frames=1) is None
    # a pulse that goes on and off inside the horizon is a transition
    assert lb.future_transition(_step_stream(40, [(22, 24)]), t, h, smoothing_frames=1) is True


def test_future_transition_with_the_configured_smoothing() -> None:
    f = _step_stream(200, [(100, 200)])
    states = lb.contact_states(f)
    k = int(np.argmax(states))  # first frame in contact after the 15-frame trailing mean
    assert 100 <= k < 115 and not states[:k].any() and states[k:].all()
    assert lb.future_transition(f, k - 6, 6) is True
    assert lb.future_transition(f, k - 7, 6) is False


def test_future_transitions_vectorized_matches_scalar() -> None:
    rng = np.random.default_rng(2)
    on = np.repeat(np.arange(12) % 2, rng.integers(10, 40, 12))[:300]  # contact blocks of 10-40 frames
    on = np.pad(on, (0, 300 - on.size))
    per_taxel = rng.random((300, 5)) * on[:, None]
    ends = np.arange(59, 300, 7)
    hs = lb.horizon_frames(None, 60.0)
    out = lb.future_transitions(per_taxel, ends, hs)
    assert out.shape == (len(ends), 4) and out.dtype == np.int8
    for i, t in enumerate(ends):
        for j, h in enumerate(hs):
            v = lb.future_transition(per_taxel, int(t), h)
            assert out[i, j] == (lb.UNKNOWN if v is None else int(v))
    assert (out == -1).any() and (out == 1).any() and (out == 0).any()
    with pytest.raises(LabelError, match=r"window ends must lie in \[0, 299\]"):
        lb.future_transitions(per_taxel, [300], hs)
    with pytest.raises(LabelError, match="horizons_frames must be positive integers"):
        lb.future_transitions(per_taxel, [10], [0])


# ---------------------------------------------------------------------------------------- wrist motion
def _still(n: int = 60) -> np.ndarray:
    p = np.zeros((n, 7))
    p[:, 6] = 1.0  # identity rotation, w last
    return p


def _rot_z(theta: float) -> list[float]:
    return [0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)]


def test_wrist_displacement_threshold_is_exclusive() -> None:
    rate = 60.0  # final 500 ms = rows 29 and 59
    at = _still()
    at[30:, 0] = 0.02  # moved exactly 0.02 m within the final 500 ms
    assert lb.wrist_displacement_rotation(at, rate) == (0.02, 0.0)
    assert lb.wrist_motion(at, _still(), rate) == STATIONARY  # == threshold is not "exceeds"
    over = _still()
    over[30:, 0] = above(0.02)
    assert lb.wrist_motion(over, _still(), rate) == LEFT_ONLY
    assert lb.wrist_motion(_still(), over, rate) == RIGHT_ONLY
    assert lb.wrist_motion(over, over, rate) == BILATERAL


def test_wrist_rotation_threshold_is_exclusive() -> None:
    rate = 60.0
    start = _still()
    q = start.copy()
    q[30:, 3:] = _rot_z(0.15)
    angle = lb.wrist_displacement_rotation(q, rate)[1]
    assert angle == pytest.approx(0.15, abs=1e-15)
    exact = dataclasses.replace(CFG, wrist_rotation_rad=angle)
    assert lb.wrist_motion(start, q, rate, config=exact) == STATIONARY  # angle == threshold
    q_over = start.copy()
    q_over[30:, 3:] = _rot_z(0.15 + 1e-9)
    q_under = start.copy()
    q_under[30:, 3:] = _rot_z(0.15 - 1e-9)
    assert lb.wrist_motion(start, q_over, rate) == RIGHT_ONLY
    assert lb.wrist_motion(start, q_under, rate) == STATIONARY


def test_only_the_final_500_ms_counts() -> None:
    rate = 90.0  # 45 intervals: rows 44 and 89 of 90
    moved_early = _still(90)
    moved_early[:44, :3] = [0.5, 0.5, 0.5]  # large motion, but it ended before the final 500 ms
    moved_early[:44, 3:] = _rot_z(2.0)
    assert lb.wrist_displacement_rotation(moved_early, rate) == (0.0, 0.0)
    moved_late = _still(90)
    moved_late[89, 2] = 0.03
    assert lb.wrist_motion(moved_early, moved_late, rate) == RIGHT_ONLY


def test_rotation_angle_double_cover_and_normalization() -> None:
    q = np.array(_rot_z(0.4))
    assert lb.quat_angle(q, -q) == pytest.approx(0.0, abs=1e-12)  # q and -q are the same rotation
    assert lb.quat_angle(q, 3.0 * np.array(_rot_z(1.0))) == pytest.approx(0.6, abs=1e-12)
    assert lb.quat_angle(np.array(_rot_z(3.0)), np.array(_rot_z(-3.0))) == pytest.approx(2 * math.pi - 6.0)
    with pytest.raises(LabelError, match="zero-norm"):
        lb.quat_angle(np.zeros(4), q)


def test_wrist_input_errors() -> None:
    with pytest.raises(LabelError, match=r"shape \(N, 7\).*got \(60, 6\)"):
        lb.wrist_motion(np.zeros((60, 6)), _still(), 60.0)
    with pytest.raises(LabelError, match="need at least 31"):
        lb.wrist_motion(_still(30), _still(30), 60.0)
    bad = _still()
    bad[5, 1] = np.nan
    with pytest.raises(LabelError, match=r"NaN or inf \(row 5\)"):
        lb.wrist_motion(_still(), bad, 60.0)
    with pytest.raises(LabelError, match="rate_hz must be a positive"):
        lb.wrist_motion(_still(), _still(), -1.0)
