"""experiments/bench/speed_rows.py: the speed goals' rows in one call (table, parsing, caps, a CPU smoke run)."""

import importlib.util
import json
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("speed_rows", os.path.join(REPO, "experiments", "bench", "speed_rows.py"))
speed_rows = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(speed_rows)


def test_first_step_seconds_come_from_the_train_summary():
    text = "steps               0 -> 3\nfirst step (s)      41.7 (compilation included)\nloss  0.9\n"
    assert speed_rows.first_step_s(text) == 41.7
    assert speed_rows.first_step_s("no summary: interrupted") is None


def test_table_gives_ratios_only_where_both_sides_ran():
    result = {"rows": {
        "anchor": {"rc": 0, "samples_per_s": 2000.0, "sample_ms": 13.0},
        "paper": {"rc": 0, "samples_per_s": 3000.0, "sample_ms": 5.5},
        "small": {"rc": 124, "foar": {"rc": 124}, "rise": {"rc": 0, "samples_per_s": 4000.0, "step_ms": 16.0}},
        "flat": {"rc": 0, "foar": {"rc": 0, "samples_per_s": 3200.0, "step_ms": 20.0},
                 "rise": {"rc": 0, "samples_per_s": 6400.0, "step_ms": 10.0}, "foar_over_rise": 2.0},
        "demos": {"skipped": "no time left"},
        "eval1000": {"rc": 0, "episodes": 1000, "compile_s": 60.0, "run_s": 100.5}}}
    table = speed_rows.table(result)
    assert "| paper / anchor, train | 1.50× |" in table
    assert "| FoAR / RISE step time, small | – |" in table and "| RISE small train samples/s | 4,000 |" in table
    assert "| FoAR / RISE step time, small, flat layout | 2.00 |" in table
    assert "| RISE small train samples/s, flat layout | 6,400 |" in table
    assert "| 1000 evaluation episodes, compile included (s) | 160.5 |" in table
    assert "skipped: demos: no time left" in table and "failed: small: rc 124" in table


def test_bad_arguments_are_one_clear_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        speed_rows.main(["--rows", "small,warp", "--out", str(tmp_path / "s.json")])
    assert "--rows: unknown warp; known: anchor, paper" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        speed_rows.main(["--anchor", str(tmp_path / "missing.py"), "--out", str(tmp_path / "s.json")])
    assert "no such file" in capsys.readouterr().err


def test_a_row_past_its_cap_is_killed_and_reported(tmp_path):
    code, wall, _ = speed_rows.run(["python3", "-c", "import time; time.sleep(30)"], cap=1.0)
    assert code == 124 and wall < 10


@pytest.mark.slow
def test_quick_rows_run_end_to_end_on_the_cpu(tmp_path):
    """demos (cold, then warm cache), the 3-step train (cold, then warm) and the 2-episode evaluation of
    its run, at --quick sizes: every row has its numbers, and the warm first step is faster than the cold."""
    out = tmp_path / "speed.json"
    code = speed_rows.main(["--quick", "--rows", "demos,compile,eval1000", "--work", str(tmp_path / "w"),
                            "--cap-scale", "3", "--limit", "2400", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert code == 0, rows
    assert rows["demos"]["cold"]["compile_s"] > 0 and rows["demos"]["warm"]["wall_s"] > 0
    assert rows["compile"]["warm"]["first_step_s"] < rows["compile"]["cold"]["first_step_s"]
    assert rows["eval1000"]["episodes"] == 2 and rows["eval1000"]["run_s"] > 0
