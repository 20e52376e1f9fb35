"""experiments/run_ledger.py: the ledger of a run that spans machines, checked on synthetic run folders."""

import importlib.util
import json
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("run_ledger", os.path.join(REPO, "experiments", "run_ledger.py"))
run_ledger = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run_ledger)


def _fake_run(tmp_path, steps, batch=16, losses=None):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps({"train": {"batch_size": batch}}))
    for s in steps:
        (run / "checkpoints" / f"ckpt_{s}").mkdir(exist_ok=True)
    rows = [{"step": s, "loss": loss} for s, loss in (losses or [])]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return str(run)


def _fake_eval(tmp_path, step, mean, n=200):
    path = tmp_path / f"eval-{step}.json"
    path.write_text(json.dumps({"train_step": step, "eval_config": {"seed": 0},
                                "aggregate": {"score": {"mean": mean, "ci_low": mean - 0.05,
                                                        "ci_high": mean + 0.05, "n": n}}}))
    return str(path)


def test_newest_step_is_zero_without_a_run_or_checkpoints(tmp_path):
    assert run_ledger.newest_step(str(tmp_path / "nothing")) == 0
    assert run_ledger.newest_step(_fake_run(tmp_path, [])) == 0
    assert run_ledger.newest_step(_fake_run(tmp_path, [500, 1500, 1000])) == 1500


def test_segments_add_up_and_render_as_a_table(tmp_path):
    device = tmp_path / "device.txt"
    device.write_text("NVIDIA H100 80GB HBM3, 81559 MiB\njax 0.11.2 [CudaDevice(id=0)]\n")
    run = _fake_run(tmp_path, [500], batch=64, losses=[(50, 0.9), (500, 0.2), (600, 0.1)])
    row1 = run_ledger.segment_row(run, 0, 300.0, str(device), _fake_eval(tmp_path, 500, 0.25))
    assert row1["segment"] == 1 and row1["card"] == "NVIDIA H100 80GB HBM3, 81559 MiB"
    assert (row1["from_step"], row1["to_step"], row1["samples"], row1["samples_total"]) == (0, 500, 32000, 32000)
    assert row1["loss"] == 0.2  # the last logged loss at or before the newest checkpoint, not step 600's
    assert row1["score"] == 0.25 and row1["episodes"] == 200 and row1["seed"] == 0
    run_ledger.append(run, row1)
    _fake_run(tmp_path, [500, 1200], batch=64)
    row2 = run_ledger.segment_row(run, 500, 250.5)  # no device file: the host CPU; no evaluation: no score
    assert row2["segment"] == 2 and row2["card"].startswith("CPU (") and "score" not in row2
    assert (row2["samples"], row2["samples_total"]) == (700 * 64, 1200 * 64)
    run_ledger.append(run, row2)
    assert [r["segment"] for r in run_ledger.read_rows(run)] == [1, 2]
    table = run_ledger.table(run).splitlines()
    assert len(table) == 4 and "| 1 | NVIDIA H100" in table[2] and "0–500" in table[2]
    assert "0.250 [0.200, 0.300] (200 ep.)" in table[2] and "500–1200" in table[3] and "44,800 (76,800)" in table[3]


def test_an_evaluation_of_another_checkpoint_is_refused_in_one_line(tmp_path, capsys):
    run = _fake_run(tmp_path, [500, 1000])
    with pytest.raises(ValueError, match="evaluates step 500, not the newest checkpoint 1000"):
        run_ledger.segment_row(run, 0, 1.0, None, _fake_eval(tmp_path, 500, 0.3))
    assert run_ledger.main(["append", run, "--from-step", "0", "--wall", "1",
                            "--eval", _fake_eval(tmp_path, 500, 0.3)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("run_ledger: ") and "newest checkpoint 1000" in err[0]
    assert run_ledger.read_rows(run) == []  # nothing appended
    assert run_ledger.main(["append", run, "--from-step", "1200", "--wall", "1"]) == 2
    assert "older than the segment's start 1200" in capsys.readouterr().err
