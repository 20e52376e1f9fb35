"""Normalization of actions and F/T to the policy's units, and the statistics saved with a checkpoint.

Actions (..., 10) = xyz (m, camera frame) + 6-D rotation + gripper width (m). xyz and width map
linearly to [-1, 1] (``x' = (x - min) / (max - min) · 2 - 1``, the authors' formula); the 6-D rotation
is already in [-1, 1] and passes unchanged. F/T (..., 6) is divided by (80, 80, 80, 10, 10, 10), the
authors' symmetric FORCE_MIN/MAX.

The statistics are a plain JSON-able dict::

    {"trans_min": [3], "trans_max": [3], "width_min": float, "width_max": float, "ft_scale": [6]}

plus, for state-observation policies, ``"state_min"`` and ``"state_max"`` ([D] each, ``compute_state_stats``):
each state entry maps linearly from [state_min, state_max] to [-1, 1] by the same formula.

Two ways to get them: ``fixed_norm_stats(NormConfig())`` (constant bounds, the authors' style, widened
for our workspace) or ``compute_norm_stats(action_xyz, ...)`` (bounds from the demonstrations plus the
reach of the augmentation, so augmented targets stay inside [-1, 1]; the training default, see
docs/decisions/data_pipeline.md).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from foarjax.common.checks import check_array


@dataclasses.dataclass(frozen=True)
class NormConfig:
    """Constant normalization bounds (camera frame, OpenCV axes: x right, y down, z forward).

    The authors' TRANS range [-0.35, -0.35, 0] .. [0.35, 0.35, 0.7] m is widened to RISE's later
    [-0.5, -0.5, 0] .. [0.5, 0.5, 1.0] plus 0.3 m per side (RISE's advice: 0.15-0.3 m for augmentation)
    and a deeper z for a camera standing back from the table. Width: [0, 0.11] m as the authors.
    """

    trans_min: tuple[float, float, float] = (-0.8, -0.8, 0.0)
    trans_max: tuple[float, float, float] = (0.8, 0.8, 1.8)
    width_min: float = 0.0
    width_max: float = 0.11
    force_max: float = 80.0
    torque_max: float = 10.0


def fixed_norm_stats(cfg: NormConfig = NormConfig()) -> dict:
    """The stats dict for constant bounds."""
    stats = {
        "trans_min": [float(v) for v in cfg.trans_min],
        "trans_max": [float(v) for v in cfg.trans_max],
        "width_min": float(cfg.width_min),
        "width_max": float(cfg.width_max),
        "ft_scale": [float(cfg.force_max)] * 3 + [float(cfg.torque_max)] * 3,
    }
    return check_norm_stats(stats)


def rotation_chord(max_angle_deg: float) -> float:
    """Largest |R v - v| / |v| for R = Rz·Ry·Rx with each |angle| <= ``max_angle_deg``.

    The composed rotation angle is largest at the corners of the angle box (for 30° per axis: 55.8°),
    and |R v - v| <= 2 sin(θ/2) |v| for a rotation by θ.
    """
    a = math.radians(max_angle_deg)
    best = 0.0
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                rx, ry, rz = sx * a, sy * a, sz * a
                cx, sxn, cy, syn, cz, szn = (math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry),
                                             math.cos(rz), math.sin(rz))
                # trace(Rz Ry Rx) = cos θ_total · 2 + 1
                trace = cz * cy + (szn * syn * sxn + cz * cx) + cy * cx
                theta = math.acos(max(-1.0, min(1.0, (trace - 1.0) / 2.0)))
                best = max(best, theta)
    return 2.0 * math.sin(best / 2.0)


def compute_norm_stats(action_xyz, *, rotation_center=None, translation: float = 0.2,
                       rotation_deg: float = 30.0, slack: float = 0.02, width=None,
                       cfg: NormConfig = NormConfig()) -> dict:
    """Bounds from the demonstrations' action positions, widened by the augmentation's reach.

    action_xyz: (N, 3) camera-frame target positions (m) of all demonstration steps. rotation_center:
    (3,) point the augmentation rotates about (camera origin for ``rotate_about="origin"``; for
    ``"centroid"`` pass a representative cloud centroid; default: the mean target position). Each side
    grows by ``translation + rotation_chord(rotation_deg) · max |p - centre| + slack`` so that no
    augmented target leaves [-1, 1] (the head clips its samples to [-1, 1] and could never reach it).
    width: optional (N,) gripper widths; the width range becomes [0, max(cfg.width_max, max width)].
    """
    xyz = np.asarray(action_xyz, np.float64)
    check_array("action_xyz", xyz, (None, 3))
    if xyz.shape[0] == 0:
        raise ValueError("action_xyz: no demonstration actions to compute statistics from")
    centre = xyz.mean(axis=0) if rotation_center is None else np.asarray(rotation_center, np.float64)
    check_array("rotation_center", centre, (3,))
    reach = rotation_chord(rotation_deg) * float(np.linalg.norm(xyz - centre, axis=1).max())
    margin = translation + reach + slack
    width_max = float(cfg.width_max)
    if width is not None:
        width = np.asarray(width, np.float64)
        check_array("width", width, (xyz.shape[0],))
        width_max = max(width_max, float(width.max()))
    stats = fixed_norm_stats(cfg)
    stats.update(trans_min=(xyz.min(axis=0) - margin).tolist(), trans_max=(xyz.max(axis=0) + margin).tolist(),
                 width_max=width_max)
    return check_norm_stats(stats)


STATE_MIN_HALF_RANGE = 0.01
"""State entries that barely vary over the demonstrations (the wipe board's height, a fixed tool
orientation) get at least this half-range (m, or 6-D rotation units), so that a small deviation at
evaluation stays a small normalized number instead of exploding."""


def compute_state_stats(states, *, min_half_range: float = STATE_MIN_HALF_RANGE) -> dict:
    """{"state_min": [D], "state_max": [D]}: the demonstrations' per-entry range of the state observation
    (N, D), each side symmetric about its middle with a half-range of at least ``min_half_range``."""
    x = np.asarray(states, np.float64)
    check_array("states", x, (None, None))
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"states: need at least one step of a non-empty state, got shape {x.shape}")
    mid, half = (x.max(axis=0) + x.min(axis=0)) / 2, np.maximum((x.max(axis=0) - x.min(axis=0)) / 2, min_half_range)
    return {"state_min": (mid - half).tolist(), "state_max": (mid + half).tolist()}


def normalize_state(state: jnp.ndarray, stats: dict) -> jnp.ndarray:
    """(..., D) state observation -> [-1, 1] over the demonstrations' range (``compute_state_stats``)."""
    if "state_min" not in stats:
        raise ValueError("norm stats hold no state range (state_min/state_max): the policy was not trained on "
                         "state observations")
    low, high = jnp.asarray(stats["state_min"], jnp.float32), jnp.asarray(stats["state_max"], jnp.float32)
    if state.shape[-1] != low.shape[0]:
        raise ValueError(f"state: expected last axis {low.shape[0]} (the trained state size), got {state.shape}")
    return (state - low) / (high - low) * 2.0 - 1.0


def check_norm_stats(stats: dict) -> dict:
    """Validate a stats dict (keys, sizes, min < max); returns it unchanged."""
    need = {"trans_min": 3, "trans_max": 3, "width_min": None, "width_max": None, "ft_scale": 6}
    missing = sorted(set(need) - set(stats))
    if missing:
        raise ValueError(f"norm stats: missing key(s) {missing}")
    for key, size in need.items():
        value = np.asarray(stats[key], np.float64)
        check_array(f"norm stats {key}", value, () if size is None else (size,))
    if np.any(np.asarray(stats["trans_max"]) <= np.asarray(stats["trans_min"])):
        raise ValueError(f"norm stats: trans_max {stats['trans_max']} must exceed trans_min {stats['trans_min']}")
    if stats["width_max"] <= stats["width_min"]:
        raise ValueError("norm stats: width_max must exceed width_min")
    if np.any(np.asarray(stats["ft_scale"]) <= 0):
        raise ValueError("norm stats: ft_scale must be positive")
    if ("state_min" in stats) != ("state_max" in stats):
        raise ValueError("norm stats: give both state_min and state_max, or neither")
    if "state_min" in stats:
        low, high = np.asarray(stats["state_min"], np.float64), np.asarray(stats["state_max"], np.float64)
        check_array("norm stats state_min", low, (None,))
        check_array("norm stats state_max", high, (low.shape[0],))
        if np.any(high <= low):
            raise ValueError("norm stats: state_max must exceed state_min in every entry")
    return stats


def _bounds(stats: dict):
    low = jnp.asarray(list(stats["trans_min"]) + [stats["width_min"]], jnp.float32)
    high = jnp.asarray(list(stats["trans_max"]) + [stats["width_max"]], jnp.float32)
    return low, high


def normalize_actions(actions: jnp.ndarray, stats: dict) -> jnp.ndarray:
    """(..., 10) camera-frame actions (m) -> normalized: xyz and width to [-1, 1], 6-D rotation as is."""
    if actions.shape[-1] != 10:
        raise ValueError(f"actions: expected last axis 10 (xyz + rot6d + width), got {actions.shape}")
    low, high = _bounds(stats)
    scaled = (jnp.concatenate([actions[..., :3], actions[..., 9:]], axis=-1) - low) / (high - low) * 2.0 - 1.0
    return jnp.concatenate([scaled[..., :3], actions[..., 3:9], scaled[..., 3:]], axis=-1)


def unnormalize_actions(actions: jnp.ndarray, stats: dict) -> jnp.ndarray:
    """Inverse of ``normalize_actions``: (..., 10) normalized -> camera frame, m."""
    if actions.shape[-1] != 10:
        raise ValueError(f"actions: expected last axis 10 (xyz + rot6d + width), got {actions.shape}")
    low, high = _bounds(stats)
    metric = (jnp.concatenate([actions[..., :3], actions[..., 9:]], axis=-1) + 1.0) / 2.0 * (high - low) + low
    return jnp.concatenate([metric[..., :3], actions[..., 3:9], metric[..., 3:]], axis=-1)


def normalize_ft(ft: jnp.ndarray, stats: dict) -> jnp.ndarray:
    """(..., 6) force (N) and torque (N·m) -> divided by ``ft_scale`` (default 80 N, 10 N·m)."""
    if ft.shape[-1] != 6:
        raise ValueError(f"ft: expected last axis 6 (force xyz, torque xyz), got {ft.shape}")
    return ft / jnp.asarray(stats["ft_scale"], jnp.float32)
