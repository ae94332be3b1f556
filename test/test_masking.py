"""Functional masking: one primary group over the whole window, independent distractors, guard."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from biview_touch_ros.core.layout import HandLayout
from biview_touch_ros.model.masking import FunctionalMask, group_weight_vector, sample_functional_mask

P = 12


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _small_layout(groups: dict[str, list[str]]) -> HandLayout:
    """Three regions of two taxels each."""
    return HandLayout.from_dict(
        {
            "name": "three_regions",
            "num_taxels": 6,
            "regions": [{"name": n, "taxels": f"{2 * i}-{2 * i + 1}"} for i, n in enumerate("abc")],
            "coordinates": [[float(i), 0.0] for i in range(6)],
            "functional_groups": groups,
        }
    )


def test_shapes_and_types(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 5, P, _gen(0))
    assert isinstance(fm, FunctionalMask)
    assert fm.primary.shape == fm.masked.shape == (5, P, layout.num_regions)
    assert fm.primary.dtype == fm.masked.dtype == torch.bool
    assert fm.group_index.shape == (5,) and fm.group_index.dtype == torch.int64
    assert fm.batch_size == 5


def test_primary_is_exactly_one_group_over_all_patches(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 400, P, _gen(1))
    groups = torch.from_numpy(layout.group_region_mask())  # (G, K)
    expected = groups[fm.group_index][:, None, :].expand(-1, P, -1)
    assert torch.equal(fm.primary, expected)
    # every drawn group id is valid and the primary is never empty
    assert int(fm.group_index.min()) >= 0 and int(fm.group_index.max()) < len(layout.functional_groups)
    assert bool(fm.primary.any(dim=(1, 2)).all())


def test_masked_contains_primary_and_distractors_cover_whole_window(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 400, P, _gen(2))
    assert bool((fm.masked | ~fm.primary).all())  # masked ⊇ primary
    assert torch.equal(fm.distractor, fm.masked & ~fm.primary)
    assert not bool((fm.distractor & fm.primary).any())
    # masks are constant along the patch axis: whole-window region masks
    assert torch.equal(fm.masked, fm.masked[:, :1].expand_as(fm.masked))
    assert torch.equal(fm.primary, fm.primary[:, :1].expand_as(fm.primary))
    # some windows do have distractors, some do not (p = 0.25 over ~9 free regions)
    has_distractor = fm.distractor.any(dim=(1, 2))
    assert 0 < int(has_distractor.sum()) < 400


def test_distractor_rate_matches_probability(layout: HandLayout) -> None:
    B = 6000
    fm = sample_functional_mask(layout, B, P, _gen(3), p_distractor=0.25)
    free = ~fm.primary[:, 0]  # (B, K) regions outside the primary group
    rate = float(fm.distractor[:, 0][free].float().mean())
    n = int(free.sum())
    sigma = (0.25 * 0.75 / n) ** 0.5
    assert abs(rate - 0.25) < 5 * sigma, (rate, sigma)
    fm10 = sample_functional_mask(layout, B, P, _gen(3), p_distractor=0.1)
    free10 = ~fm10.primary[:, 0]
    assert abs(float(fm10.distractor[:, 0][free10].float().mean()) - 0.1) < 0.01


def test_primary_groups_are_drawn_uniformly(layout: HandLayout) -> None:
    G = len(layout.functional_groups)
    fm = sample_functional_mask(layout, 23000, P, _gen(4))
    counts = torch.bincount(fm.group_index, minlength=G).double()
    expected = 23000 / G
    assert float((counts - expected).abs().max()) < 5 * (expected * (1 - 1 / G)) ** 0.5


def test_p_zero_masks_only_the_primary_group(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 200, P, _gen(5), p_distractor=0.0)
    assert torch.equal(fm.masked, fm.primary)


def test_guard_keeps_exactly_one_region_visible_when_everything_would_be_hidden(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 300, P, _gen(6), p_distractor=1.0)
    visible = ~fm.masked[:, 0]  # (B, K)
    assert torch.equal(visible.sum(dim=1), torch.ones(300, dtype=torch.long))
    # the visible region is never part of the primary group (the primary group is always hidden)
    assert not bool((visible & fm.primary[:, 0]).any())


def test_never_all_regions_hidden_over_many_draws(layout: HandLayout) -> None:
    for p in (0.25, 0.6, 0.9):
        fm = sample_functional_mask(layout, 2000, P, _gen(7), p_distractor=p)
        assert bool((~fm.masked[:, 0]).any(dim=1).all()), p


def test_guard_on_a_small_layout_releases_the_distractor() -> None:
    lay = _small_layout({"ab": ["a", "b"]})
    fm = sample_functional_mask(lay, 50, 3, _gen(8), p_distractor=1.0)
    expected = torch.tensor([True, True, False]).expand(50, 3, 3)
    assert torch.equal(fm.masked, expected) and torch.equal(fm.primary, expected)


def test_deterministic_for_a_seed(layout: HandLayout) -> None:
    a = sample_functional_mask(layout, 64, P, _gen(11))
    b = sample_functional_mask(layout, 64, P, _gen(11))
    c = sample_functional_mask(layout, 64, P, _gen(12))
    for x, y in ((a.primary, b.primary), (a.masked, b.masked), (a.group_index, b.group_index)):
        assert torch.equal(x, y)
    assert not (torch.equal(a.masked, c.masked) and torch.equal(a.group_index, c.group_index))
    # consecutive draws from one generator differ
    g = _gen(11)
    first, second = sample_functional_mask(layout, 64, P, g), sample_functional_mask(layout, 64, P, g)
    assert not torch.equal(first.group_index, second.group_index)


def test_group_weights_restrict_and_bias_the_primary_group(layout: HandLayout) -> None:
    names = layout.group_names
    fm = sample_functional_mask(layout, 500, P, _gen(13), group_weights={"thumb": 1.0, "index+middle": 3.0})
    drawn = {names[i] for i in fm.group_index.tolist()}
    assert drawn == {"thumb", "index+middle"}
    frac = float((fm.group_index == names.index("index+middle")).float().mean())
    assert 0.68 < frac < 0.82
    vec = [0.0] * len(names)
    vec[names.index("little")] = 1.0
    fm2 = sample_functional_mask(layout, 20, P, _gen(13), group_weights=vec)
    assert set(fm2.group_index.tolist()) == {names.index("little")}


def test_group_weight_vector_validation(layout: HandLayout) -> None:
    G = len(layout.functional_groups)
    assert torch.equal(group_weight_vector(layout, None), torch.ones(G, dtype=torch.float64))
    with pytest.raises(ValueError, match="unknown functional group"):
        group_weight_vector(layout, {"pinky": 1.0})
    with pytest.raises(ValueError, match="one per functional group"):
        group_weight_vector(layout, [1.0, 2.0])
    with pytest.raises(ValueError, match="finite and >= 0"):
        group_weight_vector(layout, [-1.0] + [1.0] * (len(layout.functional_groups) - 1))
    with pytest.raises(ValueError, match="all zero"):
        group_weight_vector(layout, np.zeros(len(layout.functional_groups)))


def test_bad_arguments_are_rejected(layout: HandLayout) -> None:
    with pytest.raises(ValueError, match="p_distractor"):
        sample_functional_mask(layout, 2, P, _gen(0), p_distractor=1.5)
    with pytest.raises(ValueError, match="batch"):
        sample_functional_mask(layout, 0, P, _gen(0))
    with pytest.raises(ValueError, match="num_patches"):
        sample_functional_mask(layout, 2, 0, _gen(0))
    with pytest.raises(TypeError, match="torch.Generator"):
        sample_functional_mask(layout, 2, P, 0)  # type: ignore[arg-type]


def test_a_group_covering_the_whole_hand_is_rejected() -> None:
    lay = _small_layout({"a": ["a"], "everything": ["a", "b", "c"]})
    with pytest.raises(ValueError, match=r"\['everything'\].*no visible target region"):
        sample_functional_mask(lay, 4, 3, _gen(0))


def test_to_moves_all_fields(layout: HandLayout) -> None:
    fm = sample_functional_mask(layout, 3, P, _gen(0)).to("cpu")
    assert fm.primary.device.type == fm.masked.device.type == fm.group_index.device.type == "cpu"
