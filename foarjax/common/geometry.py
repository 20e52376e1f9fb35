"""Rigid-body geometry shared by sim, data and control (pure JAX, batched over leading axes).

Conventions: rotation matrices act on column vectors (``x_world = R @ x_body``); quaternions are
(w, x, y, z); the 6-D rotation is the first two *rows* of the rotation matrix (pytorch3d, as in the
authors' code), flattened to (6,); Euler angles compose as R = Rz @ Ry @ Rx.
"""

from __future__ import annotations

import jax.numpy as jnp


def quat_to_matrix(quat: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) unit quaternion (w, x, y, z) -> (..., 3, 3) rotation matrix."""
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = (quat[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product a * b of (..., 4) quaternions (w, x, y, z): the rotation b, then a."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: jnp.ndarray) -> jnp.ndarray:
    """(..., 4) conjugate (w, -x, -y, -z): the inverse rotation of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_from_euler(angles: jnp.ndarray) -> jnp.ndarray:
    """(..., 3) Euler angles (rx, ry, rz) in radians, R = Rz Ry Rx -> (..., 4) quaternion (w, x, y, z)."""
    half = angles / 2
    cos, sin = jnp.cos(half), jnp.sin(half)
    cx, cy, cz = cos[..., 0], cos[..., 1], cos[..., 2]
    sx, sy, sz = sin[..., 0], sin[..., 1], sin[..., 2]
    return jnp.stack([cz * cy * cx + sz * sy * sx, cz * cy * sx - sz * sy * cx,
                      cz * sy * cx + sz * cy * sx, sz * cy * cx - cz * sy * sx], axis=-1)


def yaw_quat(yaw: jnp.ndarray) -> jnp.ndarray:
    """(...) yaw about the world z axis (rad) -> (..., 4) quaternion (w, x, y, z)."""
    yaw = jnp.asarray(yaw)
    zero = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zero, zero, jnp.sin(yaw / 2)], axis=-1)


def euler_to_matrix(angles: jnp.ndarray) -> jnp.ndarray:
    """(..., 3) Euler angles (rx, ry, rz) in radians -> (..., 3, 3) matrix Rz @ Ry @ Rx."""
    rx, ry, rz = angles[..., 0], angles[..., 1], angles[..., 2]
    one, zero = jnp.ones_like(rx), jnp.zeros_like(rx)

    def mat(rows):
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)

    mx = mat([[one, zero, zero], [zero, jnp.cos(rx), -jnp.sin(rx)], [zero, jnp.sin(rx), jnp.cos(rx)]])
    my = mat([[jnp.cos(ry), zero, jnp.sin(ry)], [zero, one, zero], [-jnp.sin(ry), zero, jnp.cos(ry)]])
    mz = mat([[jnp.cos(rz), -jnp.sin(rz), zero], [jnp.sin(rz), jnp.cos(rz), zero], [zero, zero, one]])
    return mz @ my @ mx


def matrix_to_rotation_6d(rot: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) rotation -> (..., 6): its first two rows, flattened."""
    return rot[..., :2, :].reshape(*rot.shape[:-2], 6)


def rotation_6d_to_matrix(rot6: jnp.ndarray, eps: float = 1e-8) -> jnp.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two rows (the inverse of the map above)."""
    a1, a2 = rot6[..., :3], rot6[..., 3:]
    b1 = a1 / (jnp.linalg.norm(a1, axis=-1, keepdims=True) + eps)
    a2 = a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / (jnp.linalg.norm(a2, axis=-1, keepdims=True) + eps)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-2)


def make_transform(rot: jnp.ndarray, trans: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4) homogeneous transform."""
    top = jnp.concatenate([rot, trans[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], rot.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def transform_points(transform: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Apply (..., 4, 4) to (..., N, 3) points."""
    rot, trans = transform[..., :3, :3], transform[..., :3, 3]
    return jnp.einsum("...ij,...nj->...ni", rot, points) + trans[..., None, :]


def invert_transform(transform: jnp.ndarray) -> jnp.ndarray:
    """Inverse of a (..., 4, 4) rigid transform."""
    rot, trans = transform[..., :3, :3], transform[..., :3, 3]
    rot_t = jnp.swapaxes(rot, -1, -2)
    return make_transform(rot_t, -jnp.einsum("...ij,...j->...i", rot_t, trans))


# --- frames: TCP targets between world and camera, F/T wrenches from the sensor's axes ---

def world_target_to_camera(target: jnp.ndarray, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """(..., 10) world-frame TCP target -> camera frame (position and 6-D rotation; width unchanged)."""
    rot_wc, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
    pos = (target[..., :3] - centre) @ rot_wc
    rot = jnp.einsum("ji,...jk->...ik", rot_wc, rotation_6d_to_matrix(target[..., 3:9]))
    return jnp.concatenate([pos, matrix_to_rotation_6d(rot), target[..., 9:]], axis=-1)


def camera_target_to_world(target: jnp.ndarray, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """Inverse of ``world_target_to_camera``."""
    rot_wc, centre = cam_to_world[:3, :3], cam_to_world[:3, 3]
    pos = target[..., :3] @ rot_wc.T + centre
    rot = jnp.einsum("ij,...jk->...ik", rot_wc, rotation_6d_to_matrix(target[..., 3:9]))
    return jnp.concatenate([pos, matrix_to_rotation_6d(rot), target[..., 9:]], axis=-1)


def rotate_ft(force_torque: jnp.ndarray, rot: jnp.ndarray) -> jnp.ndarray:
    """Express (..., 6) wrenches in another frame: ``rot`` (..., 3, 3) maps sensor to target axes.

    Force and torque are both rotated; the torque keeps the sensor origin as its reference point
    (as FoAR's code does when it moves readings to the camera frame).
    """
    force = jnp.einsum("...ij,...j->...i", rot, force_torque[..., :3])
    torque = jnp.einsum("...ij,...j->...i", rot, force_torque[..., 3:])
    return jnp.concatenate([force, torque], axis=-1)


def ft_sensor_to_world(force_torque: jnp.ndarray, sensor_quat: jnp.ndarray) -> jnp.ndarray:
    """(..., 6) sensor-frame wrenches -> world axes, given the sensor orientation (..., 4) (w, x, y, z)."""
    return rotate_ft(force_torque, quat_to_matrix(sensor_quat))


def ft_sensor_to_camera(force_torque: jnp.ndarray, sensor_quat: jnp.ndarray,
                        cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """(..., 6) sensor-frame wrenches -> camera axes (OpenCV), ``cam_to_world`` (4, 4)."""
    world_to_cam = jnp.swapaxes(cam_to_world[..., :3, :3], -1, -2)
    return rotate_ft(force_torque, world_to_cam @ quat_to_matrix(sensor_quat))


# --- stepping towards a goal (the scripted experts' motion) ---

def so3_log(rot: jnp.ndarray) -> jnp.ndarray:
    """(3, 3) rotation -> (3,) rotation vector (axis times angle, rad)."""
    cos = jnp.clip((jnp.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    vee = jnp.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    scale = jnp.where(angle < 1e-6, 0.5, angle / (2.0 * jnp.sin(jnp.maximum(angle, 1e-6))))
    return vee * scale


def so3_exp(w: jnp.ndarray) -> jnp.ndarray:
    """(3,) rotation vector -> (3, 3) rotation (Rodrigues)."""
    angle = jnp.linalg.norm(w)
    axis = w / jnp.maximum(angle, 1e-9)
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def move_towards(current: jnp.ndarray, goal: jnp.ndarray, max_step: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Step the vector ``current`` towards ``goal`` by at most ``max_step`` (Euclidean); -> (new, reached),
    ``reached`` when the goal was within the step (then ``new`` is exactly ``goal``)."""
    delta = goal - current
    dist = jnp.linalg.norm(delta)
    reached = dist <= max_step
    return jnp.where(reached, goal, current + delta * max_step / jnp.maximum(dist, 1e-9)), reached


def move_pose_towards(pos, rot, goal_pos, goal_rot, max_step, max_turn):
    """Step a pose towards a goal: position (3,) by at most ``max_step`` m, rotation (3, 3) by at most
    ``max_turn`` rad about the axis between them; -> (pos, rot, distance before the step, angle before it).
    Unlike ``move_towards`` a reached goal is approached by the full step (``pos + delta``), as the wipe
    expert's demonstrations were made."""
    delta = goal_pos - pos
    dist = jnp.linalg.norm(delta)
    pos = pos + delta * jnp.minimum(1.0, max_step / jnp.maximum(dist, 1e-9))
    w = so3_log(goal_rot @ rot.T)
    angle = jnp.linalg.norm(w)
    rot = so3_exp(w * jnp.minimum(1.0, max_turn / jnp.maximum(angle, 1e-9))) @ rot
    return pos, rot, dist, angle
