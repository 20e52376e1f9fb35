"""Open-loop chunk errors: the error formulas against numpy, the dataset path with a constant stand-in policy
against errors computed from the stored actions, and the CLI on an untrained tiny RISE run."""

import dataclasses
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import openloop
from foarjax.evaluation import open_loop
from foarjax.data import field_specs, open_dataset, write_dataset
from foarjax.data.normalize import fixed_norm_stats, normalize_actions
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import policy_preset
from foarjax.runs.artifacts import TrainedPolicy
from foarjax.sim import make
from untrained_run import write_untrained_run

HORIZON = 4
PIPELINE = PipelineConfig(image_size=8, ft_history=12, horizon=HORIZON, crop_frame="camera",
                          crop_min=(-5.0, -5.0, 0.0), crop_max=(5.0, 5.0, 5.0))
IDENTITY_6D = np.array([1.0, 0, 0, 0, 1.0, 0])


def _rot_z_6d(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([c, -s, 0, s, c, 0])  # the first two rows of Rz


def _episodes(rng, lengths=(40, 30), height=6, width=8):
    """Two episodes: a depth plane 0.8 m ahead, random camera-frame positions, identity orientation, phases 0/1."""
    num, t_max = len(lengths), max(lengths)
    out = {}
    for name, spec in field_specs(height, width).items():
        lead = {"control": (num, t_max), "ft": (num, 10 * t_max), "episode": (num,)}[spec.rate]
        out[name] = np.zeros((*lead, *spec.shape), spec.dtype)
    out["rgb"] = rng.integers(0, 256, out["rgb"].shape).astype(np.uint8)
    out["depth"][:] = 800
    out["intrinsics"][:] = [[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]]
    out["cam_to_world"][:] = np.eye(4)
    out["action"][..., :3] = rng.uniform(-0.2, 0.2, (num, t_max, 3)) + np.array([0, 0, 0.7])
    out["action"][..., 3:9] = IDENTITY_6D
    out["action"][..., 9] = rng.uniform(0.0, 0.08, (num, t_max))
    out["phase"][:, t_max // 2:] = 1
    out["ft_time"][:] = np.arange(10 * t_max) / 100.0
    out["ft_sensor_quat"][..., 0] = 1.0
    out["ft"][:, 20:40, 2] = 15.0  # a contact burst: some future-contact labels are positive
    out["length"] = np.asarray(lengths, np.int32)
    return out


@dataclasses.dataclass(frozen=True)
class ConstantPolicy:
    """Stand-in: φ = 0.25 and the same normalized chunk for every observation."""

    chunk: tuple
    name: str = "foar"

    def sample_fn(self, cfg):
        def sample(params, state, obs, key):
            batch = obs["ft"].shape[0]
            return jnp.full((batch,), 0.25), jnp.broadcast_to(jnp.asarray(self.chunk, jnp.float32),
                                                                  (batch, HORIZON, 10))
        return sample


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("openloop") / "data"
    write_dataset(str(path), _episodes(np.random.default_rng(0)), task="peel", generator_config={})
    return str(path), open_dataset(str(path), expected_task="peel")


def test_chunk_errors_match_numpy():
    rng = np.random.default_rng(1)
    true = np.concatenate([rng.normal(size=(3, 5, 3)), np.tile(IDENTITY_6D, (3, 5, 1)),
                           rng.uniform(0, 0.1, (3, 5, 1))], -1)
    pred = true.copy()
    pred[..., :3] += rng.normal(size=(3, 5, 3)) * 0.01
    pred[..., 3:9] = _rot_z_6d(25.0)
    pred[..., 9] += 0.004
    got = {k: np.asarray(v) for k, v in open_loop.chunk_errors(jnp.asarray(pred, jnp.float32),
                                                              jnp.asarray(true, jnp.float32)).items()}
    dist = np.linalg.norm(pred[..., :3] - true[..., :3], axis=-1) * 1e3
    np.testing.assert_allclose(got["pos_first_mm"], dist[:, 0], rtol=1e-4)
    np.testing.assert_allclose(got["pos_mean_mm"], dist.mean(1), rtol=1e-4)
    np.testing.assert_allclose(got["rot_mean_deg"], 25.0, atol=1e-2)
    np.testing.assert_allclose(got["width_mean_mm"], 4.0, atol=1e-3)
    assert "height_first_mm" not in got
    # the signed world-height error: the first action's offset projected on world z (a random camera pose)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3, 3)))  # (3, 3, 3): a random orthonormal frame per sample
    up = q[:, 2, :]  # row 2 of camera-to-world rotation = world z in camera coordinates
    got = open_loop.chunk_errors(jnp.asarray(pred, jnp.float32), jnp.asarray(true, jnp.float32),
                                jnp.asarray(up, jnp.float32))
    want = np.einsum("bi,bi->b", pred[:, 0, :3] - true[:, 0, :3], up) * 1e3
    np.testing.assert_allclose(np.asarray(got["height_first_mm"]), want, rtol=1e-4, atol=1e-3)


def test_evaluation_pipeline_turns_every_augmentation_off():
    from foarjax.data.augment import AugmentConfig

    trained = PipelineConfig(obs="state", augment=AugmentConfig(spatial=False, state_translation=0.04,
                                                                state_yaw_deg=20.0))
    seen = open_loop.evaluation_pipeline(trained).augment
    assert not (seen.spatial or seen.color or seen.state_motion)
    clouds = open_loop.evaluation_pipeline(PipelineConfig(augment=AugmentConfig())).augment
    assert not (clouds.spatial or clouds.color or clouds.state_motion)


def test_spread_frames():
    np.testing.assert_array_equal(open_loop.spread_frames(np.arange(10), 4), [0, 3, 6, 9])
    np.testing.assert_array_equal(open_loop.spread_frames(np.arange(3), 50), [0, 1, 2])
    with pytest.raises(ValueError, match="no step"):
        open_loop.spread_frames(np.zeros(0, int), 4)


def test_errors_on_a_dataset_equal_those_of_the_stored_actions(dataset):
    """A constant chunk against the demonstrated chunks (padded with each episode's last action)."""
    _, dataset = dataset
    norm = fixed_norm_stats()
    world = np.concatenate([[0.05, -0.02, 0.75], _rot_z_6d(40.0), [0.03]])
    chunk = np.asarray(normalize_actions(jnp.asarray(np.tile(world, (HORIZON, 1)), jnp.float32), norm))
    cfg = policy_preset("tiny", "foar")
    trained = TrainedPolicy(policy=ConstantPolicy(chunk=tuple(map(tuple, chunk.tolist()))), policy_cfg=cfg,
                            params={}, model_state={}, norm_stats=norm, pipeline_cfg=PIPELINE, task="peel",
                            task_overrides={}, step=0, checkpoint="", config={})
    out = open_loop.open_loop_errors(trained, dataset, frames=100, batch=16)
    # every step but each episode's last (68 frames, 5 batches, the last one padded)
    np.testing.assert_array_equal(out["frame_index"], np.r_[0:39, 40:69])
    actions, ends = dataset["action"], np.array([40, 70])
    for i, step in enumerate(out["frame_index"]):
        last = ends[np.searchsorted(ends, step, side="right")] - 1
        demo = actions[np.minimum(step + np.arange(HORIZON), last)]
        dist = np.linalg.norm(world[:3] - demo[:, :3], axis=-1) * 1e3
        assert out["pos_first_mm"][i] == pytest.approx(dist[0], rel=1e-3, abs=0.05)
        assert out["pos_mean_mm"][i] == pytest.approx(dist.mean(), rel=1e-3, abs=0.05)
        assert out["width_mean_mm"][i] == pytest.approx(np.abs(0.03 - demo[:, 9]).mean() * 1e3, abs=0.05)
        # identity camera pose: world up is the camera's z
        assert out["height_first_mm"][i] == pytest.approx((world[2] - demo[0, 2]) * 1e3, rel=1e-3, abs=0.05)
    np.testing.assert_allclose(out["rot_mean_deg"], 40.0, atol=0.05)
    np.testing.assert_array_equal(out["phase"], dataset["phase"][out["frame_index"]])
    summary = open_loop.summarize(out)
    assert summary["all"]["frames"] == 68 and set(summary["by_phase"]) == {"0", "1"}
    label = out["contact"] > 0.5
    assert 0 < label.sum() < label.size
    assert summary["all"]["contact_accuracy"] == pytest.approx(np.mean(~label))
    want_bce = -np.mean(np.where(label, np.log(0.25), np.log(0.75)))
    assert summary["all"]["contact_bce"] == pytest.approx(want_bce, rel=1e-5)
    table = open_loop.format_table(summary)
    assert "φ acc" in table and "dz0 mm" in table
    assert summary["all"]["height_first_mm"]["mean"] == pytest.approx(out["height_first_mm"].mean(), rel=1e-6)


def _untrained_rise_run(root, task="peel"):
    """A tiny RISE run folder with random weights whose training data is ``root``/data."""
    cfg = dataclasses.replace(policy_preset("tiny", "rise"), action_horizon=HORIZON)
    pipeline = dataclasses.replace(PIPELINE, image_size=cfg.image_size, ft_history=cfg.ft_history)
    return write_untrained_run(root, cfg, pipeline, task, make(task).cfg, step=5,
                               dataset={"path": os.path.join(root, "data")})


def test_cli_writes_json_and_rejects_another_tasks_data(dataset, tmp_path, capsys):
    data_dir, _ = dataset
    run_dir = _untrained_rise_run(str(tmp_path))
    code = openloop.main(["--ckpt", run_dir, "--data", data_dir, "--frames", "6", "--batch", "3"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "rise on peel, step 5, 6 steps of other demonstrations" in printed and "pos0 mm" in printed
    with open(os.path.join(run_dir, "openloop.json")) as f:
        result = json.load(f)
    assert result["policy"] == "rise" and result["all"]["frames"] == 6 and "contact_accuracy" not in result["all"]
    assert all(np.isfinite(result["per_frame"][name]).all() for name in open_loop.ERROR_NAMES)
    other = tmp_path / "chop_data"
    write_dataset(str(other), _episodes(np.random.default_rng(2)), task="chop", generator_config={})
    assert openloop.main(["--ckpt", run_dir, "--data", str(other)]) == 2
    assert "chop" in capsys.readouterr().err
