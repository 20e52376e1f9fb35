"""State observations end to end on the CPU: demos without rendering record the state, a tiny state run
trains and resumes exactly, evaluation renders nothing, and old datasets get a clear error."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.evaluation import closed_loop as ev
from foarjax import sim
from foarjax.training import loop as train_loop
from foarjax.data import open_dataset
from foarjax.runs.artifacts import load_trained_policy

TASK, POLICY, STEPS = "wipe", "foar", 4


@pytest.fixture(scope="module")
def state_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("state")
    quiet = dict(progress=False, log=lambda *_: None)

    def run_cfg(name, steps):
        return train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", obs="state", steps=steps, ckpt_every=2,
                                    ckpt_min_s=0.0, log_every=1, seed=5, data_dir=str(tmp / "data"), num_demos=2,
                                    demo_max_steps=6, out_dir=str(tmp / "runs" / name))

    overrides = [f"train.total_steps={STEPS}"]
    full = train_loop.train(train_loop.resolve_configs(run_cfg("full", STEPS), overrides), **quiet)
    train_loop.train(train_loop.resolve_configs(run_cfg("split", STEPS // 2), overrides), **quiet)
    resumed = train_loop.train(train_loop.resume_configs(str(tmp / "runs" / "split"), {"steps": STEPS}),
                               resume=True, **quiet)
    return tmp, full, resumed


def test_demos_without_rendering_record_the_state(state_runs):
    tmp, _, _ = state_runs
    dataset = open_dataset(str(tmp / "data"))
    assert "rgb" not in dataset.fields and "depth" not in dataset.fields
    task = sim.make(TASK)
    state = np.asarray(dataset["state"])
    assert state.shape == (dataset.num_steps, task.state_dim) and state.dtype == np.float32
    # the first step's state is the reset state's observation (the episode's seed gives its reset key)
    first = open_dataset(str(tmp / "data")).episode(0)
    reset_key = jax.random.split(jax.random.PRNGKey(int(first["seed"])), 3)[0]
    want = np.asarray(task.observe_state(jax.jit(task.reset)(reset_key)))
    np.testing.assert_allclose(first["state"][0], want, atol=1e-5)
    # the TCP position in the state is the recorded ee_pos at every step
    np.testing.assert_allclose(state[:, :3], np.asarray(dataset["ee_pos"]), atol=1e-6)


def test_state_run_config_and_norm_stats(state_runs):
    _, full, _ = state_runs
    config = json.load(open(os.path.join(full["run_dir"], "config.json")))
    assert config["policy"]["obs"] == "state" and config["pipeline"]["obs"] == "state"
    assert config["policy"]["state_dim"] == sim.make(TASK).state_dim
    stats = config["norm_stats"]
    assert len(stats["state_min"]) == len(stats["state_max"]) == config["policy"]["state_dim"]
    assert np.all(np.asarray(stats["state_max"]) > np.asarray(stats["state_min"]))
    assert np.isfinite(full["final"]["loss"])


def test_state_run_resumes_exactly(state_runs):
    _, full, resumed = state_runs
    a = load_trained_policy(full["run_dir"])
    b = load_trained_policy(resumed["run_dir"])
    assert a.step == b.step == STEPS
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_state_policy_evaluates_without_rendering(state_runs, monkeypatch):
    _, full, _ = state_runs
    trained = load_trained_policy(full["run_dir"])
    eval_cfg = ev.EvalConfig(episodes=2, batch=2, max_steps=9, video_episodes=1, seed=1)
    task = ev.make_eval_task(trained, eval_cfg)

    def no_render(*args, **kwargs):
        raise AssertionError("a state-observation evaluation must not render")

    monkeypatch.setattr(task, "render", no_render)
    out = ev.evaluate(task, trained, eval_cfg)
    assert out["frames"].shape[0] == 0  # no video frames without a camera
    assert out["inference_count"] == 2  # steps 0 and 8
    for name in ("score", "asr_grasp", "protective_stop", "max_pad_force"):
        assert out["metrics"][name].shape == (2,)
    assert np.all(np.isfinite(out["trajectory"]["action"]))
    assert np.all((out["trajectory"]["phi_pred"] >= 0) & (out["trajectory"]["phi_pred"] <= 1))


def test_old_dataset_without_state_is_refused(state_runs, tmp_path):
    tmp, _, _ = state_runs
    old = tmp_path / "old"
    shutil.copytree(tmp / "data", old)
    meta = json.load(open(old / "meta.json"))
    del meta["features"]["state"], meta["checksums"]["state.npy"]
    os.remove(old / "state.npy")
    json.dump(meta, open(old / "meta.json", "w"))
    cfg = train_loop.RunConfig(task=TASK, policy="rise", preset="tiny", obs="state", steps=1, data_dir=str(old),
                               out_dir=str(tmp_path / "run"))
    with pytest.raises(ValueError, match="no 'state' field.*regenerate"):
        train_loop.train(train_loop.resolve_configs(cfg), progress=False, log=lambda *_: None)


def test_obs_mode_must_agree(tmp_path):
    cfg = train_loop.RunConfig(task=TASK, policy="rise", preset="tiny")
    with pytest.raises(ValueError, match="pipeline.obs.*--obs"):
        train_loop.resolve_configs(cfg, ["policy.obs=state"])
    resolved = train_loop.resolve_configs(dataclasses.replace(cfg, obs="state"))
    assert resolved.pipeline.obs == "state" and resolved.policy.state_dim == sim.make(TASK).state_dim
    with pytest.raises(ValueError, match="spatial augmentation"):
        train_loop.resolve_configs(dataclasses.replace(cfg, obs="state"), ["pipeline.augment.spatial=True"])


def test_state_augmentation_moves_scene_chunk_and_ft_together(state_runs):
    """On the demos: with the scene motion on, the state's tool moves (by at most the ranges), while the
    chunk seen from the tool's reset frame, the TCP's relative positions and |F| stay what they were."""
    from foarjax.data.normalize import compute_state_stats, fixed_norm_stats, unnormalize_actions
    from foarjax.data.pipeline import PipelineConfig, make_batch_sampler
    from foarjax.data.augment import AugmentConfig
    from foarjax.data import load_to_device
    from foarjax.common.geometry import rotation_6d_to_matrix

    tmp, _, _ = state_runs
    arrays = load_to_device(open_dataset(str(tmp / "data")))
    stats = dict(fixed_norm_stats(), **compute_state_stats(np.asarray(arrays["state"])))
    layout = sim.make(TASK).state_layout()
    plain = PipelineConfig(obs="state")
    moved = dataclasses.replace(plain, augment=AugmentConfig(spatial=False, state_translation=0.04,
                                                             state_yaw_deg=20.0))
    with pytest.raises(ValueError, match="needs the task's state layout"):
        make_batch_sampler(arrays, moved, stats)
    frames = jnp.arange(8)
    key = jax.random.PRNGKey(4)
    a, _ = make_batch_sampler(arrays, plain, stats).gather(key, frames)
    b, _ = make_batch_sampler(arrays, moved, stats, state_layout=layout).gather(key, frames)
    low, high = np.asarray(stats["state_min"]), np.asarray(stats["state_max"])
    cam = np.asarray(arrays["cam_to_world"])[0]  # two demos; frames 0-7 are all in the first

    def seen_from_tool(batch):
        state = (np.asarray(batch["state"], np.float64) + 1) / 2 * (high - low) + low
        chunk = np.asarray(unnormalize_actions(batch["action"], stats), np.float64)
        world = chunk[..., :3] @ cam[:3, :3].T + cam[:3, 3]
        tool_rot = np.asarray(rotation_6d_to_matrix(jnp.asarray(state[:, 13:19])), np.float64)
        return state, np.einsum("bji,btj->bti", tool_rot, world - state[:, None, 10:13])

    state_a, rel_a = seen_from_tool(a)
    state_b, rel_b = seen_from_tool(b)
    shift = np.linalg.norm(state_b[:, 10:12] - state_a[:, 10:12], axis=-1)
    assert np.all(shift <= 0.04 * np.sqrt(2) + 1e-5) and shift.max() > 0.005  # the tool moved
    np.testing.assert_allclose(state_b[:, 12], state_a[:, 12], atol=1e-5)  # on the same table
    np.testing.assert_allclose(rel_b, rel_a, atol=2e-4)  # the chunk moved with the scene
    np.testing.assert_allclose(state_b[:, 28:34], state_a[:, 28:34], atol=1e-4)  # TCP relative to tool, board
    np.testing.assert_allclose(np.linalg.norm(np.asarray(b["ft"])[..., :3], axis=-1),
                               np.linalg.norm(np.asarray(a["ft"])[..., :3], axis=-1), atol=1e-5)
    assert not np.allclose(np.asarray(b["ft"]), np.asarray(a["ft"]), atol=1e-3)  # turned with the scene


def test_state_augmentation_gets_the_tasks_layout_in_training(state_runs, monkeypatch):
    """`--pipeline.augment.state_translation=...` reaches the sampler with the task's state layout."""
    from foarjax.data import pipeline

    tmp, _, _ = state_runs
    seen = {}

    class Stop(Exception):
        pass

    def record(arrays, cfg, norm_stats, *, state_layout=None):
        seen.update(cfg=cfg, layout=state_layout)
        raise Stop

    monkeypatch.setattr(pipeline, "make_batch_sampler", record)
    cfg = train_loop.RunConfig(task=TASK, policy="rise", preset="tiny", obs="state", steps=1,
                               data_dir=str(tmp / "data"), out_dir=str(tmp / "runs" / "aug"))
    overrides = ["pipeline.augment.state_translation=0.03", "pipeline.augment.state_yaw_deg=15"]
    with pytest.raises(Stop):
        train_loop.train(train_loop.resolve_configs(cfg, overrides), progress=False, log=lambda *_: None)
    assert seen["cfg"].augment.state_translation == 0.03 and seen["cfg"].augment.state_yaw_deg == 15.0
    assert seen["layout"] == sim.make(TASK).state_layout()
    with pytest.raises(ValueError, match="point clouds move with augment.spatial"):
        train_loop.resolve_configs(train_loop.RunConfig(task=TASK, policy="rise", preset="tiny"), overrides)


def test_learning_curve_over_the_checkpoints(state_runs, tmp_path):
    """experiments/learning_curve.py: one point per checkpoint, on the same episode keys, score within [0, 1]."""
    import importlib.util

    _, full, _ = state_runs
    path = os.path.join(os.path.dirname(__file__), "..", "experiments", "learning_curve.py")
    spec = importlib.util.spec_from_file_location("learning_curve", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "curve.json"
    assert module.main([full["run_dir"], "--episodes", "2", "--batch", "2", "--max-steps", "9", "--seed", "1",
                        "--out", str(out)]) == 0
    result = json.load(open(out))
    points = result["curves"][0]["points"]
    assert [p["step"] for p in points] == [2, 4]  # every checkpoint (ckpt_every 2, 4 steps)
    assert [p["samples"] for p in points] == [2 * 2, 4 * 2]  # step x the tiny preset's batch of 2
    for p in points:
        assert p["aggregate"]["score"]["n"] == 2 and 0.0 <= p["aggregate"]["score"]["mean"] <= 1.0
    assert os.path.getsize(tmp_path / "curve.png") > 1000
    assert module.main([full["run_dir"], "--steps", "3", "--out", str(out)]) == 2  # no checkpoint at step 3


def test_a_run_carried_to_a_new_folder_resumes_exactly(state_runs, tmp_path):
    """Save at step 2, copy only config.json and the checkpoint's files to a new folder (what a job that
    outlives its machine carries), resume there to step 4: the weights equal the uninterrupted run's."""
    tmp, full, _ = state_runs
    first = train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", obs="state", steps=STEPS // 2,
                                 ckpt_every=2, ckpt_min_s=0.0, log_every=1, seed=5, data_dir=str(tmp / "data"),
                                 out_dir=str(tmp_path / "here"))
    train_loop.train(train_loop.resolve_configs(first, [f"train.total_steps={STEPS}"]), progress=False,
                     log=lambda *_: None)
    there = tmp_path / "there"
    (there / "checkpoints" / "ckpt_2").mkdir(parents=True)
    shutil.copy(tmp_path / "here" / "config.json", there / "config.json")
    for name in os.listdir(tmp_path / "here" / "checkpoints" / "ckpt_2"):
        shutil.copy(tmp_path / "here" / "checkpoints" / "ckpt_2" / name, there / "checkpoints" / "ckpt_2" / name)
    train_loop.train(train_loop.resume_configs(str(there), {"steps": STEPS}), resume=True, progress=False,
                     log=lambda *_: None)
    a, b = load_trained_policy(full["run_dir"]), load_trained_policy(str(there))
    assert b.step == STEPS
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_run_saved_before_a_config_field_existed_still_resumes(state_runs, tmp_path):
    """A config.json without a field added later (its default is what the run used) does not block --resume."""
    _, full, _ = state_runs
    old = tmp_path / "old-run"
    shutil.copytree(full["run_dir"], old)
    config = json.load(open(old / "config.json"))
    del config["policy"]["state_encoder_widths"]  # as a run from before the field (its default is the one used)
    json.dump(config, open(old / "config.json", "w"))
    summary = train_loop.train(train_loop.resume_configs(str(old), {"steps": STEPS}), resume=True, progress=False,
                               log=lambda *_: None)
    assert summary["steps"] == STEPS


def test_policy_ft_scales_set_the_ft_normalization(state_runs):
    """--policy.ft_force_scale / ft_torque_scale reach the run's norm stats, and the pipeline divides by them."""
    from foarjax.data.normalize import normalize_ft
    from foarjax.policy import PolicyConfig
    from foarjax.training.dataset import norm_stats_for

    tmp, _, _ = state_runs
    dataset = open_dataset(str(tmp / "data"))
    cfgs = train_loop.resolve_configs(
        train_loop.RunConfig(task=TASK, policy=POLICY, preset="state", data_dir=str(tmp / "data")),
        ["policy.ft_force_scale=10", "policy.ft_torque_scale=0.5"])
    stats = norm_stats_for(dataset, cfgs.pipeline, cfgs.policy)
    assert stats["ft_scale"] == [10.0] * 3 + [0.5] * 3
    assert norm_stats_for(dataset, cfgs.pipeline)["ft_scale"] == [80.0] * 3 + [10.0] * 3  # the default
    raw = np.random.default_rng(3).normal(size=(4, 6)).astype(np.float32) * 20
    np.testing.assert_allclose(np.asarray(normalize_ft(jnp.asarray(raw), stats)),
                               raw / np.array([10, 10, 10, 0.5, 0.5, 0.5]), rtol=1e-6)
    with pytest.raises(ValueError, match="ft_force_scale"):
        PolicyConfig(ft_force_scale=0.0)


def test_ft_sensitivity_cli_on_a_tiny_state_run(state_runs, tmp_path, capsys):
    """experiments/ft_sensitivity.py end to end on the tiny run: a JSON with both groups; a phase without
    frames gets one clear line."""
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
    import ft_sensitivity

    tmp, full, _ = state_runs
    out = str(tmp_path / "fts.json")
    assert ft_sensitivity.main(["--ckpt", full["run_dir"], "--data", str(tmp / "data"), "--phase", "0",
                                "--frames", "4", "--repeats", "1", "--out", out]) == 0
    result = json.load(open(out))
    assert set(result) == {"descending", "holding", "_check", "_meta"} and result["_meta"]["frames"] == 4
    assert ft_sensitivity.main(["--ckpt", full["run_dir"], "--data", str(tmp / "data"), "--phase", "9",
                                "--out", out]) == 2
    assert "no frame of phase 9" in capsys.readouterr().err


def test_a_dataset_made_with_another_task_config_trains_and_evaluates_with_it(tmp_path):
    """demos with wipe's progress_blocks=(4, 5) "any" (a 54-entry state instead of 42): the trainer sizes the
    policy and the state augmentation's layout from the dataset's recorded task config, and evaluation
    rebuilds that task, so its observations fit the policy."""
    from foarjax.collect import DemoRequest, generate_demos
    from foarjax.training.configs import dataset_task

    data = tmp_path / "data"
    generate_demos(DemoRequest(task=TASK, num=2, out=str(data), render=False, max_steps=6, progress=False,
                               task_config=("progress_blocks=(4, 5)", "progress_pool=any")))
    run = train_loop.RunConfig(task=TASK, policy=POLICY, preset="tiny", obs="state", steps=2, log_every=1,
                               data_dir=str(data), out_dir=str(tmp_path / "run"))
    assert dataset_task(run).cfg.progress_blocks == (4, 5)
    assert dataset_task(dataclasses.replace(run, data_dir=str(tmp_path / "none"))).state_dim == sim.make(TASK).state_dim
    cfgs = train_loop.resolve_configs(run, ["train.total_steps=2", "pipeline.augment.state_translation=0.03"])
    assert cfgs.policy.state_dim == 54 == sim.make(TASK).state_dim + 12
    result = train_loop.train(cfgs, progress=False, log=lambda *_: None)
    trained = load_trained_policy(result["run_dir"])
    eval_cfg = ev.EvalConfig(episodes=1, batch=1, max_steps=4, video_episodes=0, seed=0)
    task = ev.make_eval_task(trained, eval_cfg)
    assert task.cfg.progress_pool == "any" and task.state_dim == 54
    out = ev.evaluate(task, trained, eval_cfg)
    assert np.all(np.isfinite(out["trajectory"]["action"]))
