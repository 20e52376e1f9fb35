"""experiments/gpu_job.sh's ``continue`` stage, end to end on the CPU: a run cut by its time limit on one
"machine" (a folder), its state carried to another as the stage's 15 MB parts alone, continued there to
its end, with a ledger row per segment, and the same weights as the run done in one go."""

import json
import os
import shutil
import subprocess

import jax
import numpy as np
import pytest

from foarjax import train
from foarjax.runs.checkpoint import load_checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAME = "wipe-foar-tiny-state"
STEPS = 100


def _segment(machine, data, carry_in, state_out, tl):
    env = {**os.environ, "RESULTS": str(machine / "results"), "LIMIT": "3000", "PRESET": "tiny", "OBS": "state",
           "DATA": data, "CARRY_IN": str(carry_in), "STATE_OUT": str(state_out), "TL": str(tl), "EPS": "2",
           "EVAL_ARGS": "--max-steps 16", "TRAIN_ARGS": "--train.batch_size=4"}
    done = subprocess.run(["bash", os.path.join(REPO, "experiments", "gpu_job.sh"), f"continue:foar:{STEPS}"],
                          cwd=machine, env=env, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_a_run_continued_on_another_machine_from_its_parts_alone_ends_as_the_run_in_one_go(
        short_wipe_demos, tmp_path):
    one, two = tmp_path / "machine1", tmp_path / "machine2"
    one.mkdir(), two.mkdir()
    # machine 1: a new run; TL=1 s stops it at its first metric line (step 50, compilation included)
    out1 = _segment(one, short_wipe_demos, one / "carry", tmp_path / "out1", tl=1)
    parts = sorted(os.listdir(tmp_path / "out1"))
    assert parts and all(p.startswith(NAME + ".tgz") for p in parts), parts
    assert all(os.path.getsize(tmp_path / "out1" / p) <= 15_000_000 for p in parts)
    assert "state of wipe-foar-tiny-state at step 50" in out1
    # machine 2 gets the parts alone, in its carry/ folder
    shutil.copytree(tmp_path / "out1", two / "carry")
    out2 = _segment(two, short_wipe_demos, two / "carry", tmp_path / "out2", tl=3000)
    assert "brought in from" in out2
    run = two / "runs" / NAME
    rows = [json.loads(line) for line in (run / "ledger.jsonl").read_text().splitlines()]
    assert [(r["segment"], r["from_step"], r["to_step"]) for r in rows] == [(1, 0, 50), (2, 50, STEPS)]
    assert [r["samples"] for r in rows] == [200, 200] and rows[1]["samples_total"] == 400
    assert all(r["episodes"] == 2 and 0.0 <= r["score"] <= 1.0 and r["card"].startswith("CPU (") for r in rows)
    ledger_md = (two / "results" / NAME / "ledger.md").read_text()
    assert "| 2 | CPU (" in ledger_md and "50–100" in ledger_md
    # the same run in one go, on the same data
    whole = str(tmp_path / "whole")
    assert train.main(["--task", "wipe", "--policy", "foar", "--preset", "tiny", "--obs", "state", "--steps",
                       str(STEPS), "--data", short_wipe_demos, "--out", whole, "--train.ema=True",
                       "--train.batch_size=4", "--ckpt-every", "500", "--log-every", "50", "--seed", "0",
                       "--quiet"]) == 0
    a, b = load_checkpoint(str(run / "checkpoints")), load_checkpoint(os.path.join(whole, "checkpoints"))
    assert a.step == b.step == STEPS
    for x, y in zip(jax.tree_util.tree_leaves((a.params, a.opt_state, a.extra)),
                    jax.tree_util.tree_leaves((b.params, b.opt_state, b.extra))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
