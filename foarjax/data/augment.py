"""RISE/FoAR training augmentation: one random rigid transform per sample, applied consistently to the
point cloud, the action chunk and the F/T history, and colour jitter on the RGB frame.

Spatial (camera frame): translation ~ U[-0.2, 0.2] m per axis, Euler angles ~ U[-30°, 30°] per axis,
R = Rz·Ry·Rx. Points and target positions map as p' = R (p - c) + c + t with c the cloud centroid
(RISE's fix, ``rotate_about="centroid"``) or the camera origin (the authors' FoAR,
``rotate_about="origin"``). Target orientations map as M' = R M; forces and torques, being free
vectors, get R only.

State observations (``PipelineConfig.obs="state"``): the whole scene moves rigidly in the world frame,
a yaw about the world's vertical axis through the tool's reset position, U[-state_yaw_deg, state_yaw_deg],
then a horizontal shift, U[-state_translation, state_translation] m in x and y (no tilt: gravity stays
vertical; no vertical shift: the table stays where it is). Every world position and orientation in the
state moves with it (``STATE_PART_KINDS``), the TCP's position relative to the tool and objects does not;
the camera-frame action chunk and F/T history get the same motion expressed in the camera frame.

Colour (torchvision ColorJitter(0.4, 0.4, 0.2, 0.1) applied with probability 0.2): brightness,
contrast, saturation and hue factors drawn per sample and applied in that fixed order (torchvision
permutes the order randomly); the pipeline jitters the full-resolution frame once, so the points'
colours and the predictor's image see the same jitter.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.geometry import euler_to_matrix, matrix_to_rotation_6d, rotation_6d_to_matrix


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation ranges; ``spatial``/``color`` switch each part off (evaluation uses neither)."""

    spatial: bool = True
    translation: float = 0.2
    rotation_deg: float = 30.0
    rotate_about: Literal["centroid", "origin"] = "centroid"
    state_translation: float = 0.0
    state_yaw_deg: float = 0.0
    color: bool = True
    color_prob: float = 0.2
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1

    def __post_init__(self):
        if self.rotate_about not in ("centroid", "origin"):
            raise ValueError(f"AugmentConfig.rotate_about: unknown {self.rotate_about!r}; "
                             "known: ['centroid', 'origin']")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"AugmentConfig.hue must be in [0, 0.5], got {self.hue}")
        if not (self.state_translation >= 0.0 and 0.0 <= self.state_yaw_deg <= 180.0):
            raise ValueError(f"AugmentConfig: state_translation must be >= 0 m and state_yaw_deg in [0, 180], got "
                             f"{self.state_translation}, {self.state_yaw_deg}")

    @property
    def state_motion(self) -> bool:
        """Whether state observations are augmented (either range above zero)."""
        return self.state_translation > 0.0 or self.state_yaw_deg > 0.0


# How each part of a task's state observation (``Task.state_layout`` in foarjax.sim) moves when the whole
# scene moves rigidly: world positions and orientations move, the finger opening, the TCP's position in
# the tool's and objects' frames and the coarse progress do not.
STATE_PART_KINDS = {"tcp_pos": "position", "tcp_rot6d": "rotation", "gripper_width": "invariant",
                    "tool_pos_at_reset": "position", "tool_rot6d_at_reset": "rotation", "object_pos": "position",
                    "object_rot6d": "rotation", "tcp_in_tool_at_reset": "invariant",
                    "tcp_in_objects": "invariant", "coarse_progress": "invariant"}


def sample_rigid(key: jax.Array, batch: int, cfg: AugmentConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Random (rotation (B, 3, 3), translation (B, 3) m); identity when ``cfg.spatial`` is off."""
    if not cfg.spatial:
        return jnp.broadcast_to(jnp.eye(3), (batch, 3, 3)), jnp.zeros((batch, 3))
    key_t, key_r = jax.random.split(key)
    trans = jax.random.uniform(key_t, (batch, 3), minval=-cfg.translation, maxval=cfg.translation)
    limit = jnp.deg2rad(cfg.rotation_deg)
    angles = jax.random.uniform(key_r, (batch, 3), minval=-limit, maxval=limit)
    return euler_to_matrix(angles), trans


def sample_yaw_shift(key: jax.Array, batch: int, cfg: AugmentConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Random world-frame scene motion of a state observation: (yaw rotation (B, 3, 3), horizontal
    translation (B, 3) m, z = 0); identity when ``cfg.state_motion`` is off."""
    if not cfg.state_motion:
        return jnp.broadcast_to(jnp.eye(3), (batch, 3, 3)), jnp.zeros((batch, 3))
    key_t, key_r = jax.random.split(key)
    shift = jax.random.uniform(key_t, (batch, 2), minval=-cfg.state_translation, maxval=cfg.state_translation)
    limit = jnp.deg2rad(cfg.state_yaw_deg)
    yaw = jax.random.uniform(key_r, (batch,), minval=-limit, maxval=limit)
    angles = jnp.stack([jnp.zeros_like(yaw), jnp.zeros_like(yaw), yaw], axis=-1)
    return euler_to_matrix(angles), jnp.concatenate([shift, jnp.zeros((batch, 1))], axis=-1)


def check_state_layout(layout, state_dim: int) -> tuple[tuple[str, int], ...]:
    """The layout as a hashable tuple, after checking that its parts are known and fill ``state_dim``."""
    layout = tuple((str(name), int(size)) for name, size in layout)
    unknown = [name for name, _ in layout if name not in STATE_PART_KINDS]
    if unknown:
        raise ValueError(f"state augmentation: unknown state part(s) {unknown}; known: {list(STATE_PART_KINDS)}")
    if sum(size for _, size in layout) != state_dim:
        raise ValueError(f"state augmentation: the layout fills {sum(s for _, s in layout)} entries, the dataset's "
                         f"state has {state_dim}: pass the layout of the task that made the dataset")
    return layout


def state_part(state: jnp.ndarray, layout, name: str) -> jnp.ndarray:
    """(B, size) the entries of part ``name`` of (B, D) states laid out as ``layout``."""
    start = 0
    for part, size in layout:
        if part == name:
            return state[:, start:start + size]
        start += size
    raise ValueError(f"state part {name!r} not in the layout {[p for p, _ in layout]}")


def augment_state(rot: jnp.ndarray, trans: jnp.ndarray, center: jnp.ndarray, state: jnp.ndarray,
                  layout) -> jnp.ndarray:
    """(B, D) world-frame states -> the states of the scene moved by p' = R (p - c) + c + t: positions
    rigidly, orientations M' = R M (6-D rows), invariant parts kept (``STATE_PART_KINDS``)."""
    parts, start = [], 0
    for name, size in layout:
        block = state[:, start:start + size]
        start += size
        kind = STATE_PART_KINDS[name]
        if kind == "position":
            block = transform_positions(rot, trans, center, block.reshape(-1, size // 3, 3)).reshape(-1, size)
        elif kind == "rotation":
            mats = rotation_6d_to_matrix(block.reshape(-1, size // 6, 6))
            block = matrix_to_rotation_6d(jnp.einsum("bij,bkjl->bkil", rot, mats)).reshape(-1, size)
        parts.append(block)
    return jnp.concatenate(parts, axis=-1)


def world_motion_in_camera(rot: jnp.ndarray, trans: jnp.ndarray, center: jnp.ndarray,
                           cam_to_world: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """A world-frame motion (R, t about c) as the same motion of camera-frame coordinates: (R_c^T R R_c,
    R_c^T t, R_c^T (c - p_c)) for cam_to_world (B, 4, 4) = [R_c | p_c]."""
    r_c, p_c = cam_to_world[:, :3, :3], cam_to_world[:, :3, 3]
    rot_cam = jnp.einsum("bji,bjk,bkl->bil", r_c, rot, r_c)
    return rot_cam, jnp.einsum("bji,bj->bi", r_c, trans), jnp.einsum("bji,bj->bi", r_c, center - p_c)


def cloud_centroid(points: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """(B, N, 3), (B, N) bool -> (B, 3) mean of the valid points (the origin for an empty cloud)."""
    count = jnp.sum(mask, axis=1, keepdims=True)
    total = jnp.sum(jnp.where(mask[..., None], points, 0.0), axis=1)
    return total / jnp.maximum(count, 1)


def rotation_center(points: jnp.ndarray, mask: jnp.ndarray, cfg: AugmentConfig) -> jnp.ndarray:
    """(B, 3) the point the rotation acts about, per ``cfg.rotate_about``."""
    if cfg.rotate_about == "origin":
        return jnp.zeros(points.shape[:1] + (3,), points.dtype)
    return cloud_centroid(points, mask)


def transform_positions(rot: jnp.ndarray, trans: jnp.ndarray, center: jnp.ndarray,
                        xyz: jnp.ndarray) -> jnp.ndarray:
    """p' = R (p - c) + c + t for (B, ..., 3) positions; rot (B, 3, 3), trans and center (B, 3)."""
    extra = (1,) * (xyz.ndim - 2)
    c = center.reshape(center.shape[:1] + extra + (3,))
    t = trans.reshape(trans.shape[:1] + extra + (3,))
    rotated = jnp.einsum("bij,b...j->b...i", rot, xyz - c)
    return rotated + c + t


def rotate_vectors(rot: jnp.ndarray, vectors: jnp.ndarray) -> jnp.ndarray:
    """v' = R v for (B, ..., 3) free vectors."""
    return jnp.einsum("bij,b...j->b...i", rot, vectors)


def augment_actions(rot: jnp.ndarray, trans: jnp.ndarray, center: jnp.ndarray,
                    actions: jnp.ndarray) -> jnp.ndarray:
    """(B, T, 10) camera-frame metric actions -> transformed: xyz rigidly, orientation M' = R M, width kept."""
    xyz = transform_positions(rot, trans, center, actions[..., :3])
    orient = jnp.einsum("bij,btjk->btik", rot, rotation_6d_to_matrix(actions[..., 3:9]))
    return jnp.concatenate([xyz, matrix_to_rotation_6d(orient), actions[..., 9:]], axis=-1)


def augment_ft(rot: jnp.ndarray, ft: jnp.ndarray) -> jnp.ndarray:
    """(B, T_o, 6) camera-frame F/T -> force and torque each rotated by R (no translation: free vectors)."""
    return jnp.concatenate([rotate_vectors(rot, ft[..., :3]), rotate_vectors(rot, ft[..., 3:])], axis=-1)


def _rgb_to_hsv(rgb):
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    value = jnp.max(rgb, axis=-1)
    chroma = value - jnp.min(rgb, axis=-1)
    safe = jnp.where(chroma > 0, chroma, 1.0)
    sat = jnp.where(value > 0, chroma / jnp.where(value > 0, value, 1.0), 0.0)
    hue = jnp.where(value == r, (g - b) / safe, jnp.where(value == g, 2.0 + (b - r) / safe, 4.0 + (r - g) / safe))
    hue = jnp.where(chroma > 0, (hue / 6.0) % 1.0, 0.0)
    return hue, sat, value


def _hsv_to_rgb(hue, sat, value):
    # The standard closed form: channel k takes v - v s max(0, min(n, 4 - n, 1)), n = (k + 6h) mod 6.
    k = jnp.asarray([5.0, 3.0, 1.0])
    n = (k + hue[..., None] * 6.0) % 6.0
    return value[..., None] - value[..., None] * sat[..., None] * jnp.clip(jnp.minimum(n, 4.0 - n), 0.0, 1.0)


def _grayscale(rgb):
    return rgb @ jnp.asarray([0.299, 0.587, 0.114], rgb.dtype)


def adjust_colors(rgb: jnp.ndarray, brightness: jnp.ndarray, contrast: jnp.ndarray, saturation: jnp.ndarray,
                  hue_shift: jnp.ndarray) -> jnp.ndarray:
    """torchvision's adjustments on (B, ..., 3) colours in [0, 1] with per-sample factors (B,).

    brightness: multiply; contrast: blend with the image's mean grey level; saturation: blend with each
    pixel's grey level; hue_shift: rotate the HSV hue by this fraction of a turn. Clipped to [0, 1].
    """
    extra = (1,) * (rgb.ndim - 1)
    reduce_axes = tuple(range(1, rgb.ndim - 1))
    rgb = jnp.clip(rgb * brightness.reshape((-1,) + extra), 0.0, 1.0)
    mean_grey = jnp.mean(_grayscale(rgb), axis=reduce_axes, keepdims=True)[..., None]
    c = contrast.reshape((-1,) + extra)
    rgb = jnp.clip(c * rgb + (1.0 - c) * mean_grey, 0.0, 1.0)
    s = saturation.reshape((-1,) + extra)
    rgb = jnp.clip(s * rgb + (1.0 - s) * _grayscale(rgb)[..., None], 0.0, 1.0)
    hue, sat, value = _rgb_to_hsv(rgb)
    hue = (hue + hue_shift.reshape((-1,) + extra[:-1])) % 1.0
    return jnp.clip(_hsv_to_rgb(hue, sat, value), 0.0, 1.0)


def color_jitter(key: jax.Array, rgb: jnp.ndarray, cfg: AugmentConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Randomly jitter (B, H, W, 3) images in [0, 1]; returns (images, applied (B,) bool)."""
    batch = rgb.shape[0]
    if not cfg.color:
        return rgb, jnp.zeros((batch,), bool)
    keys = jax.random.split(key, 5)

    def factor(k, spread):
        return jax.random.uniform(k, (batch,), minval=max(0.0, 1.0 - spread), maxval=1.0 + spread)

    hue_shift = jax.random.uniform(keys[3], (batch,), minval=-cfg.hue, maxval=cfg.hue)
    jittered = adjust_colors(rgb, factor(keys[0], cfg.brightness), factor(keys[1], cfg.contrast),
                             factor(keys[2], cfg.saturation), hue_shift)
    applied = jax.random.uniform(keys[4], (batch,)) < cfg.color_prob
    return jnp.where(applied[:, None, None, None], jittered, rgb), applied
