import numpy as np
import jax.numpy as jnp

from foarjax.common import geometry
from numpy_reference import euler_to_matrix as _np_euler


def test_euler_quat_6d_round_trips():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, size=(16, 3))
    rot = np.asarray(geometry.euler_to_matrix(jnp.asarray(angles, jnp.float32)))
    ref = np.stack([_np_euler(a) for a in angles])
    np.testing.assert_allclose(rot, ref, atol=1e-5)
    back = geometry.rotation_6d_to_matrix(geometry.matrix_to_rotation_6d(jnp.asarray(rot)))
    np.testing.assert_allclose(np.asarray(back), ref, atol=1e-5)
    # quaternion of a rotation about z by theta
    theta = 0.7
    q = jnp.array([np.cos(theta / 2), 0, 0, np.sin(theta / 2)])
    np.testing.assert_allclose(np.asarray(geometry.quat_to_matrix(q)), _np_euler([0, 0, theta]), atol=1e-6)


def test_transform_inverse():
    rng = np.random.default_rng(1)
    rot = geometry.euler_to_matrix(jnp.asarray(rng.normal(size=3), jnp.float32))
    tf = geometry.make_transform(rot, jnp.asarray(rng.normal(size=3), jnp.float32))
    pts = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    back = geometry.transform_points(geometry.invert_transform(tf), geometry.transform_points(tf, pts))
    np.testing.assert_allclose(np.asarray(back), np.asarray(pts), atol=1e-5)


def test_quaternion_helpers_match_rotation_matrices():
    """quat_mul composes like matrix products, quat_conj inverts, quat_from_euler and yaw_quat agree with
    euler_to_matrix; all batch over leading axes."""
    rng = np.random.default_rng(2)
    angles = jnp.asarray(rng.uniform(-np.pi, np.pi, size=(6, 3)), jnp.float32)
    q = geometry.quat_from_euler(angles)
    np.testing.assert_allclose(np.asarray(geometry.quat_to_matrix(q)), np.asarray(geometry.euler_to_matrix(angles)),
                               atol=1e-5)
    a, b = q[:3], q[3:]
    np.testing.assert_allclose(np.asarray(geometry.quat_to_matrix(geometry.quat_mul(a, b))),
                               np.asarray(geometry.quat_to_matrix(a) @ geometry.quat_to_matrix(b)), atol=1e-5)
    identity = geometry.quat_mul(geometry.quat_conj(a), a)
    np.testing.assert_allclose(np.asarray(identity), np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), atol=1e-6)
    yaw = angles[:, 2]
    euler_yaw = jnp.stack([jnp.zeros_like(yaw), jnp.zeros_like(yaw), yaw], axis=-1)
    np.testing.assert_allclose(np.asarray(geometry.yaw_quat(yaw)), np.asarray(geometry.quat_from_euler(euler_yaw)),
                               atol=1e-6)
    assert geometry.yaw_quat(jnp.float32(0.3)).shape == (4,)


def test_moving_towards_a_goal():
    """A far goal is approached by exactly the step; a near one is reached; poses turn by at most max_turn."""
    new, reached = geometry.move_towards(jnp.zeros(3), jnp.array([3.0, 4.0, 0.0]), jnp.float32(1.0))
    np.testing.assert_allclose(np.asarray(new), [0.6, 0.8, 0.0], atol=1e-6)
    assert not bool(reached)
    new, reached = geometry.move_towards(jnp.zeros(1), jnp.array([0.05]), jnp.float32(0.08))
    assert bool(reached) and float(new[0]) == np.float32(0.05)
    goal_rot = geometry.euler_to_matrix(jnp.array([0.0, 0.0, 1.0]))
    pos, rot, dist, angle = geometry.move_pose_towards(jnp.zeros(3), jnp.eye(3), jnp.array([0.0, 2.0, 0.0]), goal_rot,
                                                       jnp.float32(0.5), jnp.float32(0.25))
    np.testing.assert_allclose(np.asarray(pos), [0.0, 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(rot), np.asarray(geometry.euler_to_matrix(jnp.array([0.0, 0.0, 0.25]))),
                               atol=1e-5)
    assert abs(float(dist) - 2.0) < 1e-6 and abs(float(angle) - 1.0) < 1e-5
    w = jnp.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(np.asarray(geometry.so3_log(geometry.so3_exp(w))), np.asarray(w), atol=1e-5)
