"""Closed-loop evaluation: the jitted loop's schedule, F/T history, switches, NaN handling and frames.

The loop tests drive the real task (peel, 32x24 camera, a few control steps) with a deterministic
stand-in policy so that every reactive switch compiles in seconds; the trained-policy path (the real
tiny FoAR network) is exercised end to end by tests/test_rollout_cli.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import sim
from foarjax.control import EnsembleConfig, ReactiveConfig
from foarjax.data.normalize import fixed_norm_stats
from foarjax.data.pipeline import PipelineConfig
from foarjax.evaluation.closed_loop import (EvalConfig, chunk_to_world, episode_keys, fill_nonfinite, inference_keys,
                                            init_ft_history, make_closed_loop, make_eval_task, push_ft_history,
                                            reactive_config, world_to_chunk)
from foarjax.common.geometry import matrix_to_rotation_6d
from foarjax.policy import policy_preset
from foarjax.runs.artifacts import TrainedPolicy
from foarjax.sim.camera import CameraConfig, camera_to_world
from foarjax.sim.tasks.peel import PeelTask

CAMERA = CameraConfig(width=32, height=24)
STEPS = 17
POLICY_CFG = policy_preset("tiny", "foar")


@dataclasses.dataclass(frozen=True)
class ChunkPolicy:
    """Stand-in policy: φ = mean of the normalized F/T history's |Fz| (in [0, 1) for the test's loads),
    chunk = params["chunk"] (B, T_a, 10), one per env. Exercises the loop, not a network. With
    params["phi_from_key"] present, φ is instead a uniform draw in [0, 0.5) from the sampler's key, one per
    env: φ then shows which x_T the diffusion head would have started from."""

    name: str = "foar"

    def sample_fn(self, cfg):
        def sample(params, state, obs, key):
            phi = jnp.clip(jnp.mean(jnp.abs(obs["ft"][..., 2]), axis=1), 0.0, 1.0)
            if "phi_from_key" in params:
                phi = 0.5 * jax.random.uniform(key, phi.shape)
            return phi, params["chunk"]
        return sample


PEEL = sim.make("peel", camera=CAMERA)
# Jitted once for the module: MJX's reset run op by op compiles each op separately (~35 s on 2 CPU cores).
reset_peel = jax.jit(PEEL.reset)


def _trained():
    """The stand-in policy on peel, with one slowly rising chunk (finite, reachable) per env for two envs."""
    norm = fixed_norm_stats()
    home = np.asarray(reset_peel(jax.random.PRNGKey(0)).prev_target)
    chunk = np.repeat(home[None], POLICY_CFG.action_horizon, 0)
    chunk[:, 2] += np.linspace(0.0, 0.02, POLICY_CFG.action_horizon)
    chunk = world_to_chunk(jnp.asarray(chunk), norm, camera_to_world(CAMERA))
    pipeline = PipelineConfig(image_size=POLICY_CFG.image_size, ft_history=POLICY_CFG.ft_history,
                              horizon=POLICY_CFG.action_horizon)
    return TrainedPolicy(policy=ChunkPolicy(), policy_cfg=POLICY_CFG, params={"chunk": jnp.stack([chunk, chunk])},
                         model_state={}, norm_stats=norm, pipeline_cfg=pipeline, task="peel",
                         task_overrides={"camera": CAMERA}, step=0, checkpoint="", config={})


class NanFTPeel(PeelTask):
    """Peel whose sensor returns NaN during control step 3 of every episode (a dropped packet)."""

    def ft_reading(self, state):
        reading = super().ft_reading(state)
        return jnp.where(state.step == 3, jnp.nan, reading)


@pytest.fixture(scope="module")
def trained():
    return _trained()


@pytest.fixture(scope="module")
def reactive_run(trained):
    cfg = EvalConfig(episodes=2, batch=2, max_steps=STEPS, video_episodes=1, record_ft=True)
    return jax.device_get(make_closed_loop(PEEL, trained, cfg)(episode_keys(0, 2)))


def test_shapes_and_finite_metrics(reactive_run):
    out = reactive_run
    for name, value in out["metrics"].items():
        assert value.shape == (2,), name
        assert np.all(np.isfinite(value)), name
    traj = out["trajectory"]
    assert traj["action"].shape == (2, STEPS, 10)
    for name in ("phi", "phi_pred", "force_norm", "torque_norm", "valid", "shifted", "use_contact", "progress",
                 "protective_stop"):
        assert traj[name].shape == (2, STEPS), name
    # the measured TCP follows the executed target (the stand-in chunk rises 2 cm, slowly)
    assert traj["tcp_pos"].shape == (2, STEPS, 3)
    assert np.max(np.abs(traj["tcp_pos"][:, -1] - traj["action"][:, -1, :3])) < 0.01
    assert np.all(np.isfinite(traj["action"])) and np.all(traj["valid"])
    frames = out["frames"]
    assert frames.shape == (1, 3, CAMERA.height, CAMERA.width, 3) and frames.dtype == np.uint8
    assert np.all(frames.reshape(3, -1).max(axis=1) > 0), "every inference step's frame was recorded"
    assert out["metrics"]["ft_fault"].tolist() == [0, 0] and out["metrics"]["action_fault"].tolist() == [0, 0]
    assert out["metrics"]["nonfinite_ft"].tolist() == [0, 0] and out["metrics"]["nonfinite_obs"].tolist() == [0, 0]


def test_inference_exactly_every_eighth_step(reactive_run):
    inferred = reactive_run["trajectory"]["inferred"]
    assert np.flatnonzero(inferred).tolist() == [0, 8, 16]
    assert int(reactive_run["inference_count"]) == 3  # the lax.cond's inference branch ran three times
    # φ changes only at inference steps (it is held in between)
    phi = reactive_run["trajectory"]["phi"]
    assert np.all(phi[:, 1:8] == phi[:, :1]) and np.all(phi[:, 9:16] == phi[:, 8:9])


def test_executed_action_follows_the_chunk(reactive_run, trained):
    """No shift fires (φ < δ_φ), so the ensemble averages identical chunks: step t executes chunk[t - s]."""
    chunk = np.asarray(chunk_to_world(trained.params["chunk"][0], trained.norm_stats, camera_to_world(CAMERA)))
    action = reactive_run["trajectory"]["action"]
    assert np.all(reactive_run["trajectory"]["phi"] < 0.9)
    expected = []
    for t in range(16):
        if t < 8:
            expected.append(chunk[t])
        else:  # the "act" weights exp(-0.01 age): the chunk from step 8 weighs more than the one from step 0
            w_old, w_new = np.exp(-0.01 * t), np.exp(-0.01 * (t - 8))
            expected.append((w_old * chunk[t] + w_new * chunk[t - 8]) / (w_old + w_new))
    np.testing.assert_allclose(action[:, :16], np.broadcast_to(np.stack(expected), (2, 16, 10)), atol=1e-5)


def test_ft_history_holds_latest_samples_oldest_first(reactive_run):
    samples = reactive_run["ft_samples"]  # (B, T, 10, 6) camera frame
    flat = samples.reshape(2, STEPS * 10, 6)
    np.testing.assert_array_equal(reactive_run["ft_history"], flat[:, -POLICY_CFG.ft_history:])


def test_push_and_init_history_against_numpy():
    rng = np.random.default_rng(1)
    history = rng.normal(size=(3, 7, 6)).astype(np.float32)
    new = rng.normal(size=(3, 4, 6)).astype(np.float32)
    np.testing.assert_array_equal(push_ft_history(jnp.asarray(history), jnp.asarray(new)),
                                  np.concatenate([history[:, 4:], new], axis=1))
    first = rng.normal(size=(3, 4, 6)).astype(np.float32)
    expected = np.concatenate([np.repeat(first[:, :1], 3, axis=1), first], axis=1)
    np.testing.assert_array_equal(init_ft_history(jnp.asarray(first), 7), expected)
    np.testing.assert_array_equal(init_ft_history(jnp.asarray(first), 2), first[:, 2:])


def test_fill_nonfinite_holds_last_finite_sample():
    rng = np.random.default_rng(2)
    samples = rng.normal(size=(2, 5, 6)).astype(np.float32)
    previous = rng.normal(size=(2, 6)).astype(np.float32)
    samples[0, 0, 3] = np.nan
    samples[0, 2:4, 1] = np.inf
    filled, bad = fill_nonfinite(jnp.asarray(samples), jnp.asarray(previous))
    expected = samples.copy()
    expected[0, 0] = previous[0]
    expected[0, 2] = expected[0, 3] = samples[0, 1]
    np.testing.assert_array_equal(filled, expected)
    assert np.asarray(bad).tolist() == [True, False]


def test_chunk_camera_world_round_trip_and_reference():
    rng = np.random.default_rng(3)
    norm = fixed_norm_stats()
    cam = np.asarray(camera_to_world(CAMERA), np.float64)
    rots = np.linalg.qr(rng.normal(size=(2, 20, 3, 3)))[0]
    world = np.concatenate([rng.uniform(0.2, 0.7, size=(2, 20, 3)),
                            np.asarray(matrix_to_rotation_6d(jnp.asarray(rots, jnp.float32))),
                            rng.uniform(0.0, 0.1, size=(2, 20, 1))], axis=-1)
    chunk = world_to_chunk(jnp.asarray(world, jnp.float32), norm, jnp.asarray(cam, jnp.float32))
    # float64 reference: p_cam = R^T (p - c), then x' = (x - min) / (max - min) * 2 - 1
    p_cam = np.einsum("ji,btj->bti", cam[:3, :3], world[..., :3] - cam[:3, 3])
    low, high = np.asarray(norm["trans_min"]), np.asarray(norm["trans_max"])
    np.testing.assert_allclose(chunk[..., :3], (p_cam - low) / (high - low) * 2 - 1, atol=2e-5)
    r_cam = np.einsum("ji,btjk->btik", cam[:3, :3], rots)
    np.testing.assert_allclose(chunk[..., 3:9], r_cam[..., :2, :].reshape(2, 20, 6), atol=2e-5)
    back = chunk_to_world(chunk, norm, jnp.asarray(cam, jnp.float32))
    np.testing.assert_allclose(back, world, atol=5e-5)


# "off" in every run; "phi1" and "detect" compile a closed loop each (~1.5 min on a 2-core CPU): with -m slow
@pytest.mark.parametrize("switch", ["off", pytest.param("phi1", marks=pytest.mark.slow),
                                    pytest.param("detect", marks=pytest.mark.slow)])
def test_reactive_switches(trained, switch):
    """Each ablation switch; "off" also feeds env 1 a NaN chunk and draws the sampler's noise once per
    episode (``noise="episode"``), "phi1" draws it fresh at every inference (φ_pred shows the draw), "detect"
    runs a sensor that drops out. "phi1" runs its 9 steps as three jitted calls of 3 (steps_per_call): the
    step-8 checks below read the third call, so its step clock must have continued across the calls."""
    task = NanFTPeel(PEEL.cfg) if switch == "detect" else PEEL
    if switch == "off":
        trained = trained._replace(params={"chunk": trained.params["chunk"].at[1, 0, 0].set(jnp.nan),
                                           "phi_from_key": jnp.zeros(())})
    if switch == "phi1":
        trained = trained._replace(params=dict(trained.params, phi_from_key=jnp.zeros(())))
    keys = episode_keys(1, 2)
    cfg = EvalConfig(episodes=2, batch=2, max_steps=9, video_episodes=0, reactive=reactive_config(switch),
                     steps_per_call=3 if switch == "phi1" else None, noise="episode" if switch == "off" else "fresh")
    out = jax.device_get(make_closed_loop(task, trained, cfg)(keys))
    traj, metrics = out["trajectory"], out["metrics"]
    assert all(np.all(np.isfinite(v)) for v in metrics.values())
    assert np.all(np.isfinite(traj["action"])) and np.all(np.isfinite(traj["force_norm"]))
    assert out["frames"].shape == (0, 2, CAMERA.height, CAMERA.width, 3)
    if switch == "off":
        assert not traj["use_contact"].any() and not traj["shifted"].any()
        # env 1's chunk is not finite: never added, nothing valid, the reset target is held
        assert metrics["action_fault"].tolist() == [0.0, 1.0]
        assert traj["valid"][0].all() and not traj["valid"][1].any()
        home = np.asarray(reset_peel(jax.random.split(keys[1])[0]).prev_target)
        np.testing.assert_allclose(traj["action"][1], np.broadcast_to(home, (9, 10)), atol=1e-6)
        # one noise draw per episode: the inference at step 8 started from the same x_T as the one at step 0
        assert 0.0 < traj["phi_pred"][0, 0] < 0.5 and traj["phi_pred"][0, 8] == traj["phi_pred"][0, 0]
    if switch == "phi1":
        assert np.flatnonzero(traj["inferred"]).tolist() == [0, 8]
        assert np.all(traj["phi"] == 1.0) and traj["use_contact"].all()
        # fresh noise: each inference draws its own x_T (per env)
        pred = traj["phi_pred"]
        assert pred[0, 0] != pred[0, 8] and pred[1, 8] != pred[0, 8] and np.all((pred >= 0) & (pred < 0.5))
        # φ = 1 with a weak contact (tared |F| < 8 N, |τ| < 5 N·m at the inference step) shifts the chunk
        assert traj["shifted"][:, 0].all()  # at step 0 the tared reset reading is ~0 N: weak
        weak8 = (traj["force_norm"][:, 7] < 8.0) & (traj["torque_norm"][:, 7] < 5.0)
        np.testing.assert_array_equal(traj["shifted"][:, 8], weak8)
    if switch == "detect":
        strong8 = (traj["force_norm"][:, 7] >= 8.0) | (traj["torque_norm"][:, 7] >= 5.0)
        np.testing.assert_array_equal(traj["phi"][:, 8], strong8.astype(np.float32))
        assert not traj["shifted"].any()
        # the NaN readings of the third control step are replaced by the last finite sample and flag the episodes
        assert metrics["ft_fault"].tolist() == [1.0, 1.0]
        assert metrics["nonfinite_ft"].tolist() == [1.0, 1.0]  # one control step's reading, counted once
        np.testing.assert_array_equal(traj["force_norm"][:, 2], traj["force_norm"][:, 1])


def test_clear_errors(trained):
    with pytest.raises(ValueError, match="trained on task 'wipe'"):
        make_closed_loop(PEEL, trained._replace(task="wipe"), EvalConfig())
    with pytest.raises(ValueError, match="wipe_general only"):
        make_eval_task(trained, EvalConfig(disturbance="move"))
    with pytest.raises(ValueError, match="unknown reactive switch"):
        reactive_config("sometimes")
    with pytest.raises(ValueError, match="unknown mode 'median'"):
        reactive_config("on", ensemble="median")
    with pytest.raises(ValueError, match="inference_every must be >= 1"):
        reactive_config("on", inference_every=0)
    assert reactive_config("off", inference_every=2, ensemble="avg") == ReactiveConfig(
        mode="no_reactive", inference_every=2, ensemble=EnsembleConfig(mode="avg"))
    assert reactive_config("on") == ReactiveConfig()  # no overrides: the authors' constants
    assert reactive_config("on", ensemble="act", ensemble_k=0.3) == ReactiveConfig(ensemble=EnsembleConfig(k=0.3))
    assert reactive_config("on", ensemble="avg", ensemble_k=0.3).ensemble == EnsembleConfig(mode="avg", k=0.3)
    with pytest.raises(ValueError, match="EnsembleConfig.k must be a finite number"):
        reactive_config("on", ensemble_k=float("nan"))
    assert reactive_config("on", contact_k=1.0, epsilon=0.0) == ReactiveConfig(contact_k=1.0, epsilon=0.0)
    with pytest.raises(ValueError, match="EvalConfig.noise: unknown 'sometimes'"):
        EvalConfig(noise="sometimes")
    with pytest.raises(ValueError, match="disturbance"):
        EvalConfig(disturbance="earthquake")
    with pytest.raises(ValueError, match="episodes and batch"):
        EvalConfig(episodes=0)
    with pytest.raises(ValueError, match="must match the policy"):
        make_closed_loop(PEEL, trained, EvalConfig(reactive=ReactiveConfig(
            ensemble=dataclasses.replace(ReactiveConfig().ensemble, action_dim=7))))
    run = make_closed_loop(PEEL, trained, EvalConfig(max_steps=1))
    with pytest.raises(ValueError, match="keys: expected shape"):
        run(jnp.zeros((2, 3), jnp.uint32))


def test_inference_keys_fresh_or_once_per_episode():
    policy_key = jax.random.PRNGKey(5)
    fresh = [inference_keys(policy_key, t, "fresh") for t in (0, 8, 16)]
    once = [inference_keys(policy_key, t, "episode") for t in (0, 8, 16)]
    for keys in (fresh, once):  # the observation's key (point-cloud subsampling) is new at every inference
        assert len({tuple(np.asarray(k[0]).tolist()) for k in keys}) == 3
    assert len({tuple(np.asarray(k[1]).tolist()) for k in fresh}) == 3
    assert len({tuple(np.asarray(k[1]).tolist()) for k in once}) == 1
    np.testing.assert_array_equal(fresh[1][0], once[1][0])  # "episode" changes the sampler's key alone
    assert not np.array_equal(once[0][1], fresh[0][1])
    assert not np.array_equal(once[0][1], once[0][0])
