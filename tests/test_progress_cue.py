"""experiments/progress_cue.py: which progress blocks reach the last row, the cue per demo, bad input."""

import importlib.util
import os

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("progress_cue", os.path.join(REPO, "experiments", "progress_cue.py"))
cue_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cue_mod)


def test_last_row_blocks_by_hand():
    # wipe's ink area is 0.075 m either side of the centre line; three rows 0.05 apart: the last above 0.025
    np.testing.assert_array_equal(cue_mod.last_row_blocks((4, 2), 0.075, 0.05, 3), [False, True] * 4)
    # five bands with upper edges -0.045, -0.015, 0.015, 0.045, 0.075: the last two reach above 0.025
    np.testing.assert_array_equal(cue_mod.last_row_blocks((4, 5), 0.075, 0.05, 3), [False, False, False, True, True] * 4)
    # two rows: the last one starts at the centre line
    np.testing.assert_array_equal(cue_mod.last_row_blocks((1, 4), 0.08, 0.05, 2), [False, False, True, True])


def test_cue_is_read_at_the_last_contact_step_of_the_row_before():
    rng = np.random.default_rng(0)
    # episode 0: contact in rows 0, 1 (two steps), then 2; episode 1: rows 0 and 1 only; episode 2: row 0 only
    y = np.array([-0.05, 0.0, 0.01, 0.05, -0.05, 0.0, 0.2, -0.05, -0.05])
    phase = np.array([1, 1, 1, 1, 1, 1, 2, 1, 1])
    ends = np.array([4, 7, 9])
    xyz = np.stack([rng.normal(size=9), y, rng.normal(size=9)], axis=1)
    progress = rng.random((9, 4))
    mask = np.array([False, True, False, True])
    wipes, cue = cue_mod.cue_per_demo(phase, ends, xyz, progress, mask, rows=3, spacing=0.05)
    np.testing.assert_array_equal(wipes, [True, False, False])
    np.testing.assert_allclose(cue[:2], [progress[2, mask].mean(), progress[5, mask].mean()])
    assert np.isnan(cue[2])
    summary = cue_mod.summarize(wipes, cue)
    assert summary["wipes_last_row"]["demos"] == 1 and summary["skips_last_row"]["measured"] == 1


def test_a_missing_dataset_is_one_clear_line(tmp_path, capsys):
    code = cue_mod.main(["--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "nothing" in err[0]
    assert not (tmp_path / "c.json").exists()
