"""NaN/Inf inputs: the checked sampler names the field and what to do, the jitted evaluation loop counts
non-finite observations and keeps every executed action finite, and sparse-encoder overflow is counted
on every training step and summed up at the end of training."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import policy
from foarjax.data.normalize import compute_state_stats
from foarjax.data.pipeline import PipelineConfig
from foarjax.evaluation.closed_loop import EvalConfig, chunk_to_world, episode_keys, make_closed_loop
from foarjax.evaluation.interface import observation_finite
from foarjax.nn.sparse import overflow_strides
from foarjax.policy.synthetic import synthetic_batch
from foarjax.sim.camera import camera_to_world
from foarjax.sim.tasks.peel import PeelTask
from foarjax.training import report
from foarjax.training.step import TrainConfig, init_train_state, make_train_step, sparse_overflow_metrics

from test_evaluate import CAMERA, PEEL, POLICY_CFG, _trained, reset_peel


# --- the checked entry point ------------------------------------------------------------------------

def _obs(cfg, batch=3):
    return jax.tree_util.tree_map(np.array, synthetic_batch(jax.random.PRNGKey(0), cfg, batch, 64, training=False))


@pytest.mark.parametrize("field, index, hint", [
    ("cloud_xyz", (1, 5, 0), "cloud_mask=False"),
    ("ft", (2, 0, 3), "last finite one"),
    ("image", (0, 1, 1, 0), "RGB in \\[0, 1\\]"),
])
def test_checked_sample_names_the_field_the_samples_and_what_to_do(field, index, hint):
    """``Policy.sample`` checks on the host before anything is jitted: one line with the field, how many
    values in which samples, and a hint (the weights are never touched, so None will do)."""
    cfg = policy.policy_preset("tiny", "foar")
    obs = _obs(cfg)
    obs[field][index] = np.nan if field != "image" else np.inf
    with pytest.raises(ValueError, match=rf"^{field}: contains 1 NaN/Inf value\(s\) in sample\(s\) \[{index[0]}\] "
                                         rf"of 3; .*{hint}") as err:
        policy.get("foar").sample(None, None, cfg, obs, jax.random.PRNGKey(0))
    assert "\n" not in str(err.value)


def test_checked_sample_of_a_state_policy():
    cfg = dataclasses.replace(policy.policy_preset("tiny", "rise"), obs="state", state_dim=7)
    obs = _obs(cfg, batch=12)
    obs["state"][[3, 4, 5, 6, 7, 8, 9, 10, 11], 2] = -np.inf
    with pytest.raises(ValueError, match=r"^state: contains 9 NaN/Inf value\(s\) in sample\(s\) "
                                         r"\[3, 4, 5, 6, 7, 8, 9, 10, \.\.\.\] of 12; the simulation"):
        policy.get("rise").sample(None, None, cfg, obs, jax.random.PRNGKey(0))


def test_observation_finite_per_environment():
    obs = {"cloud_xyz": np.zeros((3, 4, 3), np.float32), "cloud_mask": np.ones((3, 4), bool),
           "ft": np.zeros((3, 5, 6), np.float32)}
    obs["ft"][2, 4, 5] = np.nan
    obs["cloud_xyz"][0, 1, 2] = -np.inf
    assert np.asarray(observation_finite(obs)).tolist() == [False, True, False]


# --- the jitted evaluation loop ---------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StateChunkPolicy:
    """Stand-in state policy: φ from the F/T history, the chunk params["chunk"] plus 0 x the state, so that a
    NaN state reaching the sampler makes a NaN chunk."""

    name: str = "foar"

    def sample_fn(self, cfg):
        def sample(params, state, obs, key):
            phi = jnp.clip(jnp.mean(jnp.abs(obs["ft"][..., 2]), axis=1), 0.0, 1.0)
            return phi, params["chunk"] + 0.0 * jnp.sum(obs["state"], axis=1)[:, None, None]
        return sample


class DivergingStatePeel(PeelTask):
    """Peel whose state observation is NaN at control step 8 (the second inference) of every episode."""

    def observe_state(self, state):
        return jnp.where(state.step == 8, jnp.nan, super().observe_state(state))


def test_nonfinite_state_observation_is_counted_and_its_chunk_skipped():
    """At step 8 the state is NaN: the loop counts it per episode, the policy sees zeros instead, and that
    step's chunk is not executed: steps 8-15 run out the step-0 chunk alone (no ensemble with a step-8
    chunk), and every action stays finite."""
    trained = _trained()
    states = jax.vmap(reset_peel)(jax.random.split(jax.random.PRNGKey(5), 4))
    norm = dict(trained.norm_stats, **compute_state_stats(np.asarray(jax.vmap(PEEL.observe_state)(states))))
    cfg = dataclasses.replace(POLICY_CFG, obs="state", state_dim=PEEL.state_dim)
    pipeline = PipelineConfig(image_size=cfg.image_size, ft_history=cfg.ft_history, horizon=cfg.action_horizon,
                              obs="state")
    trained = trained._replace(policy=StateChunkPolicy(), policy_cfg=cfg, pipeline_cfg=pipeline, norm_stats=norm)
    task = DivergingStatePeel(PEEL.cfg)
    out = jax.device_get(make_closed_loop(task, trained, EvalConfig(episodes=2, batch=2, max_steps=17))(
        episode_keys(0, 2)))
    metrics, traj = out["metrics"], out["trajectory"]
    assert metrics["nonfinite_obs"].tolist() == [1.0, 1.0]
    assert metrics["action_fault"].tolist() == [0.0, 0.0] and metrics["nonfinite_ft"].tolist() == [0.0, 0.0]
    assert np.all(np.isfinite(traj["action"])) and traj["valid"].all()
    chunk = np.asarray(chunk_to_world(trained.params["chunk"][0], norm, camera_to_world(CAMERA)))
    np.testing.assert_allclose(traj["action"][:, :16], np.broadcast_to(chunk[:16], (2, 16, 10)), atol=1e-5)
    # the step-16 chunk (a finite state again) is ensembled with what is left of the step-0 one
    assert not np.allclose(traj["action"][:, 16], chunk[16], atol=1e-5)


# --- sparse-encoder overflow in training ------------------------------------------------------------

def _dense_and_sparse_clouds():
    """Cloud 0: 1000 points in 1000 voxels of 5 mm, over the tiny encoder's stride-1 capacity (512) and its
    stride-2 one (256); cloud 1: 40 points that fit everywhere."""
    rng = np.random.default_rng(4)
    grid = np.stack(np.meshgrid(*[np.arange(20)] * 3, indexing="ij"), -1).reshape(-1, 3)
    dense = (grid[rng.permutation(len(grid))[:1000]] + 0.5) * 0.005 + np.array([0.0, 0.0, 0.5])
    xyz = np.stack([dense, np.pad(dense[:40], ((0, 960), (0, 0)))]).astype(np.float32)
    return {"cloud_xyz": xyz, "cloud_mask": np.stack([np.ones(1000, bool), np.arange(1000) < 40])}


def test_sparse_overflow_is_counted_per_step_and_summarized():
    cfg = policy.policy_preset("tiny", "foar")
    batch = _dense_and_sparse_clouds()
    step_metrics = jax.jit(lambda b: sparse_overflow_metrics(cfg, b))
    over = step_metrics(batch)
    fits = step_metrics({k: v[1:] for k, v in batch.items()})
    assert overflow_strides(cfg.point_encoder, over["sparse_overflow_levels"]) == [1, 2]
    assert float(over["sparse_overflow"]) == 2.0
    assert float(fits["sparse_overflow"]) == 0.0 and float(fits["sparse_overflow_levels"]) == 0.0
    tally = None
    for metrics in (over, fits, over, fits, fits):
        tally = report.tally_sparse_overflow(tally, metrics)
    line = report.sparse_overflow_summary(cfg, tally)
    assert line.startswith("sparse encoder capacity overflow in 2 of 5 steps (stride 1 in 2, stride 2 in 2)")
    assert "point_encoder.capacity" in line
    assert report.sparse_overflow_summary(cfg, report.tally_sparse_overflow(None, fits)) is None
    assert report.tally_sparse_overflow(None, {"loss": 1.0}) is None  # a policy without a cloud
    table = report.summary_table({"final": {"loss": 0.5}, "first_step": 0, "steps": 5, "run_dir": "r",
                                  "setup_s": 1.0, "total_s": 2.0, "devices": 1, "device": "cpu", "dataset": "d",
                                  "sparse_overflow": line})
    assert "sparse overflow  sparse encoder capacity overflow in 2 of 5 steps" in table


@pytest.mark.parametrize("name, has_metric", [("foar", True), ("dp", False)])
def test_train_step_reports_sparse_overflow_for_cloud_policies(name, has_metric):
    """The metric is part of the jitted step's outputs (traced abstractly here: nothing is compiled)."""
    cfg = policy.policy_preset("tiny", name)
    train_cfg = TrainConfig(total_steps=10, warmup_steps=1, batch_size=2)
    state = jax.eval_shape(lambda: init_train_state(policy.get(name), cfg, train_cfg))
    batch = jax.eval_shape(lambda: synthetic_batch(jax.random.PRNGKey(0), cfg, 2, 64))
    _, metrics = jax.eval_shape(make_train_step(policy.get(name), cfg, train_cfg), state, batch)
    assert ("sparse_overflow" in metrics and "sparse_overflow_levels" in metrics) == has_metric
    if has_metric:
        assert metrics["sparse_overflow"].shape == () and metrics["sparse_overflow"].dtype == jnp.float32
