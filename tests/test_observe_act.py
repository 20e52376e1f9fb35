"""``observe`` / ``act`` / ``next_target``: what the evaluation loop does, and float64 numpy references for
the frames and units (depth in m back-projected into the camera frame, F/T rotated sample by sample from
the sensor into the camera frame, the normalized camera-frame chunk mapped to the world-frame target)."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.control import ReactiveConfig, init_controller
from foarjax.evaluation import FTHistory, act, next_target, observe, start_ft
from foarjax.evaluation.closed_loop import EvalConfig, episode_keys, make_closed_loop

from numpy_reference import quat_to_matrix
from test_evaluate import CAMERA, PEEL, POLICY_CFG, _trained

BATCH = 2


def _camera_pose(cfg):
    """(4, 4) float64 camera-to-world from position and look-at: x right, y down, z forward (OpenCV)."""
    forward = np.subtract(cfg.look_at, cfg.position)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, cfg.up)
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
    pose[:3, 3] = cfg.position
    return pose


@pytest.fixture(scope="module")
def trained():
    return _trained()


@pytest.fixture(scope="module")
def by_hand(trained):
    """The calls of docs/guides/policy_in_a_loop.md for the first control step, from the keys the loop
    derives for its episodes (reset key and render key of each episode key; the frame's key folds in t = 0)."""
    keys = episode_keys(0, BATCH)

    @jax.jit
    def first_step(keys):
        split = jax.vmap(jax.random.split)(keys)
        states = jax.vmap(PEEL.reset)(split[:, 0])
        ft = start_ft(PEEL, states, POLICY_CFG.ft_history)
        render_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(split[:, 1])
        seen = observe(PEEL, trained, states, ft, render_keys, jax.random.PRNGKey(0))
        phi, chunk = trained.policy.sample_fn(POLICY_CFG)(trained.params, trained.model_state, seen.obs,
                                                          jax.random.PRNGKey(1))
        ctrl, used = act(PEEL, trained, init_controller(ReactiveConfig(), BATCH), states, ft, phi, chunk,
                         mask=seen.finite)
        target, valid, _ = next_target(ctrl, states)
        _, depth = jax.vmap(PEEL.render)(states, render_keys)
        return dict(seen=seen, phi=phi, used=used, target=target, valid=valid, depth=depth, ft=ft,
                    reading=jax.vmap(PEEL.ft_reading)(states), ft_quat=states.ft_quat)

    return keys, jax.device_get(first_step(keys))


def test_the_loop_is_made_of_these_calls(trained, by_hand):
    keys, hand = by_hand
    cfg = EvalConfig(episodes=BATCH, batch=BATCH, max_steps=1, video_episodes=BATCH)
    out = jax.device_get(make_closed_loop(PEEL, trained, cfg)(keys))
    np.testing.assert_array_equal(out["frames"][:, 0], hand["seen"].rgb)
    np.testing.assert_allclose(out["trajectory"]["action"][:, 0], hand["target"], atol=1e-6)
    np.testing.assert_allclose(out["trajectory"]["phi_pred"][:, 0], hand["phi"], atol=1e-6)
    assert hand["used"].all() and hand["valid"].all() and hand["seen"].finite.all()
    assert out["metrics"]["nonfinite_obs"].tolist() == [0.0, 0.0]


def test_observe_cloud_is_the_depth_back_projected_in_metres(by_hand):
    """Every pixel is a point (num_points None), row-major; depth is metres (0 = no return); a point is kept
    where the depth is positive and its world position lies in the pipeline's workspace box."""
    _, hand = by_hand
    obs, depth = hand["seen"].obs, np.asarray(hand["depth"], np.float64)
    assert obs["cloud_xyz"].shape == (BATCH, CAMERA.height * CAMERA.width, 3)
    assert 0.3 < np.median(depth[depth > 0]) < 3.0, "depth is in metres, not millimetres"
    fy = 0.5 * CAMERA.height / np.tan(np.radians(CAMERA.fovy_deg) / 2)  # square pixels: fx = fy
    v, u = np.meshgrid(np.arange(CAMERA.height), np.arange(CAMERA.width), indexing="ij")
    z = depth.reshape(BATCH, -1)
    points = np.stack([(u.ravel() - (CAMERA.width - 1) / 2) / fy * z, (v.ravel() - (CAMERA.height - 1) / 2) / fy * z,
                       z], axis=-1)
    pose = _camera_pose(CAMERA)
    world = points @ pose[:3, :3].T + pose[:3, 3]
    inside = np.all((world >= (0.2, -0.45, 0.006)) & (world <= (0.85, 0.4, 0.6)), axis=-1) & (z > 0)
    np.testing.assert_array_equal(obs["cloud_mask"], inside)
    assert inside.any()
    np.testing.assert_allclose(obs["cloud_xyz"][inside], points[inside], atol=1e-5)
    assert np.all(obs["cloud_xyz"][~inside] == 0)
    np.testing.assert_allclose(obs["cloud_rgb"], hand["seen"].rgb.reshape(BATCH, -1, 3) / 255.0, atol=1e-6)
    assert obs["image"].shape == (BATCH, POLICY_CFG.image_size, POLICY_CFG.image_size, 3)


def test_start_ft_rotates_every_sample_into_the_camera_frame(trained, by_hand):
    _, hand = by_hand
    ft: FTHistory = hand["ft"]
    reading = np.asarray(hand["reading"], np.float64)  # (B, 10, 6) sensor frame, N and N·m
    cam_rot = _camera_pose(CAMERA)[:3, :3]
    want = np.empty_like(reading)
    for b in range(BATCH):
        for i in range(reading.shape[1]):
            rot = cam_rot.T @ quat_to_matrix(hand["ft_quat"][b, i])  # sensor -> world -> camera
            want[b, i] = np.concatenate([rot @ reading[b, i, :3], rot @ reading[b, i, 3:]])
    assert ft.camera.shape == (BATCH, POLICY_CFG.ft_history, 6)
    np.testing.assert_allclose(ft.camera[:, -10:], want, atol=1e-4)
    np.testing.assert_array_equal(ft.camera[:, :-10], np.broadcast_to(ft.camera[:, -10:-9],
                                                                      (BATCH, POLICY_CFG.ft_history - 10, 6)))
    np.testing.assert_allclose(ft.latest, reading[:, -1], atol=1e-5)
    np.testing.assert_allclose(ft.tare, reading.mean(axis=1), atol=1e-5)
    # the observation divides the camera-frame history by the norm stats' ft_scale
    np.testing.assert_allclose(hand["seen"].obs["ft"], ft.camera / np.asarray(trained.norm_stats["ft_scale"]),
                               rtol=1e-6, atol=1e-7)


def test_act_maps_the_normalized_camera_chunk_to_the_world_target(trained, by_hand):
    """The first target of a fresh controller is the chunk's first entry: x_cam = (x' + 1) / 2 (max - min) + min,
    then p_world = R p_cam + c and R_world = R R_cam (camera pose (R, c)); the width is not rotated."""
    _, hand = by_hand
    chunk = np.asarray(trained.params["chunk"][:, 0], np.float64)  # (B, 10) normalized camera frame
    norm = trained.norm_stats
    low = np.append(norm["trans_min"], norm["width_min"])
    high = np.append(norm["trans_max"], norm["width_max"])
    metric = (np.concatenate([chunk[:, :3], chunk[:, 9:]], axis=-1) + 1) / 2 * (high - low) + low
    pose = _camera_pose(CAMERA)
    pos = metric[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    rows = chunk[:, 3:9].reshape(BATCH, 2, 3)
    rot_cam = np.concatenate([rows, np.cross(rows[:, 0], rows[:, 1])[:, None]], axis=1)
    rot_world = pose[:3, :3] @ rot_cam
    want = np.concatenate([pos, rot_world[:, :2].reshape(BATCH, 6), metric[:, 3:]], axis=-1)
    np.testing.assert_allclose(hand["target"], want, atol=2e-5)


class _StubData(NamedTuple):
    site_xpos: jnp.ndarray


class _StubState(NamedTuple):
    """What ``act`` and ``next_target`` read of a task state: the sites (the TCP) and the previous target."""

    data: _StubData
    prev_target: jnp.ndarray


def test_act_leaves_out_masked_and_nonfinite_chunks(trained):
    """Env 0 is masked (a non-finite observation), env 1's chunk holds a NaN, env 2's is used: only env 2
    gets a target from its chunk; the others hold their previous target."""
    chunk = jnp.concatenate([trained.params["chunk"], trained.params["chunk"][:1]]).at[1, 3, 0].set(jnp.nan)
    prev = jnp.arange(30, dtype=jnp.float32).reshape(3, 10)
    states = _StubState(_StubData(jnp.zeros((3, PEEL.robot.tcp_site + 1, 3), jnp.float32)), prev)
    zeros = jnp.zeros((3, 6), jnp.float32)
    ft = FTHistory(camera=jnp.zeros((3, POLICY_CFG.ft_history, 6)), latest=zeros, tare=zeros, bad=jnp.zeros(3, bool))
    ctrl, used = act(PEEL, trained, init_controller(ReactiveConfig(), 3), states, ft, jnp.zeros(3), chunk,
                     mask=jnp.array([False, True, True]))
    assert np.asarray(used).tolist() == [False, False, True]
    target, valid, _ = next_target(ctrl, states)
    assert np.asarray(valid).tolist() == [False, False, True]
    np.testing.assert_array_equal(target[:2], prev[:2])
    assert np.all(np.isfinite(target))
