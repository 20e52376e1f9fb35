"""The fixed global RGB-D camera: pinhole model, pose, ray-cast rendering with RealSense-like depth noise.

Frames: the camera frame uses OpenCV axes (x right, y down, z forward); ``cam_to_world`` (4, 4) maps
camera-frame points to the world (robot base) frame. Pixel (u, v) = (column, row) has its centre at
integer coordinates (OpenCV/Open3D convention), so the ray of pixel (u, v) has camera-frame direction
((u - cx) / fx, (v - cy) / fy, 1) and the ray parameter at the hit *is* the depth (camera-frame z, not
the distance along the ray).

Rendering (``render_rgbd``) casts one ray per pixel against a static list of geoms (``raycast``),
colours hits by the geom/material rgba, lets the task repaint them (ink, peeled skin, cut marks), shades
with ambient + Lambert light, then degrades depth like an Intel RealSense D435. Everything is pure JAX:
jit it, vmap it over environments. Model and parameters: docs/decisions/sensors.md.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.camera import CameraConfig, camera_to_world, pixel_directions
from foarjax.sim.raycast import SUPPORTED_GEOM_TYPES, cast_rays, geom_display_rgba

PaintFn = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray], jnp.ndarray]


class Lighting(NamedTuple):
    """Per-episode lighting (a pytree, vmappable): direction (3,) unit, world frame, the way light
    travels; ambient () and diffuse () weights; tint (3,) per-channel gain."""

    direction: jnp.ndarray
    ambient: jnp.ndarray
    diffuse: jnp.ndarray
    tint: jnp.ndarray


class CameraHits(NamedTuple):
    """Noise-free per-pixel ray-cast result. depth (H, W) float32 m (0 = no hit); geom_id (H, W) int32
    (-1 = no hit); normal (H, W, 3) world unit normals; points_world (H, W, 3) hit points, world frame, m;
    cos_incidence (H, W) cosine between the viewing ray and the surface normal (0 = no hit)."""

    depth: jnp.ndarray
    geom_id: jnp.ndarray
    normal: jnp.ndarray
    points_world: jnp.ndarray
    cos_incidence: jnp.ndarray


def renderable_geom_ids(model, cfg: CameraConfig, *, include_static: bool = True,
                        exclude_bodies: Sequence[int] = ()) -> tuple[int, ...]:
    """Static list of geoms the camera renders: those in ``cfg.visible_groups`` with a supported type,
    optionally without world-welded (static) geoms or the geoms of some bodies.

    ``model`` is a ``mujoco.MjModel`` or an MJX model. Helper geoms are best kept out by putting them
    in a group outside ``visible_groups`` (MuJoCo groups 3-5 by convention). Geoms made invisible at run
    time (alpha 0) are skipped by the renderer itself.
    """
    types = np.asarray(model.geom_type)
    groups = np.asarray(model.geom_group)
    bodies = np.asarray(model.geom_bodyid)
    static = np.asarray(model.body_weldid)[bodies] == 0
    keep = np.isin(groups, np.asarray(cfg.visible_groups)) & np.isin(types, list(SUPPORTED_GEOM_TYPES))
    keep &= ~np.isin(bodies, np.asarray(exclude_bodies, np.int64))
    if not include_static:
        keep &= ~static
    ids = tuple(int(g) for g in np.nonzero(keep)[0])
    if not ids:
        raise ValueError(f"no renderable geoms in groups {cfg.visible_groups} "
                         f"(supported types: {sorted(SUPPORTED_GEOM_TYPES.values())})")
    return ids


def cast_camera_rays(mjx_model, mjx_data, cfg: CameraConfig, geom_ids: Optional[Sequence[int]] = None,
                     cam_to_world: Optional[jnp.ndarray] = None) -> CameraHits:
    """Noise-free ray cast of every pixel. ``cam_to_world`` (4, 4) overrides the config's pose (e.g. a
    per-episode randomized camera); ``geom_ids`` defaults to ``renderable_geom_ids(mjx_model, cfg)``."""
    if geom_ids is None:
        geom_ids = renderable_geom_ids(mjx_model, cfg)
    pose = camera_to_world(cfg) if cam_to_world is None else cam_to_world
    dirs_cam = pixel_directions(cfg)
    dirs_world = dirs_cam @ pose[:3, :3].T
    hits = cast_rays(mjx_model, mjx_data, pose[:3, 3], dirs_world, geom_ids)
    hit = jnp.isfinite(hits.distance)
    depth = jnp.where(hit, hits.distance, 0.0)
    points = pose[:3, 3] + depth[:, None] * dirs_world
    unit_dirs = dirs_world / jnp.linalg.norm(dirs_world, axis=-1, keepdims=True)
    cos_incidence = jnp.where(hit, jnp.abs(jnp.sum(unit_dirs * hits.normal, axis=-1)), 0.0)
    shape = (cfg.height, cfg.width)
    return CameraHits(depth=depth.reshape(shape), geom_id=hits.geom_id.reshape(shape),
                      normal=hits.normal.reshape(shape + (3,)), points_world=points.reshape(shape + (3,)),
                      cos_incidence=cos_incidence.reshape(shape))


def default_lighting(cfg: CameraConfig) -> Lighting:
    """The config's nominal lighting, no randomization."""
    direction = np.asarray(cfg.light_direction, np.float64)
    return Lighting(direction=jnp.asarray(direction / np.linalg.norm(direction), jnp.float32),
                    ambient=jnp.float32(cfg.ambient), diffuse=jnp.float32(cfg.diffuse),
                    tint=jnp.ones(3, jnp.float32))


def sample_lighting(key: jax.Array, cfg: CameraConfig) -> Lighting:
    """Randomized lighting for one episode (colour domain randomization): the light direction tilted by
    up to ``light_jitter_deg``, ambient and diffuse scaled by 1 +- ``brightness_jitter``, a per-channel
    tint 1 +- ``tint_jitter``."""
    nominal = default_lighting(cfg)
    k_axis, k_angle, k_bright, k_tint = jax.random.split(key, 4)
    axis = jax.random.normal(k_axis, (3,))
    axis = axis - jnp.dot(axis, nominal.direction) * nominal.direction
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-9)
    angle = jax.random.uniform(k_angle, (), minval=0.0, maxval=math.radians(cfg.light_jitter_deg))
    direction = jnp.cos(angle) * nominal.direction + jnp.sin(angle) * axis
    scale = 1.0 + jax.random.uniform(k_bright, (2,), minval=-1.0, maxval=1.0) * cfg.brightness_jitter
    tint = 1.0 + jax.random.uniform(k_tint, (3,), minval=-1.0, maxval=1.0) * cfg.tint_jitter
    return Lighting(direction=direction.astype(jnp.float32), ambient=nominal.ambient * scale[0],
                    diffuse=nominal.diffuse * scale[1], tint=tint.astype(jnp.float32))


def shade(albedo: jnp.ndarray, normal: jnp.ndarray, lighting: Lighting) -> jnp.ndarray:
    """Ambient + Lambert shading of albedo (..., 3) in [0, 1] with world normals (..., 3)."""
    lambert = jnp.maximum(0.0, -jnp.sum(normal * lighting.direction, axis=-1, keepdims=True))
    return jnp.clip(albedo * lighting.tint * (lighting.ambient + lighting.diffuse * lambert), 0.0, 1.0)


def degrade_depth(cfg: CameraConfig, depth: jnp.ndarray, cos_incidence: jnp.ndarray,
                  key: jax.Array) -> jnp.ndarray:
    """RealSense-like depth (H, W) float32 m from clean depth: Gaussian noise sigma = k * z^2, quantized
    to ``depth_quantum``, 0 outside [near, far], at grazing angles and at a random dropout fraction."""
    k_noise, k_drop = jax.random.split(key)
    noisy = depth + cfg.depth_noise_per_m2 * depth * depth * jax.random.normal(k_noise, depth.shape)
    if cfg.depth_quantum > 0:
        noisy = jnp.round(noisy / cfg.depth_quantum) * cfg.depth_quantum
    keep = (depth > 0) & (noisy >= cfg.near) & (noisy <= cfg.far)
    keep &= cos_incidence >= math.cos(math.radians(cfg.grazing_dropout_deg))
    keep &= jax.random.uniform(k_drop, depth.shape) >= cfg.dropout_fraction
    return jnp.where(keep, noisy, 0.0).astype(jnp.float32)


def render_rgbd(mjx_model, mjx_data, cfg: CameraConfig, key: jax.Array, paint: Optional[PaintFn] = None,
                *, geom_ids: Optional[Sequence[int]] = None, lighting: Optional[Lighting] = None,
                cam_to_world: Optional[jnp.ndarray] = None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Render one RGB-D frame: (rgb (H, W, 3) uint8, depth (H, W) float32 m along the optical axis,
    0 = no return).

    ``paint(hit_points_world (P, 3), geom_ids (P,), base_rgb (P, 3)) -> (P, 3)`` (P = H*W; geom id -1
    for background; colours in [0, 1], unshaded) lets the task recolour surfaces before shading.
    ``geom_ids``: static list of geoms to render (default ``renderable_geom_ids``); ``lighting``:
    default ``default_lighting(cfg)``; ``cam_to_world``: default from the config.
    """
    hits = cast_camera_rays(mjx_model, mjx_data, cfg, geom_ids, cam_to_world)
    lighting = default_lighting(cfg) if lighting is None else lighting
    k_depth, k_rgb = jax.random.split(key)
    flat_ids = hits.geom_id.reshape(-1)
    rgba = geom_display_rgba(mjx_model)
    albedo = jnp.where((flat_ids >= 0)[:, None], rgba[jnp.maximum(flat_ids, 0), :3],
                       jnp.asarray(cfg.background_rgb, jnp.float32))
    if paint is not None:
        painted = paint(hits.points_world.reshape(-1, 3), flat_ids, albedo)
        if painted.shape != albedo.shape:
            raise ValueError(f"paint must return shape {albedo.shape}, got {painted.shape}")
        albedo = painted
    shaded = shade(albedo, hits.normal.reshape(-1, 3), lighting)
    colour = jnp.where((flat_ids >= 0)[:, None], shaded, albedo)
    colour = colour + cfg.rgb_noise_std * jax.random.normal(k_rgb, colour.shape)
    rgb = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8).reshape(cfg.height, cfg.width, 3)
    return rgb, degrade_depth(cfg, hits.depth, hits.cos_incidence, k_depth)


