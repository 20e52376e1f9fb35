"""experiments/eval_breakdown.py: outcome classes and grasp-height bins on hand-built metrics.json files."""

import importlib.util
import json
import os

import pytest

_PATH = os.path.join(os.path.dirname(__file__), "..", "experiments", "eval_breakdown.py")
_spec = importlib.util.spec_from_file_location("eval_breakdown", _PATH)
eval_breakdown = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(eval_breakdown)

# one episode of each outcome class, then a lifted top grasp that wiped and stopped
PER_EPISODE = {"asr_grasp": [0, 0, 1, 1, 1, 1], "asr_wipe": [0, 0, 0, 1, 1, 1],
               "protective_stop": [1, 0, 0, 1, 0, 1], "erased_fraction": [0.0, 0.0, 0.05, 0.4, 0.97, 0.3],
               "score": [0.0, 0.0, 0.0, 0.5, 1.0, 0.5]}
HEIGHTS = [0.052, None, 0.041, 0.069, 0.055, 0.066]  # the first closed on the handle, never lifted


def _write(tmp_path, **extra):
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps(dict({"task": "wipe", "policy": "foar", "train_step": 7, "per_episode": PER_EPISODE,
                                     "per_episode_diagnostics": {"grasp_height": HEIGHTS}}, **extra)))
    return str(path)


def test_outcomes_and_height_bins(tmp_path, capsys):
    out = str(tmp_path / "b.json")
    assert eval_breakdown.main([_write(tmp_path), "--out", out]) == 0
    result = json.load(open(out))[_write(tmp_path)]
    assert result["outcomes"] == {"stop_before_grasp": 1, "no_grasp": 1, "grasped_no_wipe": 1,
                                  "wiped_then_stop": 2, "wiped_no_stop": 1}
    rows = {r["bin"]: r for r in result["grasp_height"]}
    assert (rows["bottom"]["episodes"], rows["bottom"]["lifted"], rows["bottom"]["stop_after_lift"]) == (1, 1, 0)
    assert (rows["middle"]["episodes"], rows["middle"]["lifted"], rows["middle"]["stop_after_lift"]) == (2, 1, 0)
    assert (rows["top"]["episodes"], rows["top"]["lifted"], rows["top"]["stop_after_lift"]) == (2, 2, 2)
    assert rows["top"]["erased_fraction"] == pytest.approx(0.35) and rows["top"]["height_median_mm"] == pytest.approx(67.5)
    assert "| wiped_then_stop | 2 | 33.3% |" in capsys.readouterr().out


def test_other_tasks_and_missing_fields_are_rejected(tmp_path, capsys):
    assert eval_breakdown.main([_write(tmp_path, task="peel")]) == 2
    assert "for wipe" in capsys.readouterr().err
    assert eval_breakdown.main([str(tmp_path / "absent.json")]) == 2
