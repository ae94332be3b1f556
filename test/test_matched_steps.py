"""models/runs/matched_steps.py: the matched-step online-probe table is computed from metrics.jsonl."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "models" / "runs" / "matched_steps.py"


def _load():
    spec = importlib.util.spec_from_file_location("matched_steps", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write_run(root: Path, name: str, phase_at, control: float) -> None:
    run = root / name
    run.mkdir()
    lines = [json.dumps({"step": 1, "loss": 1.0})]
    for step in range(0, 9):
        lines.append(json.dumps({"event": "online_probe", "step": step, "epoch": step / 4,
                                 "probe_phase": phase_at(step), "probe_contact": 0.5,
                                 "probe_phase_random_init": control, "probe_contact_random_init": 0.5}))
    # a resumed run logs its first probe point again: the last record of a step wins
    lines.append(json.dumps({"event": "online_probe", "step": 8, "epoch": 2.0, "probe_phase": phase_at(8) + 0.1,
                             "probe_contact": 0.5, "probe_phase_random_init": control,
                             "probe_contact_random_init": 0.5}))
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def test_table_means_each_step_range_and_gains_over_own_control(tmp_path):
    ms = _load()
    _write_run(tmp_path, "a", lambda s: 0.5 + 0.01 * s, control=0.4)
    _write_run(tmp_path, "b", lambda s: 0.5, control=0.45)
    assert ms.step_ranges(8) == [(0, 2), (2, 4), (4, 6), (6, 8)]
    assert ms.main(["a", "b"], root=tmp_path) == 0
    text = (tmp_path / "matched_steps.md").read_text()
    # range (6, 8]: steps 7 and 8 -> a = mean(0.57, 0.68 (the re-logged step 8)) = 0.625, b = 0.5 and 0.6
    assert "| 7-8 (1.8-2.0) | 0.625 | 0.550 | +0.075 |" in text
    assert "| 1-2 (0.2-0.5) | 0.515 | 0.500 | +0.015 |" in text  # step 0 (untrained) is left out
    assert "| random-init control | 0.400 | 0.450 |" in text
    assert "a +0.225, b +0.100" in text
    assert (tmp_path / "matched_steps.png").stat().st_size > 0


def test_one_run_is_refused(tmp_path):
    ms = _load()
    _write_run(tmp_path, "a", lambda s: 0.5, control=0.4)
    with pytest.raises(SystemExit, match="need two runs"):
        ms.main(["a"], root=tmp_path)
