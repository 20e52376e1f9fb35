"""Synthetic observation/training batches with the shapes and value ranges of docs/reference/dataset.md.

For smoke tests, benchmarks and dry runs without a dataset: clouds are points on a few planes in
front of the camera (a table, a board, a box face), so the voxel and token counts resemble a cropped
tabletop scene; F/T is a noisy constant load; actions are smooth chunks inside [-1, 1].
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from foarjax.policy.config import PolicyConfig

# Plane patches (centre m, two in-plane axes, half extents m, rgb), camera frame (x right, y down, z forward).
_PLANES = (
    ((0.0, 0.15, 0.75), (1.0, 0.0, 0.0), (0.0, -0.5, 0.866), (0.35, 0.30), (0.55, 0.45, 0.35)),
    ((0.05, 0.05, 0.68), (1.0, 0.0, 0.0), (0.0, -0.5, 0.866), (0.12, 0.09), (0.9, 0.9, 0.92)),
    ((-0.12, -0.02, 0.62), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.05, 0.04), (0.2, 0.3, 0.8)),
)


def synthetic_cloud(key, batch: int, num_points: int, valid_fraction: float = 0.9):
    """-> (cloud_xyz (B, N, 3) m, cloud_rgb (B, N, 3) in [0, 1], cloud_mask (B, N) bool)."""
    k_plane, k_uv, k_noise, k_col, k_mask = jax.random.split(key, 5)
    centres = jnp.asarray([p[0] for p in _PLANES])
    axis_u = jnp.asarray([p[1] for p in _PLANES])
    axis_v = jnp.asarray([p[2] for p in _PLANES])
    extents = jnp.asarray([p[3] for p in _PLANES])
    colours = jnp.asarray([p[4] for p in _PLANES])
    which = jax.random.choice(k_plane, len(_PLANES), (batch, num_points), p=jnp.asarray([0.7, 0.2, 0.1]))
    uv = jax.random.uniform(k_uv, (batch, num_points, 2), minval=-1.0, maxval=1.0) * extents[which]
    xyz = centres[which] + uv[..., :1] * axis_u[which] + uv[..., 1:] * axis_v[which]
    xyz = xyz + 0.002 * jax.random.normal(k_noise, xyz.shape)
    rgb = jnp.clip(colours[which] + 0.05 * jax.random.normal(k_col, xyz.shape), 0.0, 1.0)
    mask = jax.random.uniform(k_mask, (batch, num_points)) < valid_fraction
    return xyz.astype(jnp.float32), rgb.astype(jnp.float32), mask


@functools.partial(jax.jit, static_argnums=(1, 2, 3), static_argnames=("training",))
def synthetic_batch(key, cfg: PolicyConfig, batch: int, num_points: int = 1024, *, training: bool = True) -> dict:
    """A batch with every key any policy of ``cfg.obs`` reads (plus ``action`` and ``contact`` when
    ``training``); jitted."""
    k_cloud, k_ft, k_img, k_act, k_contact = jax.random.split(key, 5)
    xyz, rgb, mask = synthetic_cloud(k_cloud, batch, num_points)
    load = jnp.asarray([0.0, 0.0, -0.1, 0.01, 0.0, 0.0])
    ft = load + 0.05 * jax.random.normal(k_ft, (batch, cfg.ft_history, 6))
    if cfg.obs == "state":  # a normalized state in [-1, 1] (cfg.state_dim entries) instead of cloud and image
        out = {"state": jax.random.uniform(k_cloud, (batch, cfg.state_dim), jnp.float32, -1.0, 1.0),
               "ft": ft.astype(jnp.float32)}
    else:
        out = {"cloud_xyz": xyz, "cloud_rgb": rgb, "cloud_mask": mask, "ft": ft.astype(jnp.float32),
               "image": jax.random.uniform(k_img, (batch, cfg.image_size, cfg.image_size, 3), jnp.float32)}
    if training:
        out["action"] = synthetic_actions(k_act, batch, cfg.action_horizon, cfg.action_dim)
        out["contact"] = jax.random.bernoulli(k_contact, 0.5, (batch,)).astype(jnp.float32)
    return out


def synthetic_actions(key, batch: int, horizon: int, action_dim: int) -> jax.Array:
    """(B, T, D) smooth chunks in [-0.8, 0.8]: a random start plus a random linear drift."""
    k0, k1 = jax.random.split(key)
    start = jax.random.uniform(k0, (batch, 1, action_dim), minval=-0.5, maxval=0.5)
    drift = jax.random.uniform(k1, (batch, 1, action_dim), minval=-0.3, maxval=0.3)
    ramp = jnp.linspace(0.0, 1.0, horizon)[None, :, None]
    return jnp.clip(start + drift * ramp, -0.8, 0.8).astype(jnp.float32)
