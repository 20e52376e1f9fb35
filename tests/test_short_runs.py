"""A short CPU run is sized and labelled as what it is: ``train`` keeps one checkpoint of it, and ``train``,
``rollout`` and ``openloop`` end by saying that its numbers are a smoke test's and what a real run takes."""

import os
import types

import jax
import pytest

from foarjax import openloop, rollout, train
from foarjax.common.atomic_io import folder_bytes
from foarjax.runs import artifacts
from foarjax.runs.checkpoint import list_checkpoints, load_checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_note_is_two_lines_for_short_runs_only_and_names_docs_that_exist():
    note = artifacts.short_run_note(150, "a score near 0")
    lines = note.splitlines()
    assert len(lines) == 2 and "150 training steps are a smoke test" in lines[0] and "a score near 0" in lines[0]
    assert "--preset state" in lines[1]
    for doc in artifacts.SHORT_RUN_DOCS:
        assert doc in lines[1] and os.path.isfile(os.path.join(REPO, doc)), doc
    assert artifacts.short_run_note(artifacts.SHORT_RUN_STEPS - 1, "x") is not None
    assert artifacts.short_run_note(artifacts.SHORT_RUN_STEPS, "x") is None


@pytest.fixture(scope="module")
def dataset(short_wipe_demos):
    return short_wipe_demos


def test_a_short_cli_run_keeps_one_checkpoint_and_says_it_is_a_smoke_test(dataset, tmp_path, capsys):
    args = ["--task", "wipe", "--policy", "rise", "--preset", "tiny", "--obs", "state", "--data", dataset,
            "--steps", "3", "--ckpt-every", "1", "--ckpt-min-seconds", "0", "--quiet"]
    run = str(tmp_path / "short")
    assert train.main(args + ["--out", run]) == 0
    printed = capsys.readouterr().out
    assert "3 training steps are a smoke test of the pipeline" in printed and "far from converged" in printed
    assert "docs/guides/gpu_training.md" in printed
    checkpoints = artifacts.run_paths(run).checkpoints
    assert [s for s, _ in list_checkpoints(checkpoints)] == [3]  # a checkpoint at every step, the newest kept
    # its size is the training state once: parameters and AdamW's two moments (no EMA by default)
    ckpt = load_checkpoint(checkpoints)
    params_bytes = sum(x.nbytes for x in jax.tree_util.tree_leaves(ckpt.params))
    assert 3 * params_bytes <= folder_bytes(os.path.join(checkpoints, "ckpt_3")) < 4 * params_bytes
    # --run.keep_last keeps more
    kept = str(tmp_path / "kept")
    assert train.main(args + ["--out", kept, "--run.keep_last=2"]) == 0
    assert [s for s, _ in list_checkpoints(artifacts.run_paths(kept).checkpoints)] == [2, 3]


def test_rollout_and_openloop_of_a_short_run_end_with_the_note(monkeypatch, capsys):
    output = {"table": "TABLE", "out_dir": "eval", "files": {}, "train_step": 150}
    monkeypatch.setattr(rollout, "evaluate_run", lambda args: output)
    assert rollout.main(["--quiet"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].startswith("note: 150 training steps are a smoke test") and "a score near 0" in lines[-2]
    output["train_step"] = artifacts.SHORT_RUN_STEPS
    assert rollout.main(["--quiet"]) == 0
    assert "smoke test" not in capsys.readouterr().out

    import foarjax.data
    from foarjax.common import atomic_io
    from foarjax.evaluation import open_loop

    trained = types.SimpleNamespace(policy=types.SimpleNamespace(name="rise"), task="wipe", step=150,
                                    checkpoint="ckpt", config={"dataset": {"path": "data"}})
    monkeypatch.setattr(artifacts, "load_trained_policy", lambda ckpt: trained)
    monkeypatch.setattr(foarjax.data, "open_dataset", lambda path, expected_task: None)
    monkeypatch.setattr(open_loop, "open_loop_errors", lambda *args, **kwargs: {})
    monkeypatch.setattr(open_loop, "summarize", lambda per_frame: {"all": {"frames": 4}})
    monkeypatch.setattr(open_loop, "format_table", lambda summary: "TABLE")
    monkeypatch.setattr(atomic_io, "write_json_atomic", lambda path, result: None)
    assert openloop.main(["--ckpt", "run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2].startswith("note: 150 training steps") and "position errors of many centimetres" in lines[-2]
