"""experiments/peel_anatomy.py: the coordinate along the cucumber, the stroke's motion classes, the outcome rows,
bad input."""

import importlib.util
import os

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("peel_anatomy", os.path.join(REPO, "experiments", "peel_anatomy.py"))
anatomy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(anatomy)


def test_axial_is_the_projection_on_each_episodes_axis():
    points = np.array([[[1.0, 2.0, 0.5], [0.0, 0.0, 0.0]], [[1.0, 2.0, 0.5], [3.0, 1.0, 0.0]]])
    origin = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    axis = np.array([[0.0, 1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5), 0.0]])
    np.testing.assert_allclose(anatomy.axial(points, origin, axis), [[2.0, 0.0], [np.sqrt(2.0), 3 * np.sqrt(0.5)]])


def test_stroke_motion_splits_the_pressing_steps():
    # steps 1-2: both move 2 mm a step; 3: the target holds; 4: the target moves, the TCP not; 5: not pressing
    target = np.array([[0.0, 0.002, 0.004, 0.0045, 0.0075, 0.0105]])
    tcp = np.array([[0.0, 0.002, 0.004, 0.004, 0.0045, 0.0075]])
    pressing = np.array([[True, True, True, True, True, False]])
    got = anatomy.stroke_motion(target, tcp, pressing)
    assert got["moving"][0] == pytest.approx(0.2)
    assert got["target_still"][0] == pytest.approx(0.1)
    assert got["tcp_stuck"][0] == pytest.approx(0.1)
    # backwards counts as moving too (the stroke may run either way along the cucumber)
    assert anatomy.stroke_motion(-target, -tcp, pressing)["moving"][0] == pytest.approx(0.2)


def test_outcome_rows():
    peeled = np.array([0.0, 0.0, 0.2, 0.7])
    motion = {"moving": np.array([0.0, 1.0, 2.0, 4.0]), "target_still": np.array([3.0, 5.0, 1.0, 0.0]),
              "tcp_stuck": np.zeros(4)}
    rows = anatomy.by_outcome(peeled, motion, np.array([8.0, np.nan, 3.0, 2.0]))
    assert [r["episodes"] for r in rows] == [2, 1, 1]
    assert rows[0]["seconds"]["target_still"] == pytest.approx(4.0) and rows[0]["target_below_tcp_mm_median"] == 8.0
    assert rows[2]["seconds"]["moving"] == pytest.approx(4.0)
    assert "| nothing_peeled | 2 | 0.50 | 4.00 | 0.00 | 8.0 mm |" in anatomy.format_table(
        {"meta": {"ckpt": "x", "step": 1, "episodes": 4}, "by_outcome": rows})


def test_missing_checkpoint_is_one_clear_line(tmp_path, capsys):
    code = anatomy.main(["--ckpt", str(tmp_path / "nothing"), "--episodes", "2", "--out", str(tmp_path / "a.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "nothing" in err[0]
