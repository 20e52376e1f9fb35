"""The training run end to end on a tiny generated dataset: artifacts, exact resume, loading, bad input."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from foarjax.runs import artifacts
from foarjax.training import fit as train_fit
from foarjax.training import loop as train_loop
from foarjax.runs.checkpoint import list_checkpoints, load_checkpoint
from foarjax.data import DatasetError

TASK, POLICY = "wipe", "foar_3dcls"  # FoAR with the predictor on h_s: the BCE path, no ResNet18 to compile
STEPS = 4


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A full run of STEPS steps, one stopped by its time budget, one of STEPS/2 steps resumed to STEPS, and
    one whose schedule is fitted to its time limit, all on one generated dataset (in this process: the
    session's compilation cache serves the later runs)."""
    tmp = tmp_path_factory.mktemp("train")
    quiet = dict(progress=False, log=lambda *_: None)

    def run_cfg(name, steps):
        # The demo settings match tests/test_demos.py's end-to-end run, so the expert rollout compiles once.
        return train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", steps=steps, ckpt_every=2,
                                    ckpt_min_s=0.0, log_every=1, seed=3, data_dir=str(tmp / "data"), num_demos=2,
                                    demo_camera=(16, 12), demo_max_steps=4, out_dir=str(tmp / "runs" / name))

    overrides = [f"train.total_steps={STEPS}"]
    full = train_loop.train(train_loop.resolve_configs(run_cfg("full", STEPS), overrides), **quiet)
    # A time budget that is spent by the first metric line: the run checkpoints step 1 and stops.
    timed_cfg = dataclasses.replace(run_cfg("timed", STEPS), time_limit_s=1e-6)
    timed_log = []
    timed = train_loop.train(train_loop.resolve_configs(timed_cfg, overrides), progress=False, log=timed_log.append)
    timed["log_lines"] = timed_log
    train_loop.train(train_loop.resolve_configs(run_cfg("split", STEPS // 2), overrides), **quiet)
    # Resuming takes the saved configs; only the number of steps is extended.
    resumed = train_loop.train(train_loop.resume_configs(str(tmp / "runs" / "split"), {"steps": STEPS}),
                               resume=True, **quiet)
    # A fitted schedule, the rate stubbed so that the fit is known: 0.95 * 0.00175 steps/s * (2000 s - the
    # first step's time) leaves 3 more steps for any first step under 195 s, so the run is fitted to STEPS.
    refitted = _refitted_run(run_cfg)  # before the fitted run, which LATEST must name
    real_measure, timed_steps = train_fit.measure_step_rate, []

    def stub_rate(*args, **kwargs):
        timed_steps.append(real_measure(*args, min_steps=2, min_seconds=0.0, max_steps=2)[1])
        return 0.00175, 2

    train_fit.measure_step_rate = stub_rate
    try:
        fit_cfg = dataclasses.replace(run_cfg("fitted", 10**7), time_limit_s=2000.0, fit_steps=True)
        fit_log = []
        fitted = train_loop.train(train_loop.resolve_configs(fit_cfg), progress=False, log=fit_log.append)
    finally:
        train_fit.measure_step_rate = real_measure
    fitted.update(log_lines=fit_log, trial_steps=timed_steps)
    timed["fitted"] = fitted
    timed["refitted"] = refitted
    return tmp, full, resumed, timed


def _refitted_run(run_cfg):
    """A fitted run whose trial overestimates the rate (0.05 steps/s -> about 95 steps, warm-up 9) and whose loop
    then runs at a stubbed 0.00175 steps/s: the refit at the warm-up's end (step 9) shortens the schedule
    to 12 steps (9 + int(0.95 * 0.00175 * ~1990 s) for any elapsed time under ~190 s) and keeps the
    warm-up. Also the fixed run it must equal: 12 steps with a warm-up of 9."""
    real_measure, real_rate = train_fit.measure_step_rate, train_fit.refit_rate
    train_fit.measure_step_rate = lambda *args, **kwargs: (0.05, 2)
    train_fit.refit_rate = lambda *args: 0.00175
    try:
        cfg = dataclasses.replace(run_cfg("refitted", 10**7), time_limit_s=2000.0, fit_steps=True)
        log = []
        refitted = train_loop.train(train_loop.resolve_configs(cfg), progress=False, log=log.append)
    finally:
        train_fit.measure_step_rate, train_fit.refit_rate = real_measure, real_rate
    fixed = train_loop.train(train_loop.resolve_configs(run_cfg("fixed12", 12), ["train.warmup_steps=9"]),
                             progress=False, log=lambda *_: None)
    return dict(refitted, log_lines=log, fixed=fixed)


def _assert_trees_equal(a, b):
    """Same number of leaves, each with the same dtype and bit-identical values."""
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _train(tmp, name, steps):
    cfgs = train_loop.resolve_configs(
        train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", steps=steps, data_dir=str(tmp / "data"),
                             out_dir=str(tmp / "runs" / name)))
    return train_loop.train(cfgs, progress=False, log=lambda *_: None)


def test_generated_dataset_and_run_artifacts(runs):
    tmp, full, *_ = runs
    run_dir = full["run_dir"]
    paths = artifacts.run_paths(run_dir)
    meta = json.loads((tmp / "data" / "meta.json").read_text())
    assert meta["task"] == TASK and meta["num_episodes"] == 2 and meta["image_size"] == [12, 16]
    config = artifacts.read_run_config(run_dir)
    assert config["policy"]["name"] == POLICY and config["run"]["steps"] == STEPS
    assert config["dataset"]["checksum"] == train_loop.dataset_checksum(meta)
    assert config["task"]["config"]["camera"]["width"] == 16
    # Checkpoints every 2 steps and at the end, all kept (keep_last 3).
    assert [s for s, _ in list_checkpoints(paths.checkpoints)] == [2, 4]
    rows = train_loop.read_metrics(paths.metrics)
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    for row in rows:
        assert {"loss", "action_loss", "bce", "lr", "grad_norm", "samples_per_s"} <= set(row)
        assert np.isfinite(row["loss"]) and row["samples_per_s"] > 0
        np.testing.assert_allclose(row["loss"], row["action_loss"] + 0.1 * row["bce"], rtol=1e-5)
    with open(paths.loss_plot, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    # The summary splits the setup into its parts and times the first (compiling) step apart.
    assert set(full["phases_s"]) == {"dataset_s", "open_s", "upload_s", "tables_s", "init_s", "first_step_s"}
    assert all(v >= 0 for v in full["phases_s"].values())
    assert sum(v for k, v in full["phases_s"].items() if k != "first_step_s") <= full["setup_s"] + 1e-6
    assert full["steady_samples_per_s"] > 0
    table = train_loop.summary_table(full)
    assert "steady samples/s" in table and "first step (s)" in table and "upload" in table
    # LATEST names the most recently started run (the fitted one).
    assert artifacts.latest_run(str(tmp / "runs")) == os.path.abspath(runs[3]["fitted"]["run_dir"])


def test_resume_is_bit_exact(runs):
    _, full, resumed, _ = runs
    assert resumed["first_step"] == STEPS // 2
    a = load_checkpoint(artifacts.run_paths(full["run_dir"]).checkpoints)
    b = load_checkpoint(artifacts.run_paths(resumed["run_dir"]).checkpoints)
    assert a.step == b.step == STEPS
    _assert_trees_equal((a.params, a.state, a.opt_state), (b.params, b.state, b.opt_state))
    np.testing.assert_array_equal(np.asarray(a.rng), np.asarray(b.rng))  # raw uint32 PRNGKey data
    rows_a = train_loop.read_metrics(artifacts.run_paths(full["run_dir"]).metrics)
    rows_b = train_loop.read_metrics(artifacts.run_paths(resumed["run_dir"]).metrics)
    assert [r["step"] for r in rows_b] == [r["step"] for r in rows_a]
    for ra, rb in zip(rows_a, rows_b):
        for key in ("loss", "action_loss", "bce", "lr", "grad_norm"):
            assert ra[key] == rb[key], (ra["step"], key)


def test_time_limit_stops_early_with_a_checkpoint(runs):
    *_, timed = runs
    assert timed["steps"] == 1 and timed["planned_steps"] == STEPS
    assert [s for s, _ in list_checkpoints(artifacts.run_paths(timed["run_dir"]).checkpoints)] == [1]
    assert "of 4: time limit; lr schedule 25 % done" in train_loop.summary_table(timed)
    assert timed["schedule_done"] == 0.25
    note = [line for line in timed["log_lines"] if "learning-rate schedule" in line]
    assert len(note) == 1 and "25 % done" in note[0] and "pass --steps" in note[0]
    with pytest.raises(ValueError, match="time_limit_s"):
        train_loop.RunConfig(time_limit_s=0.0)


def test_fitted_schedule_is_the_run_of_the_steps_it_chose(runs):
    """The fitted run measured its rate on a copy of the state (2 trial steps), chose STEPS steps and a
    warm-up of 1, wrote them to config.json, and equals the fixed STEPS-step run bit for bit: the trial
    steps left the state untouched, and the first step does not depend on the schedule."""
    _, full, _, timed = runs
    fitted = timed["fitted"]
    assert fitted["trial_steps"] == [2] and fitted["fit"]["steps"] == STEPS and fitted["steps"] == STEPS
    assert fitted["schedule_done"] == 1.0
    config = artifacts.read_run_config(fitted["run_dir"])
    assert config["run"]["steps"] == STEPS and config["run"]["fit_steps"] is False
    assert config["train"]["total_steps"] == STEPS and config["train"]["warmup_steps"] == 1
    assert config["train"] == artifacts.read_run_config(full["run_dir"])["train"]
    assert any(f"--steps {STEPS} repeats this run" in line for line in fitted["log_lines"])
    assert "fitted schedule" in train_loop.summary_table(fitted)
    a = load_checkpoint(artifacts.run_paths(full["run_dir"]).checkpoints)
    b = load_checkpoint(artifacts.run_paths(fitted["run_dir"]).checkpoints)
    assert a.step == b.step == STEPS
    _assert_trees_equal((a.params, a.opt_state, a.rng), (b.params, b.opt_state, b.rng))
    rows_a = train_loop.read_metrics(artifacts.run_paths(full["run_dir"]).metrics)
    rows_b = train_loop.read_metrics(artifacts.run_paths(fitted["run_dir"]).metrics)
    assert [(r["loss"], r["lr"]) for r in rows_a] == [(r["loss"], r["lr"]) for r in rows_b]
    # Fitting needs a time limit, and it happens when a run starts, not on resume.
    with pytest.raises(ValueError, match="pass --time-limit"):
        train_loop.RunConfig(fit_steps=True)
    with pytest.raises(ValueError, match="--steps auto fits the schedule when a run starts"):
        train_loop.train(train_loop.resume_configs(fitted["run_dir"], {"fit_steps": True, "time_limit_s": 9.0}),
                         resume=True, progress=False, log=lambda *_: None)


def test_a_trial_that_misjudges_the_rate_is_refitted_from_the_loop_in_the_warm_up(runs):
    """The refit happens at the warm-up's end, keeps its length, and the run equals the fixed run of the
    steps it chose with that warm-up, bit for bit (the learning rate so far depended on the warm-up only)."""
    refitted = runs[3]["refitted"]
    # the trial's 0.05 steps/s fit 1 + 0.95 * 0.05 * (the time left) steps: 95 when the first step (its
    # compilation) took under 21 s, fewer on a loaded machine; far more than the loop then runs, either way
    fit = refitted["fit"]
    assert fit["steps"] == train_fit.fitted_steps(1, 0.05, fit["seconds_left"], 10**7) > 12
    assert refitted["refit"]["at_step"] == 9
    assert refitted["refit"]["steps"] == 12 and refitted["steps"] == 12 and refitted["schedule_done"] == 1.0
    config = artifacts.read_run_config(refitted["run_dir"])
    assert config["run"]["steps"] == 12 and config["train"]["total_steps"] == 12
    assert config["train"]["warmup_steps"] == 9
    assert any("--steps 12 --train.warmup_steps=9 repeats this run" in line for line in refitted["log_lines"])
    assert "refitted to 12 steps" in train_loop.summary_table(refitted)
    fixed = refitted["fixed"]
    a = load_checkpoint(artifacts.run_paths(fixed["run_dir"]).checkpoints)
    b = load_checkpoint(artifacts.run_paths(refitted["run_dir"]).checkpoints)
    assert a.step == b.step == 12
    _assert_trees_equal((a.params, a.opt_state, a.rng), (b.params, b.opt_state, b.rng))
    rows_a = train_loop.read_metrics(artifacts.run_paths(fixed["run_dir"]).metrics)
    rows_b = train_loop.read_metrics(artifacts.run_paths(refitted["run_dir"]).metrics)
    assert [(r["loss"], r["lr"]) for r in rows_a] == [(r["loss"], r["lr"]) for r in rows_b]


def test_a_checkpoint_due_by_steps_waits_for_ckpt_min_s(runs):
    """With a minimum interval longer than the run, only the last step checkpoints."""
    tmp = runs[0]
    run_dir = str(tmp / "runs" / "sparse_ckpts")
    cfg = train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", steps=3, ckpt_every=1, ckpt_min_s=1e6,
                               log_every=1, seed=3, data_dir=str(tmp / "data"), out_dir=run_dir)
    train_loop.train(train_loop.resolve_configs(cfg), progress=False, log=lambda *_: None)
    assert [s for s, _ in list_checkpoints(artifacts.run_paths(run_dir).checkpoints)] == [3]
    with pytest.raises(ValueError, match="ckpt_min_s"):
        train_loop.RunConfig(ckpt_min_s=-1.0)


def test_refit_step_lies_inside_the_warm_up():
    from foarjax.training.fit import REFIT_MIN_STEPS, refit_step

    assert refit_step(0, 2000, 50, 20000) == 1 + REFIT_MIN_STEPS
    assert refit_step(0, 2000, 500, 20000) == 1001  # two checkpoint intervals
    assert refit_step(0, 90, 50, 900) == 90  # capped at the warm-up's end
    assert refit_step(0, 1, 50, 900) is None  # no loop step left to time
    assert refit_step(0, 90, 50, 90) is None  # the run ends with the warm-up


def test_fitted_steps_arithmetic():
    from foarjax.training.fit import fitted_steps

    assert fitted_steps(1, 20.0, 100.0, 10**7) == 1 + int(0.95 * 20.0 * 100.0)
    assert fitted_steps(1, 20.0, 100.0, 500) == 500  # capped by --steps
    assert fitted_steps(7, 20.0, -5.0, 500) == 7  # no time left: the steps already done
    with pytest.raises(ValueError, match="rate must be positive"):
        fitted_steps(1, 0.0, 100.0, 500)


def test_trained_policy_loads_the_final_weights(runs):
    _, full, *_ = runs
    trained = artifacts.load_trained_policy(full["run_dir"], expected_policy=POLICY)
    ckpt = load_checkpoint(artifacts.run_paths(full["run_dir"]).checkpoints)
    assert trained.step == STEPS and trained.task == TASK and trained.policy.name == POLICY
    assert trained.policy_cfg.name == POLICY and trained.pipeline_cfg.image_size == trained.policy_cfg.image_size
    assert set(trained.task_overrides) == {"camera"} and trained.task_overrides["camera"].width == 16
    _assert_trees_equal(trained.params, ckpt.params)
    # The same checkpoint through its own folder.
    assert artifacts.load_trained_policy(ckpt.path).checkpoint == ckpt.path


def test_bad_input_is_a_clear_error(runs, tmp_path):
    tmp, full, *_ = runs
    with pytest.raises(ValueError, match="unknown task 'mop'"):
        train_loop.resolve_configs(train_loop.RunConfig(task="mop"))
    with pytest.raises(ValueError, match="unknown policy 'foo'"):
        train_loop.resolve_configs(train_loop.RunConfig(policy="foo"))
    with pytest.raises(ValueError, match="no field 'lrr'"):
        train_loop.resolve_configs(train_loop.RunConfig(preset="tiny"), ["train.lrr=1"])
    with pytest.raises(ValueError, match="pipeline.image_size"):
        train_loop.resolve_configs(train_loop.RunConfig(preset="tiny"), ["pipeline.image_size=64"])
    with pytest.raises(DatasetError, match="task 'wipe', expected 'peel'"):
        train_loop.prepare_dataset(train_loop.RunConfig(task="peel", data_dir=str(tmp / "data")))
    with pytest.raises(ValueError, match="from policy .foar_3dcls., expected .rise."):
        artifacts.load_trained_policy(full["run_dir"], expected_policy="rise")
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        artifacts.load_trained_policy(full["run_dir"], expected_policy="nope")
    with pytest.raises(ValueError, match="already holds a run"):
        _train(tmp, "full", STEPS)
    with pytest.raises(ValueError, match="does not exist"):
        artifacts.load_trained_policy(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="no LATEST"):
        artifacts.latest_run(str(tmp_path))


def test_corrupt_checkpoint_is_a_clear_error(runs, tmp_path):
    import shutil

    _, full, *_ = runs
    copy = tmp_path / "run"
    shutil.copytree(full["run_dir"], copy)
    ckpt = list_checkpoints(artifacts.run_paths(str(copy)).checkpoints)[-1][1]
    with open(os.path.join(ckpt, "arrays.npz"), "r+b") as f:
        f.seek(100)
        f.write(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        artifacts.load_trained_policy(str(copy))
    os.remove(os.path.join(ckpt, "config.json"))
    with pytest.raises(ValueError, match="config.json is missing"):
        artifacts.load_trained_policy(str(copy))


def test_cli_parses_flags_and_overrides(capsys):
    from foarjax import train

    auto = train.run_changes(train.parse_args(["--steps", "auto", "--time-limit", "60"]))
    assert auto == {"steps": train.AUTO_STEPS_CAP, "fit_steps": True, "time_limit_s": 60.0}
    with pytest.raises(SystemExit):
        train.parse_args(["--steps", "lots"])
    assert "a number of steps or 'auto'" in capsys.readouterr().err
    args = train.parse_args(["--task", "chop", "--preset", "tiny", "--steps", "7", "--train.lr=1e-4",
                             "--policy.alpha=10"])
    assert train.run_changes(args) == {"task": "chop", "preset": "tiny", "steps": 7}
    assert args.overrides == ["train.lr=1e-4", "policy.alpha=10"]
    cfgs = train_loop.resolve_configs(train_loop.RunConfig(**train.run_changes(args)), args.overrides)
    assert (cfgs.train.lr, cfgs.policy.alpha, cfgs.train.total_steps, cfgs.run.task) == (1e-4, 10.0, 7, "chop")
    assert cfgs.pipeline.image_size == cfgs.policy.image_size == 32 and cfgs.train.batch_size == 2
    with pytest.raises(SystemExit):
        train.parse_args(["--bogus"])
    assert "config overrides look like" in capsys.readouterr().err
    assert train.main(["--task", "mop", "--quiet"]) == 2
    assert "unknown task 'mop'" in capsys.readouterr().err


def test_a_registered_task_resolves_like_a_built_in_one(monkeypatch):
    """A task added with ``sim.register_task`` (here a toy alias of wipe) passes the trainer's config resolver,
    from the command line's flags too, and a demonstration request for it; nothing is trained."""
    from foarjax import sim, train
    from foarjax.collect import DemoRequest
    from foarjax.sim.tasks import registry

    monkeypatch.setattr(registry, "_FACTORIES", dict(registry._FACTORIES))  # the registration ends with the test
    with pytest.raises(ValueError, match="unknown task 'wipe_toy'"):
        train_loop.resolve_configs(train_loop.RunConfig(task="wipe_toy", preset="tiny"))
    sim.register_task("wipe_toy", "foarjax.sim.tasks.wipe:make_wipe")
    assert sim.task_names()[-1] == "wipe_toy" and "wipe_toy" not in sim.TASK_NAMES
    args = train.parse_args(["--task", "wipe_toy", "--preset", "tiny", "--policy", "rise", "--obs", "state"])
    cfgs = train_loop.resolve_configs(train_loop.RunConfig(**train.run_changes(args)), args.overrides)
    assert cfgs.run.task == "wipe_toy" and cfgs.policy.state_dim == sim.make("wipe_toy").state_dim > 0
    assert DemoRequest(task="wipe_toy", num=1).checked().out == os.path.join("data", "wipe_toy")
    with pytest.raises(ValueError, match="unknown task 'mop'"):
        DemoRequest(task="mop").checked()
    with pytest.raises(ValueError, match="a callable or a 'module:function' path"):
        sim.register_task("wipe_bad", "make_wipe")


def test_cli_resume_of_a_finished_run_runs_no_step(runs, capsys):
    from foarjax import train

    _, _, resumed, _ = runs
    assert train.main(["--out", resumed["run_dir"], "--resume", "--quiet"]) == 0
    assert f"{STEPS} -> {STEPS}" in capsys.readouterr().out
    assert train.main(["--out", resumed["run_dir"], "--resume", "--quiet", "--train.lr=1.0"]) == 2
    assert "train config differs" in capsys.readouterr().err
    # more steps than the schedule has would train at learning rate 0: one clear line instead
    assert train.main(["--out", resumed["run_dir"], "--resume", "--quiet", "--steps", str(STEPS + 4)]) == 2
    err = capsys.readouterr().err
    assert f"schedule ends at step {STEPS}" in err and "learning rate 0" in err and len(err.splitlines()) == 1


def test_first_batch_checks_warn_only_on_overflow_or_empty_clouds():
    """The first-step check against hand-built clouds: 5 mm voxels of a dense 10 cm cube overflow the tiny
    encoder's stride-1 capacity (512); 40 points in 40 voxels fit; a policy without a cloud is not checked."""
    from foarjax.nn.sparse import capacity_overflows
    from foarjax.policy import policy_preset

    cfg = policy_preset("tiny", "foar")
    rng = np.random.default_rng(4)
    grid = np.stack(np.meshgrid(*[np.arange(20)] * 3, indexing="ij"), -1).reshape(-1, 3)  # 8000 voxels
    dense = (grid[rng.permutation(len(grid))[:1000]] + 0.5) * 0.005 + np.array([0.0, 0.0, 0.5])
    sparse = dense[:40]
    logged = []
    batch = {"cloud_xyz": np.stack([dense, np.pad(sparse, ((0, 960), (0, 0)))]).astype(np.float32),
             "cloud_mask": np.stack([np.ones(1000, bool), np.arange(1000) < 40])}
    lines = train_loop.check_sparse_capacity(cfg, batch, logged.append)
    assert lines and lines[0] == "stride 1: up to 1000 sites, capacity 512"
    assert len(logged) == len(lines) and "WARNING" in logged[0] and "crop" in logged[0]
    fits = {k: v[1:] for k, v in batch.items()}
    assert train_loop.check_sparse_capacity(cfg, fits, logged.append) == []
    assert train_loop.check_sparse_capacity(policy_preset("tiny", "dp"), batch, logged.append) == []
    assert train_loop.check_empty_clouds(cfg, batch, logged.append) == []
    empty = dict(batch, cloud_mask=np.stack([batch["cloud_mask"][0], np.zeros(1000, bool)]))
    assert train_loop.check_empty_clouds(cfg, empty, logged.append) == [
        "1 of 2 clouds are empty after cropping (mean 500 points per cloud)"]
    assert "crop_min" in logged[-1]
    counts = {"stride1": np.array([10, 700]), "capacity1": np.array([512, 512]),
              "stride2": np.array([5, 9]), "capacity2": np.array([256, 256])}
    assert capacity_overflows(counts) == ["stride 1: up to 700 sites, capacity 512"]


def test_schedule_forecast_note_warns_when_the_time_limit_cuts_the_schedule():
    """27 steps/s with 290 s left reach step 200 + 7830 = 8030 of a 1 000 000-step schedule: warned, with
    the step count to pass; a schedule that fits (or nearly: within 10 %) gives no note."""
    note = train_loop.schedule_forecast_note(200, 27.0, 290.0, 1_000_000)
    assert note is not None and "about 8030 steps fit" in note and "pass --steps 8030" in note
    assert train_loop.schedule_forecast_note(200, 27.0, 290.0, 8000) is None
    assert train_loop.schedule_forecast_note(200, 27.0, 290.0, 8900) is None  # 8030 >= 0.9 * 8900
    assert "about 10 steps fit" in train_loop.schedule_forecast_note(10, 5.0, -3.0, 100)  # time already spent


def test_export_holds_the_inference_weights_and_loads_like_the_run(runs, tmp_path, capsys):
    """An export loads to the same policy, weights, statistics and configs as its run, in a smaller folder;
    a run with an EMA exports the EMA; an export cannot be resumed or overwritten."""
    from foarjax import export
    from foarjax.runs.checkpoint import save_checkpoint

    _, full, *_ = runs
    assert export.main(["--ckpt", full["run_dir"], "--out", str(tmp_path / "plain")]) == 0
    assert f"exported step {STEPS} (params weights, float32)" in capsys.readouterr().out
    source, out = (artifacts.load_trained_policy(p) for p in (full["run_dir"], str(tmp_path / "plain")))
    assert (out.step, out.weights, out.task, out.task_overrides) == (STEPS, "params", source.task,
                                                                     source.task_overrides)
    assert (out.policy_cfg, out.pipeline_cfg, out.norm_stats) == (source.policy_cfg, source.pipeline_cfg,
                                                                  source.norm_stats)
    _assert_trees_equal((source.params, source.model_state), (out.params, out.model_state))
    assert out.config["export"] == {"source": source.checkpoint, "step": STEPS, "weights": "params"}
    sizes = export.export_policy(full["run_dir"], str(tmp_path / "again"))
    assert sizes["bytes"] < 0.5 * sizes["source_bytes"]  # one copy of the weights instead of three

    # float16 storage: the weights come back as float32 holding numpy's float16 rounding of the source's,
    # the BatchNorm statistics unchanged, in about half the bytes
    assert export.main(["--ckpt", full["run_dir"], "--out", str(tmp_path / "half"), "--weights-dtype", "float16"]) == 0
    assert "(params weights, float16)" in capsys.readouterr().out
    half = artifacts.load_trained_policy(str(tmp_path / "half"))
    rounded = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32).astype(np.float16).astype(np.float32),
                                     source.params)
    _assert_trees_equal((rounded, source.model_state), (half.params, half.model_state))
    assert {str(a.dtype) for a in jax.tree_util.tree_leaves(half.params)} == {"float32"}
    assert half.config["export"]["weights_dtype"] == "float16" and half.policy_cfg == source.policy_cfg
    half_bytes = export.export_policy(full["run_dir"], str(tmp_path / "half2"), weights_dtype="float16")["bytes"]
    assert half_bytes < 0.65 * sizes["bytes"], (half_bytes, sizes["bytes"])  # the tiny policy's metadata and
    # float32 BatchNorm statistics are a larger share than a real policy's (state preset: see docs/results.md)
    with pytest.raises(ValueError, match="unknown weights dtype 'int8'"):
        export.export_policy(full["run_dir"], str(tmp_path / "int8"), weights_dtype="int8")

    # A run that kept an EMA exports the EMA (here: the final checkpoint rewritten with a stand-in EMA).
    ckpt = load_checkpoint(artifacts.run_paths(full["run_dir"]).checkpoints)
    ema = jax.tree_util.tree_map(lambda a: np.asarray(a) * 0.5, ckpt.params)
    config = artifacts.read_run_config(full["run_dir"])
    with_ema = tmp_path / "with_ema"
    save_checkpoint(str(with_ema / "checkpoints"), params=ckpt.params, state=ckpt.state, opt_state=ckpt.opt_state,
                    step=ckpt.step, rng=ckpt.rng, config=config, extra={"ema_params": ema})
    artifacts.write_run_config(str(with_ema), config)
    export.export_policy(str(with_ema), str(tmp_path / "ema"))
    loaded = artifacts.load_trained_policy(str(tmp_path / "ema"))
    assert loaded.weights == "ema"
    _assert_trees_equal(ema, loaded.params)

    with pytest.raises(ValueError, match="already holds a run or an export"):
        export.export_policy(full["run_dir"], str(tmp_path / "plain"))
    with pytest.raises(ValueError, match="exported policy .* resume the run it came from"):
        train_loop.resume_configs(str(tmp_path / "plain"), {"steps": 2 * STEPS})
    assert export.main(["--ckpt", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_resume_past_the_schedule_is_refused_before_any_work(tmp_path):
    """A committed run's config.json (8 000 steps, schedule 8 000): resuming to 8 000 is allowed, to 9 000
    would train at learning rate 0 past step 8 000, so the run folder check refuses it with one line."""
    import shutil

    here = os.path.dirname(os.path.abspath(__file__))
    shutil.copy(os.path.join(here, "..", "experiments", "results", "wipe", "foar-state-head256", "config.json"),
                tmp_path / "config.json")
    assert train_loop.check_run_folder(train_loop.resume_configs(str(tmp_path), {"steps": 8000}), str(tmp_path),
                                       resume=True)["run"]["steps"] == 8000
    with pytest.raises(ValueError, match="--resume --steps 9000: this run's learning-rate schedule ends at step "
                                         "8000 .* learning rate 0; resume to at most 8000 steps") as err:
        train_loop.check_run_folder(train_loop.resume_configs(str(tmp_path), {"steps": 9000}), str(tmp_path),
                                    resume=True)
    assert "\n" not in str(err.value)
