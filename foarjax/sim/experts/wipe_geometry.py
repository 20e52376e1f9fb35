"""Where the wipe expert goes (``foarjax.sim.experts.wipe``): the zigzag of the pad over the ink, the TCP pose
that puts the pad where it should be, and a put-down spot clear of the board. Pure jnp geometry on the task's
config (``task.cfg``, ``task.robot_cfg``) and the expert's per-episode state and config; no MuJoCo."""

from __future__ import annotations

import jax.numpy as jnp

from foarjax.common.geometry import euler_to_matrix
from foarjax.sim.robot import TCP_IN_GRIPPER


def wrap_half_turn(yaw):
    """Yaw -> (-pi/2, pi/2]: the eraser is symmetric under a half turn."""
    return yaw - jnp.pi * jnp.round(yaw / jnp.pi)


def yaw_of(rot):
    """() rad: the yaw (about world z) of the rotation matrix ``rot`` (3, 3)."""
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def rotz(yaw):
    """(3, 3) rotation by ``yaw`` rad about z."""
    return euler_to_matrix(jnp.stack([jnp.zeros_like(yaw), jnp.zeros_like(yaw), yaw]))


def tcp_for_pad(task, pad_bottom, eraser_rot, grasp_pos, grasp_rot):
    """TCP position and rotation that put the pad's bottom centre at ``pad_bottom`` with ``eraser_rot``."""
    gripper_rot = eraser_rot @ grasp_rot.T
    pad_in_gripper = grasp_pos + grasp_rot @ jnp.array([0.0, 0.0, -task.cfg.pad_half_size[2]])
    gripper_pos = pad_bottom - gripper_rot @ pad_in_gripper
    tcp = gripper_pos + gripper_rot @ jnp.array([0.0, 0.0, -task.robot_cfg.tcp_depth])
    return tcp, gripper_rot @ jnp.asarray(TCP_IN_GRIPPER, jnp.float32)


def zigzag_path(task, es, cfg):
    """Zigzag waypoints (2 * rows, 2) of the pad centre in the board frame and the path length."""
    c = task.cfg
    x_end = c.ink_half_extent[0] - c.pad_half_size[0] + cfg.row_end_margin
    rows = (jnp.arange(cfg.rows) - (cfg.rows - 1) / 2) * es["row_spacing"]
    xs = jnp.where(jnp.arange(cfg.rows) % 2 == 0, -x_end, x_end) * es["start_side"]
    points = jnp.stack([jnp.stack([xs, rows], -1), jnp.stack([-xs, rows], -1)], 1).reshape(-1, 2)
    seg = jnp.linalg.norm(jnp.diff(points, axis=0), axis=-1)
    return points, jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])


def path_point(points, cum, s):
    """Point at arc length s, walking the path forth and back (so repeated passes are continuous)."""
    length = cum[-1]
    u = jnp.mod(s, 2 * length)
    u = jnp.where(u > length, 2 * length - u, u)
    i = jnp.clip(jnp.searchsorted(cum, u, side="right") - 1, 0, points.shape[0] - 2)
    t = (u - cum[i]) / jnp.maximum(cum[i + 1] - cum[i], 1e-9)
    return points[i] + t * (points[i + 1] - points[i])


def board_footprint_gap(task, board_pos, board_rot, pad_xy, pad_yaw):
    """Smallest separation (m) of the pad footprints (K, 2) at yaw ``pad_yaw`` from the board's footprint,
    both projected on the table, over the separating axes; <= 0 where they overlap. Returns (K,)."""
    c = task.cfg
    hx, hy, hz = c.board_half_size
    box = jnp.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    board = board_pos[:2] + box @ board_rot[:2].T  # (8, 2)
    px, py = c.pad_half_size[:2]
    pad_rot = rotz(pad_yaw)[:2, :2]
    rect = jnp.array([[sx * px, sy * py] for sx in (-1, 1) for sy in (-1, 1)]) @ pad_rot.T  # (4, 2)
    pads = pad_xy[:, None, :] + rect  # (K, 4, 2)
    # the footprints' edges run along the pad's axes and the projections of the board's axes
    edges = jnp.concatenate([pad_rot.T, board_rot[:2].T], 0)  # (5, 2)
    axes = jnp.stack([-edges[:, 1], edges[:, 0]], -1) / jnp.maximum(jnp.linalg.norm(edges, axis=-1), 1e-9)[:, None]
    b = board @ axes.T  # (8, 5)
    p = pads @ axes.T  # (K, 4, 5)
    gap = jnp.maximum(p.min(1) - b.max(0), b.min(0) - p.max(1))  # (K, 5)
    return gap.max(-1)


def place_spot(task, es, board_pos, board_rot, cfg):
    """Put-down spot (2,) of the pad centre: the episode's spot, moved away from the board's centre (on the
    table) by the fewest ``place_shift`` steps that keep the pad ``place_margin`` clear of the board."""
    away = es["place_pos"] - board_pos[:2]
    away = away / jnp.maximum(jnp.linalg.norm(away), 1e-9)
    spots = es["place_pos"] + (jnp.arange(cfg.place_shifts + 1) * cfg.place_shift)[:, None] * away
    clear = board_footprint_gap(task, board_pos, board_rot, spots, es["place_yaw"]) >= cfg.place_margin
    return spots[jnp.where(jnp.any(clear), jnp.argmax(clear), cfg.place_shifts)]
