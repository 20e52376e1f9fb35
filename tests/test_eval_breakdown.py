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
    assert eval_breakdown.main([_write(tmp_path, task="chop")]) == 2
    assert "for wipe, wipe_general, peel" in capsys.readouterr().err
    assert eval_breakdown.main([str(tmp_path / "absent.json")]) == 2


# peel: one episode of each outcome class, then a top grasp that gouged all it pressed
PEEL_EPISODE = {"asr_grasp": [0, 1, 1, 1, 1, 1], "peeled_fraction": [0.0, 0.0, 0.0, 0.2, 0.7, 0.0],
                "gouged_fraction": [0.0, 0.0, 0.5, 0.1, 0.0, 0.6], "score": [0.0, 0.0, 0.0, 0.23, 0.81, 0.0],
                "max_blade_force": [0.0, 1.0, 30.0, 12.0, 9.0, 40.0]}
# sorted keys, as metrics.json may hold them; the tables list the parts in STROKE_PARTS' order
PEEL_DIAGNOSTICS = {"gouge_s": [0.0, 0.0, 1.0, 0.3, 0.0, 1.5], "grasp_height": [None, 0.088, 0.065, 0.090, 0.113, 0.116],
                    "light_s": [0.0, 0.05, 0.3, 0.2, 0.1, 0.0], "off_line_s": [0.0, 0.0, 0.2, 0.0, 0.0, 0.1],
                    "peel_s": [0.0, 0.0, 0.0, 0.8, 2.0, 0.0], "slow_s": [0.0, 0.0, 0.0, 0.1, 0.0, 0.0]}


def test_peel_outcomes_stroke_seconds_and_height_bins(tmp_path, capsys):
    path = tmp_path / "peel.json"
    path.write_text(json.dumps({"task": "peel", "policy": "foar", "train_step": 7, "per_episode": PEEL_EPISODE,
                                "per_episode_diagnostics": PEEL_DIAGNOSTICS}))
    out = str(tmp_path / "b.json")
    assert eval_breakdown.main([str(path), "--out", out]) == 0
    result = json.load(open(out))[str(path)]
    assert result["outcomes"] == {"no_grasp": 1, "no_stroke": 1, "nothing_peeled": 2, "peeled_some": 1,
                                  "peeled_half": 1}
    nothing = result["by_outcome"][2]
    assert nothing["seconds"] == pytest.approx({"peel": 0.0, "light": 0.15, "slow": 0.0, "gouge": 1.25,
                                                "off_line": 0.15})
    assert nothing["gouged_fraction"] == pytest.approx(0.55) and nothing["max_blade_force"] == pytest.approx(35.0)
    rows = {r["bin"]: r for r in result["grasp_height"]}  # lifted episodes only: the first never lifted
    assert (rows["bottom"]["episodes"], rows["middle"]["episodes"], rows["top"]["episodes"]) == (1, 2, 2)
    assert rows["top"]["peeled_fraction"] == pytest.approx(0.35) and rows["top"]["height_median_mm"] == pytest.approx(114.5)
    assert rows["middle"]["seconds"]["peel"] == pytest.approx(0.4)
    text = capsys.readouterr().out
    assert "| nothing_peeled | 2 | 0.000 | 0.550 | 0.000 | 35.0 N | 0.00 | 0.15 | 0.00 | 1.25 | 0.15 |" in text


def test_the_stroke_parts_are_the_tasks():
    from foarjax.sim.tasks.peel import STROKE_PARTS

    assert eval_breakdown.STROKE_PARTS == STROKE_PARTS
