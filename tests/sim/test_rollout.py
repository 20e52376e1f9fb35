"""Batched expert rollout: interface fields, shapes and dtypes, determinism, frames."""

import jax.numpy as jnp
import numpy as np
import pytest

import foarjax.sim as sim
from foarjax.common.geometry import matrix_to_rotation_6d, quat_to_matrix, rotation_6d_to_matrix
from foarjax.sim.camera import CameraConfig
from foarjax.common.geometry import camera_target_to_world, world_target_to_camera
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds, make_collector

H, W, T, E = 6, 8, 2, 2


@pytest.fixture(scope="module")
def task():
    return sim.make("wipe", camera=CameraConfig(width=W, height=H))


@pytest.fixture(scope="module")
def collector(task):
    return make_collector(task, render=True, steps=T)


@pytest.fixture(scope="module")
def episodes(task, collector):
    return collect_expert_episodes(task, keys_from_seeds([3, 4]), seeds=[3, 4], collector=collector)


def test_fields_shapes_and_dtypes(episodes):
    expected = {
        "rgb": ((E, T, H, W, 3), np.uint8), "depth": ((E, T, H, W), np.uint16),
        "ee_pos": ((E, T, 3), np.float32), "ee_quat": ((E, T, 4), np.float32),
        "gripper_width": ((E, T), np.float32), "action": ((E, T, 10), np.float32),
        "progress": ((E, T), np.float32), "phase": ((E, T), np.int32),
        "ft": ((E, 10 * T, 6), np.float32), "ft_time": ((E, 10 * T), np.float32),
        "ft_sensor_quat": ((E, 10 * T, 4), np.float32), "seed": ((E,), np.int64), "length": ((E,), np.int32),
        "intrinsics": ((E, 3, 3), np.float32), "cam_to_world": ((E, 4, 4), np.float32),
        "score": ((E,), np.float32), "success": ((E,), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        value = np.asarray(episodes[name])
        assert value.shape == shape, name
        assert value.dtype == dtype, name
    np.testing.assert_array_equal(episodes["seed"], [3, 4])
    np.testing.assert_array_equal(np.asarray(episodes["length"]), [T, T])  # not done after T steps
    np.testing.assert_allclose(np.asarray(episodes["ft_time"][0]), 0.01 * np.arange(1, 10 * T + 1), atol=1e-6)
    assert np.all(np.isfinite(np.asarray(episodes["ft"])))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(episodes["ee_quat"]), axis=-1), 1.0, atol=1e-5)
    assert np.asarray(episodes["depth"]).max() > 0  # the camera sees the scene


def test_same_keys_give_identical_episodes(task, collector, episodes):
    again = collect_expert_episodes(task, keys_from_seeds([3, 4]), seeds=[3, 4], collector=collector)
    for name in episodes:
        np.testing.assert_array_equal(np.asarray(episodes[name]), np.asarray(again[name]), err_msg=name)
    assert not np.array_equal(np.asarray(episodes["ft"][0]), np.asarray(episodes["ft"][1]))


def test_pose_and_action_frames(episodes):
    # episodes start at the home pose: TCP pointing down (TCP rotation diag(1, -1, -1))
    rot = np.asarray(quat_to_matrix(episodes["ee_quat"][:, 0]))
    np.testing.assert_allclose(rot, np.tile(np.diag([1.0, -1.0, -1.0]), (E, 1, 1)), atol=1e-4)
    # actions are camera-frame targets: back in the world they lie within one step's travel of the TCP
    world = np.asarray(camera_target_to_world(episodes["action"][:, 0], episodes["cam_to_world"][0]))
    assert np.all(np.linalg.norm(world[:, :3] - np.asarray(episodes["ee_pos"][:, 0]), axis=-1) < 0.03)


def test_camera_frame_conversion_against_numpy():
    rng = np.random.default_rng(0)
    rot_wc = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rot_wc *= np.linalg.det(rot_wc)
    cam = np.eye(4)
    cam[:3, :3], cam[:3, 3] = rot_wc, rng.normal(size=3)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rot *= np.linalg.det(rot)
    pos = rng.normal(size=3)
    target = np.concatenate([pos, np.asarray(matrix_to_rotation_6d(jnp.asarray(rot))), [0.03]]).astype(np.float32)
    out = np.asarray(world_target_to_camera(jnp.asarray(target), jnp.asarray(cam, jnp.float32)))
    np.testing.assert_allclose(out[:3], rot_wc.T @ (pos - cam[:3, 3]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rotation_6d_to_matrix(jnp.asarray(out[3:9]))), rot_wc.T @ rot, atol=1e-5)
    assert out[9] == pytest.approx(0.03)
    back = np.asarray(camera_target_to_world(jnp.asarray(out), jnp.asarray(cam, jnp.float32)))
    np.testing.assert_allclose(back, target, atol=1e-5)


def test_bad_inputs_raise(task):
    with pytest.raises(ValueError, match="keys"):
        collect_expert_episodes(task, jnp.zeros((2, 3), jnp.uint32), render=False)
    with pytest.raises(ValueError, match="unknown expert option"):
        make_collector(task, expert_overrides={"grasp_knowlege": "true"})
