"""HandLayout: the shipped file loads, and every validation rule names the problem."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.resources import config_path


@pytest.fixture(scope="module")
def doc() -> dict:
    return yaml.safe_load(config_path("hand_layout.yaml").read_text())


def test_default_layout_matches_design() -> None:
    lay = HandLayout.default()
    assert lay.num_taxels == 290
    assert lay.num_regions == 11
    assert lay.region_of_taxel.shape == (290,)
    assert lay.coordinates.shape == (290, 2)
    assert lay.region_centroids.shape == (11, 2)
    assert [k for k in lay.region_kinds].count("finger") == 5
    assert [k for k in lay.region_kinds].count("palm") == 6
    assert lay.region_sizes().sum() == 290 and lay.region_sizes().min() > 0
    # centroids are the mean of the region's taxel coordinates
    for k in range(lay.num_regions):
        np.testing.assert_allclose(lay.region_centroids[k], lay.coordinates[lay.taxels_of_region(k)].mean(0), atol=1e-6)
    # the seed's primary group families are present
    g = lay.functional_groups
    names = lay.region_names
    for finger in names[:5]:
        assert g[finger] == (names.index(finger),)
    assert g["thumb+proximal_thenar"] == (names.index("thumb"), names.index("proximal_thenar"))
    assert g["index+middle"] == (1, 2)
    assert lay.group_region_mask().shape == (len(g), 11)
    # thumb is on the radial (negative x) side, fingers distal of the palm
    assert lay.region_centroids[names.index("thumb"), 0] < lay.region_centroids[names.index("little"), 0]
    assert lay.region_centroids[names.index("middle"), 1] > lay.region_centroids[names.index("distal_central"), 1]


def test_fingerprint_is_stable_and_sensitive(doc: dict) -> None:
    a = HandLayout.from_dict(doc)
    assert a.fingerprint() == HandLayout.from_dict(copy.deepcopy(doc)).fingerprint()
    d2 = copy.deepcopy(doc)
    d2["coordinates"][0] = [d2["coordinates"][0][0] + 0.001, d2["coordinates"][0][1]]
    assert HandLayout.from_dict(d2).fingerprint() != a.fingerprint()


def _expect(doc: dict, match: str) -> None:
    with pytest.raises(LayoutError, match=match):
        HandLayout.from_dict(doc)


def test_taxel_in_two_regions(doc: dict) -> None:
    d = copy.deepcopy(doc)
    d["regions"][1]["taxels"] = "25-53"  # taxel 25 is the thumb's last
    _expect(d, r"taxel 25 is in both 'thumb' and 'index'")


def test_taxel_in_no_region(doc: dict) -> None:
    d = copy.deepcopy(doc)
    d["regions"][0]["taxels"] = "0-24"
    _expect(d, r"1 taxel\(s\) belong to no region, e\.g\. \[25\]")


def test_empty_region(doc: dict) -> None:
    d = copy.deepcopy(doc)
    d["regions"][0]["taxels"] = []
    _expect(d, r"region 'thumb' is empty")


def test_group_references_unknown_region(doc: dict) -> None:
    d = copy.deepcopy(doc)
    d["functional_groups"]["thumb"] = ["pinky"]
    _expect(d, r"functional group 'thumb' references unknown region 'pinky'")


def test_bad_coordinates_and_ranges(doc: dict) -> None:
    d = copy.deepcopy(doc)
    d["coordinates"] = d["coordinates"][:-1]
    _expect(d, r"coordinates must be 290x2")
    d = copy.deepcopy(doc)
    d["regions"][0]["taxels"] = "0-400"
    _expect(d, r"taxel 290 out of range 0\.\.289")
    d = copy.deepcopy(doc)
    del d["functional_groups"]
    _expect(d, r"missing required key 'functional_groups'")


def test_bad_files(tmp_path) -> None:
    with pytest.raises(LayoutError, match="not found"):
        HandLayout.from_file(tmp_path / "nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("regions: [unclosed")
    with pytest.raises(LayoutError, match="not valid YAML"):
        HandLayout.from_file(p)


def test_small_custom_glove(tmp_path) -> None:
    """A different glove is just a different file: nothing hard-codes 290 or 11."""
    doc = {
        "name": "toy",
        "num_taxels": 6,
        "regions": [{"name": "a", "kind": "finger", "taxels": [0, 1]}, {"name": "b", "taxels": "2-5"}],
        "coordinates": [[0, 0], [0, 1], [1, 0], [1, 1], [2, 0], [2, 1]],
        "functional_groups": {"a": ["a"], "ab": ["a", "b"]},
    }
    p = tmp_path / "toy.yaml"
    p.write_text(yaml.safe_dump(doc))
    lay = HandLayout.from_file(p)
    assert lay.num_taxels == 6 and lay.num_regions == 2
    np.testing.assert_allclose(lay.region_centroids[1], [1.5, 0.5])
