"""``biview-touch layout``: grid spec / CSV -> a valid hand_layout.yaml (+ PNG); every error names its problem.

Also: the default functional-group rule reproduces the shipped layout's 23 groups, and the two
shipped example layouts (``config/layouts/``) load, are what their inputs build, and carry a tiny
model through a forward pass and a masked pretraining loss.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from biview_touch_ros.cli import main as cli_main
from biview_touch_ros.core.layout import HandLayout, LayoutError
from biview_touch_ros.core.layout_builder import (
    GridSpec,
    build_from_csv,
    build_from_grid,
    default_functional_groups,
    infer_kind,
    plot_layout,
    write_layout,
)
from biview_touch_ros.core.resources import config_path
from biview_touch_ros.core.schema import ConfigError

# a toy right glove, palm view, fingertips at row 0: thumb on the right of the picture
PICTURE = [
    "L.R.M.I...",
    "L.R.M.I...",
    "L.R.M.I.T.",
    "uuucccrrT.",
    "hhhppptt..",
]
SYMBOLS = {"thumb": "T", "index": "I", "middle": "M", "ring": "R", "little": "L", "distal_radial": "r",
           "distal_central": "c", "distal_ulnar": "u", "proximal_thenar": "t", "proximal_central": "p",
           "proximal_hypothenar": "h"}


def _spec(**over) -> dict:
    doc = {"name": "toy_grid", "rows": 5, "cols": 10, "pitch_m": 0.01, "hand": "right", "picture": list(PICTURE),
           "regions": {n: {"symbol": s} for n, s in SYMBOLS.items()}}
    doc.update(over)
    return doc


def _write_spec(tmp_path: Path, doc: dict, name: str = "spec.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def _grid_error(tmp_path: Path, doc: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_from_grid(_write_spec(tmp_path, doc))


CSV = """# a toy glove
index,x_m,y_m,region
0,0.03,0.05,thumb
1,0.02,0.09,index
2,0.0,0.10,middle
3,-0.02,0.09,ring
4,0.02,0.03,palm_radial
5,-0.02,0.03,palm_ulnar
6,0.02,0.10,index
"""


def _write_csv(tmp_path: Path, text: str, name: str = "pads.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _csv_error(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(LayoutError, match=match):
        build_from_csv(_write_csv(tmp_path, text))


# ---------------------------------------------------------------------------------------- grid
def test_grid_spec_builds_a_valid_mirrored_layout(tmp_path: Path) -> None:
    built = build_from_grid(_write_spec(tmp_path, _spec()))
    lay = built.layout
    n = sum(ch != "." for row in PICTURE for ch in row)
    assert lay.num_taxels == n == 30 and lay.num_regions == 11 and lay.name == "toy_grid"
    assert list(lay.region_names) == list(SYMBOLS)
    assert lay.region_kinds.count("finger") == 5
    # taxel order: active cells row by row; taxel 0 is cell [0, 0] (little), taxel 1 cell [0, 2] (ring)
    assert built.cells[:3].tolist() == [[0, 0], [0, 2], [0, 4]]
    assert lay.region_names[lay.region_of_taxel[0]] == "little"
    # mirrored: the right glove's thumb (right of the picture) is at -x, the little finger at +x
    names = lay.region_names
    assert lay.region_centroids[names.index("thumb"), 0] < 0 < lay.region_centroids[names.index("little"), 0]
    # fingers toward +y; proximal palm row at y = 0; x centred on the extent
    assert lay.region_centroids[names.index("middle"), 1] > lay.region_centroids[names.index("distal_central"), 1]
    assert lay.coordinates[:, 1].min() == 0.0
    assert lay.coordinates[:, 0].min() == pytest.approx(-lay.coordinates[:, 0].max())
    # pitch: neighbouring cells of one row are pitch_m apart
    np.testing.assert_allclose(np.diff(np.sort(lay.coordinates[lay.taxels_of_region(names.index("distal_ulnar")), 0])),
                               0.01, atol=1e-6)
    for k in range(lay.num_regions):
        np.testing.assert_allclose(lay.region_centroids[k], lay.coordinates[lay.taxels_of_region(k)].mean(0),
                                   atol=2e-6)
    # the shipped layout's group families
    g = lay.functional_groups
    assert g["thumb"] == (names.index("thumb"),)
    assert "thumb+index" in g and "ring+little" in g and "distal_central+proximal_central" in g
    assert "thumb+proximal_thenar" in g
    assert all(0 < len(ids) < lay.num_regions for ids in g.values())


def test_grid_written_file_loads_back_identically(tmp_path: Path) -> None:
    built = build_from_grid(_write_spec(tmp_path, _spec()))
    out, png = write_layout(built, tmp_path / "out" / "hand_layout.yaml", tmp_path / "out" / "hand_layout.png")
    back = HandLayout.from_file(out)
    assert back.fingerprint() == built.layout.fingerprint()
    np.testing.assert_allclose(back.region_centroids, built.layout.region_centroids, atol=1e-6)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    assert sorted(p.name for p in out.parent.iterdir()) == ["hand_layout.png", "hand_layout.yaml"]  # no temp files


def test_grid_blocks_wiring_and_orientation(tmp_path: Path) -> None:
    """Blocks instead of a picture, col_major / index_map wiring, back view and rotated pictures."""
    blocks = _spec(picture=None, active=[{"rows": [0, 3], "cols": [0, 3]}],
                   regions={"index": {"cells": [{"rows": [0, 1], "cols": [0, 3]}]},
                            "palm": {"picture": [".........."] * 2 + ["####......"] * 2 + [".........."]}})
    del blocks["picture"]
    lay = build_from_grid(_write_spec(tmp_path, blocks)).layout
    assert lay.num_taxels == 16 and lay.region_kinds == ("finger", "palm")
    assert lay.region_of_taxel.tolist() == [0] * 8 + [1] * 8
    # no 'active': the union of the regions; a block may overshoot the grid's active cells
    no_active = {k: v for k, v in blocks.items() if k != "active"}
    assert build_from_grid(_write_spec(tmp_path, no_active)).layout.fingerprint() == lay.fingerprint()
    overshoot = copy.deepcopy(blocks)
    overshoot["regions"]["index"]["cells"] = [{"rows": [0, 1], "cols": [0, 9]}]
    assert build_from_grid(_write_spec(tmp_path, overshoot)).layout.fingerprint() == lay.fingerprint()
    # col_major: taxel 1 is cell [1, 0]
    col = build_from_grid(_write_spec(tmp_path, dict(blocks, order="col_major")))
    assert col.cells[:2].tolist() == [[0, 0], [1, 0]]
    # index_map: an explicit wiring (here: reversed row-major)
    imap = [[15 - (4 * r + c) for c in range(4)] + [-1] * 6 for r in range(4)] + [[-1] * 10]
    wired = build_from_grid(_write_spec(tmp_path, dict(blocks, index_map=imap)))
    assert wired.cells[0].tolist() == [3, 3] and wired.cells[-1].tolist() == [0, 0]
    # a right hand seen from the palm == a left hand seen from the back (same canonical coordinates)
    a = build_from_grid(_write_spec(tmp_path, _spec()))
    b = build_from_grid(_write_spec(tmp_path, _spec(hand="left", view="back")))
    assert a.layout.fingerprint() == b.layout.fingerprint()
    # the same picture rotated by 180 degrees with fingers_toward: bottom gives the same geometry
    rot = _spec(picture=[row[::-1] for row in PICTURE[::-1]], fingers_toward="bottom")
    c = build_from_grid(_write_spec(tmp_path, rot))
    np.testing.assert_allclose(np.sort(c.layout.coordinates, axis=0), np.sort(a.layout.coordinates, axis=0),
                               atol=1e-9)
    np.testing.assert_allclose(c.layout.region_centroids, a.layout.region_centroids, atol=1e-6)


def test_grid_errors_name_the_problem(tmp_path: Path) -> None:
    # bad mask shape: row count, row length, a block outside the grid
    _grid_error(tmp_path, _spec(picture=PICTURE[:4]),
                r"spec\.yaml: picture: expected 5 picture rows \(rows: 5\), got 4")
    bad = copy.deepcopy(PICTURE)
    bad[2] = bad[2][:-1]
    _grid_error(tmp_path, _spec(picture=bad), r"picture\[2\]: expected 10 characters \(cols: 10\), got 9")
    blocks = _spec(regions={"a": {"cells": [{"rows": [0, 5], "cols": 1}]}, "b": {"cells": [{"rows": 0, "cols": 2}]}})
    del blocks["picture"]
    _grid_error(tmp_path, blocks, r"regions\.a\.cells\[0\]\.rows: \[0, 5\] lies outside the grid \(expected indices"
                                  r" in 0\.\.4")
    # unknown region: a symbol no region declares, a group naming an unknown region
    bad = copy.deepcopy(PICTURE)
    bad[4] = "hhhpppttX."
    _grid_error(tmp_path, _spec(picture=bad), r"picture\[4\]: unknown region symbol 'X' at column 8")
    _grid_error(tmp_path, _spec(functional_groups={"pinch": ["thumb", "pinky"]}),
                r"functional_groups\.pinch\[1\]: unknown region 'pinky' \(known: thumb, index")
    # empty region: its symbol appears nowhere
    regions = {n: {"symbol": s} for n, s in SYMBOLS.items()}
    regions["wrist"] = {"symbol": "w"}
    _grid_error(tmp_path, _spec(regions=regions), r"regions\.wrist: region 'wrist' is empty")
    # unknown key, at the top level and in a region
    _grid_error(tmp_path, _spec(colums=10), r"spec\.yaml: top level: unknown key\(s\) \['colums'\]")
    regions = {n: {"symbol": s} for n, s in SYMBOLS.items()}
    regions["thumb"]["knd"] = "finger"
    _grid_error(tmp_path, _spec(regions=regions), r"regions\.thumb: unknown key\(s\) \['knd'\]")
    # wrong types / bounds and other cross-field rules
    _grid_error(tmp_path, _spec(pitch_m=0), r"pitch_m: value 0\.0 out of bounds, expected a value in \(0, 0\.1\]")
    _grid_error(tmp_path, _spec(hand="both"), r"hand: expected one of \['left', 'right'\], got 'both'")
    regions = {n: {"symbol": s} for n, s in SYMBOLS.items()}
    regions["ring"] = {"symbol": "R", "cells": [{"rows": 0, "cols": 0}]}
    _grid_error(tmp_path, _spec(regions=regions), r"regions\.ring: expected exactly one of symbol, cells, picture")
    overlap = {"a": {"cells": [{"rows": [0, 1], "cols": [0, 1]}]}, "b": {"cells": [{"rows": 1, "cols": [0, 3]}]}}
    doc = _spec(regions=overlap)
    del doc["picture"]
    _grid_error(tmp_path, doc, r"regions\.b: cell \[1, 0\] is also in region 'a'")
    doc = _spec(regions={"a": {"cells": [{"rows": 0, "cols": 0}]}, "b": {"cells": [{"rows": 1, "cols": 0}]}},
                active=[{"rows": [0, 2], "cols": 0}])
    del doc["picture"]
    _grid_error(tmp_path, doc, r"regions: 1 active cell\(s\) belong to no region, e\.g\. \[2, 0\]")
    _grid_error(tmp_path, _spec(regions={"a": {"symbol": "L"}}), r"regions: expected at least 2 regions")
    imap = [[0] * 10 for _ in range(5)]
    _grid_error(tmp_path, _spec(index_map=imap), r"index_map\[0\]\[1\]: 0 at a cell that is not active")
    _grid_error(tmp_path, _spec(functional_groups={"all": list(SYMBOLS)}), r"functional_groups\.all: covers every")


def test_grid_spec_is_a_settings_table() -> None:
    spec = GridSpec.from_dict(_spec(), "inline")
    assert spec.rows == 5 and spec.view == "palm" and spec.fingers_toward == "top" and spec.order is None
    assert GridSpec.from_dict(spec.to_dict(), "again") == spec
    with pytest.raises(ConfigError, match=r"inline: rows: missing required key"):
        GridSpec.from_dict({k: v for k, v in _spec().items() if k != "rows"}, "inline")


# ---------------------------------------------------------------------------------------- CSV
def test_csv_builds_a_valid_layout(tmp_path: Path) -> None:
    built = build_from_csv(_write_csv(tmp_path, CSV), hand="right")
    lay = built.layout
    assert lay.num_taxels == 7 and lay.name == "pads"
    assert lay.region_names == ("thumb", "index", "middle", "ring", "palm_radial", "palm_ulnar")  # first-row order
    assert lay.region_kinds == ("finger",) * 4 + ("palm",) * 2
    assert lay.region_of_taxel.tolist() == [0, 1, 2, 3, 4, 5, 1]
    # right hand mirrored: the thumb (x = +0.03 in the file) is at -x; recentred: x extent symmetric, min y 0
    assert lay.coordinates[0, 0] < 0 and lay.coordinates[:, 1].min() == 0.0
    np.testing.assert_allclose(lay.coordinates[0], [-0.03 + 0.005, 0.02], atol=1e-9)
    np.testing.assert_allclose(lay.region_centroids[1], lay.coordinates[[1, 6]].mean(0), atol=1e-6)
    left = build_from_csv(_write_csv(tmp_path, CSV), hand="left", keep_origin=True).layout
    np.testing.assert_allclose(left.coordinates[0], [0.03, 0.05], atol=1e-9)
    # rows in any order, a kind column, blank and comment lines
    rows = CSV.strip().splitlines()
    text = "\n".join([rows[1] + ",kind", *(r + "," for r in reversed(rows[2:]))]) + "\n\n# end\n"
    text = text.replace("palm_ulnar,", "palm_ulnar,palm").replace("ring,", "ring,finger")
    again = build_from_csv(_write_csv(tmp_path, text), hand="right").layout
    assert again.fingerprint() != lay.fingerprint()  # region order follows the file
    assert sorted(again.region_names) == sorted(lay.region_names)
    g = lay.functional_groups
    assert "thumb+index" in g and "palm_radial+palm_ulnar" not in g  # palm regions side by side: no pair
    out, png = write_layout(built, tmp_path / "pads.yaml", tmp_path / "pads.png")
    assert HandLayout.from_file(out).fingerprint() == lay.fingerprint() and png.stat().st_size > 1000


def test_csv_errors_name_line_and_column(tmp_path: Path) -> None:
    _csv_error(tmp_path, CSV + "1,0.01,0.02,index\n", r"pads\.csv: line 10, column 'index': taxel index 1 is repeated"
                                                      r" \(already on line 4")
    _csv_error(tmp_path, CSV.replace("0.0,0.10,middle", "0.0,0.1O,middle"),
               r"line 5, column 'y_m': expected a finite number \(metres\), got '0\.1O'")
    _csv_error(tmp_path, CSV.replace("3,-0.02", "three,-0.02"),
               r"line 6, column 'index': expected a non-negative integer taxel index, got 'three'")
    _csv_error(tmp_path, CSV.replace("0.02,0.03,palm_radial", "20,30,palm_radial"),
               r"line 7, column 'x_m': 20 m is not a position on a hand")
    _csv_error(tmp_path, CSV.replace("index,x_m,y_m,region", "0,0.01,0.01,thumb"),
               r"line 2: unknown column '0' in the header \(a header row is required")
    _csv_error(tmp_path, CSV.replace("index,x_m,y_m,region", "index,x,y,region"), r"line 2: unknown column 'x'")
    _csv_error(tmp_path, CSV.replace("index,x_m,y_m,region", "index,x_m,region"),
               r"line 2: header lacks column\(s\) y_m")
    _csv_error(tmp_path, CSV.replace("2,0.0,0.10,middle", "2,0.0,0.10"), r"line 5: expected 4 comma-separated values")
    _csv_error(tmp_path, CSV.replace("6,0.02", "9,0.02"), r"indices must be 0\.\.6, each once; missing \[6\]")
    _csv_error(tmp_path, CSV.replace("6,0.02,0.10", "6,0.02,0.09"), r"line 9, columns 'x_m', 'y_m': position")
    _csv_error(tmp_path, CSV.replace("palm_ulnar", "palm ulnar"), r"line 8, column 'region': region name 'palm ulnar'")
    one = "index,x_m,y_m,region\n0,0,0,palm\n1,0.01,0,palm\n"
    _csv_error(tmp_path, one, r"at least 2 regions")
    _csv_error(tmp_path, "", r"empty file")


# ---------------------------------------------------------------------------------------- CLI
def test_cli_builds_and_refuses(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = _write_spec(tmp_path, _spec())
    out = tmp_path / "hand_layout.yaml"
    assert cli_main(["layout", "--grid", str(spec), "--out", str(out), "--name", "toy"]) == 0
    assert HandLayout.from_file(out).name == "toy" and out.with_suffix(".png").stat().st_size > 1000
    assert "30 taxels, 11 regions" in capsys.readouterr().out
    csv_p = _write_csv(tmp_path, CSV)
    png = tmp_path / "pic.png"
    assert cli_main(["layout", "--csv", str(csv_p), "--hand", "right", "--out", str(tmp_path / "p.yaml"),
                     "--png", str(png)]) == 0
    assert png.stat().st_size > 1000
    # errors: exit code 2, the message names the problem, nothing written
    bad = _write_csv(tmp_path, CSV.replace("0.0,0.10,middle", "0.0,abc,middle"), "bad.csv")
    before = sorted(p.name for p in tmp_path.iterdir())
    assert cli_main(["layout", "--csv", str(bad), "--out", str(tmp_path / "bad.yaml")]) == 2
    assert "line 5, column 'y_m'" in capsys.readouterr().err
    bad_spec = _write_spec(tmp_path, _spec(rows=6), "bad_spec.yaml")
    before.append("bad_spec.yaml")
    assert cli_main(["layout", "--grid", str(bad_spec), "--out", str(tmp_path / "bad.yaml")]) == 2
    assert "picture: expected 6 picture rows" in capsys.readouterr().err
    assert cli_main(["layout", "--grid", str(spec), "--hand", "left", "--out", str(tmp_path / "bad.yaml")]) == 2
    assert cli_main(["layout", "--grid", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "bad.yaml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before)


# ---------------------------------------------------------------------------------------- rules
def test_default_groups_reproduce_the_shipped_layout(layout: HandLayout) -> None:
    got = default_functional_groups(layout.region_names, layout.region_kinds, layout.region_centroids)
    want = {g: [layout.region_names[i] for i in ids] for g, ids in layout.functional_groups.items()}
    assert list(got.items()) == list(want.items())
    with pytest.raises(LayoutError, match="at least 2 regions"):
        default_functional_groups(["palm"], ["palm"], np.zeros((1, 2)))
    # two regions: the pair would cover the hand, so only the singles remain
    assert default_functional_groups(["index", "palm"], ["finger", "palm"], np.array([[0, 1.0], [0, 0]])) == {
        "index": ["index"], "palm": ["palm"]}


def test_infer_kind() -> None:
    assert [infer_kind(n) for n in ("thumb", "index_tip", "Little", "pinky-distal", "finger3", "distal_radial",
                                    "palm_ring", "proximal_thenar")] == ["finger"] * 5 + ["palm"] * 3


# ---------------------------------------------------------------------------------------- shipped examples
@pytest.mark.parametrize(("name", "taxels"), [("grid_32x32_548", 548), ("pads_20", 20)])
def test_shipped_examples_load_and_match_their_inputs(name: str, taxels: int, tmp_path: Path) -> None:
    lay = HandLayout.from_file(config_path(f"layouts/{name}.yaml"))
    assert lay.num_taxels == taxels and lay.num_regions == 11 and len(lay.functional_groups) == 23
    assert lay.region_sizes().min() >= 1
    if name.startswith("grid"):
        built = build_from_grid(config_path("layouts/grid_32x32.spec.yaml"))
        assert len(built.cells) == 548 and built.cells.max() <= 31
    else:
        built = build_from_csv(config_path("layouts/pads_20.csv"), hand="right")
    assert built.layout.fingerprint() == lay.fingerprint(), "rebuild the shipped example (see its header)"
    names = lay.region_names
    assert lay.region_centroids[names.index("thumb"), 0] < lay.region_centroids[names.index("little"), 0]
    png = config_path(f"layouts/{name}.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_layout(lay, tmp_path / "again.png").stat().st_size > 1000


@pytest.mark.parametrize("name", ["grid_32x32_548", "pads_20"])
def test_tiny_model_runs_on_shipped_examples(name: str, tiny) -> None:
    import torch

    from biview_touch_ros.model import BiViewTouch
    from biview_touch_ros.model.losses import ObjectiveConfig
    from biview_touch_ros.model.masking import sample_functional_mask
    from biview_touch_ros.model.teacher import EMATeacher
    from biview_touch_ros.train.step import PretrainStep, random_derangements

    lay = HandLayout.from_file(config_path(f"layouts/{name}.yaml"))
    torch.manual_seed(0)
    model = BiViewTouch(tiny, lay)
    B, T, C, P, K = 2, tiny.window, lay.num_taxels, tiny.num_patches, lay.num_regions
    g = torch.Generator().manual_seed(0)
    left, right = torch.randn(B, T, C, generator=g), torch.randn(B, T, C, generator=g)
    model.eval()
    with torch.no_grad():
        r_l, r_r = model(left, right)
    assert r_l.shape == r_r.shape == (B, P, K, tiny.d_d) and torch.isfinite(r_l).all()
    # every functional group can be drawn as the primary mask (none covers the hand)
    masks = sample_functional_mask(lay, 64, P, torch.Generator().manual_seed(1))
    assert masks.primary.any(dim=(1, 2)).all() and not masks.masked.all(dim=(1, 2)).any()
    assert set(masks.group_index.tolist()) <= set(range(len(lay.functional_groups)))
    # one masked pretraining loss with all three branches, and its gradient
    model.train()
    objective = ObjectiveConfig.load()
    step = PretrainStep(model, objective, use_sync=True, use_layout=True)
    teacher = EMATeacher(model.encoder, tiny.d_e, tiny.d_d, total_steps=10)
    m = sample_functional_mask(lay, B, P, torch.Generator().manual_seed(2), objective.p_distractor)
    z_t = teacher.targets(left)
    out = step(left, right, torch.roll(right, 7, dims=1), torch.tensor([0, 1]), m.masked, m.primary, z_t,
               random_derangements(B, K, torch.Generator().manual_seed(3)))
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_builder_imports_neither_ros_nor_torch() -> None:
    import subprocess
    import sys

    code = ("import sys, biview_touch_ros.core.layout_builder\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'torch', 'sensor_msgs'))\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
