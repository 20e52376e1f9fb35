import numpy as np
import jax.numpy as jnp

from foarjax.common import geometry


def _np_euler(a):
    rx, ry, rz = a
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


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
