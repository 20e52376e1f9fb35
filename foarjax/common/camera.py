"""The pinhole camera model, free of MuJoCo: the camera's config, intrinsics and pose, back-projection of
depth to camera-frame points and projection of world points to pixels (OpenCV axes: x right, y down, z
forward). ``foarjax.sim.camera`` renders with it; the data pipeline and evaluation use it without a simulator.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np


Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Global camera (defaults: a D435-like colour-aligned depth stream, downsampled to 128x96).

    width, height: image size in pixels.
    fovy_deg: vertical field of view, used when fx/fy are 0 (fx = fy, square pixels).
    fx, fy, cx, cy: explicit intrinsics in pixels; fx/fy 0 = from fovy, cx/cy < 0 = image centre.
    position, look_at, up: camera centre, the point it looks at and the world up hint (world frame, m).
    near, far: depth returns outside [near, far] m are 0 (D435 minimum range ~0.1 m).
    depth_noise_per_m2: sigma(z) = depth_noise_per_m2 * z^2 (stereo RMS error, m).
    depth_quantum: depth resolution (m); 0.001 = the uint16-millimetre depth the dataset stores.
    dropout_fraction: fraction of valid pixels randomly missing (returned as 0).
    grazing_dropout_deg: pixels whose surface is seen at more than this angle from its normal are 0.
    visible_groups: geom groups rendered by default (``renderable_geom_ids``).
    light_direction: direction light travels (world frame, need not be unit length).
    ambient, diffuse: shading = albedo * tint * (ambient + diffuse * max(0, n . -light)).
    light_jitter_deg, brightness_jitter, tint_jitter: per-episode lighting randomization ranges
        (``sample_lighting``): light direction tilt, ambient/diffuse scale and per-channel tint, uniform.
    rgb_noise_std: per-pixel Gaussian colour noise (in [0, 1] units).
    background_rgb: colour of pixels that hit nothing.
    """

    width: int = 128
    height: int = 96
    fovy_deg: float = 42.0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = -1.0
    cy: float = -1.0
    position: Vec3 = (1.15, 0.0, 0.6)
    look_at: Vec3 = (0.5, 0.0, 0.05)
    up: Vec3 = (0.0, 0.0, 1.0)
    near: float = 0.1
    far: float = 3.0
    depth_noise_per_m2: float = 0.0025
    depth_quantum: float = 0.001
    dropout_fraction: float = 0.005
    grazing_dropout_deg: float = 80.0
    visible_groups: tuple[int, ...] = (0, 1, 2)
    light_direction: Vec3 = (-0.3, 0.2, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    light_jitter_deg: float = 15.0
    brightness_jitter: float = 0.15
    tint_jitter: float = 0.05
    rgb_noise_std: float = 0.01
    background_rgb: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraConfig: width and height must be > 0, got {self.width}x{self.height}")
        if (self.fx <= 0 or self.fy <= 0) and not 0 < self.fovy_deg < 180:
            raise ValueError(f"CameraConfig.fovy_deg must be in (0, 180), got {self.fovy_deg}")
        if (self.fx > 0) != (self.fy > 0):
            raise ValueError("CameraConfig: set both fx and fy, or neither")
        forward = np.subtract(self.look_at, self.position)
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError("CameraConfig: position and look_at coincide")
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward) * np.linalg.norm(self.up):
            raise ValueError("CameraConfig: up is parallel to the viewing direction (or zero)")
        if not 0 < self.near < self.far:
            raise ValueError(f"CameraConfig: need 0 < near < far, got near={self.near} far={self.far}")
        if not 0 <= self.dropout_fraction <= 1:
            raise ValueError(f"CameraConfig.dropout_fraction must be in [0, 1], got {self.dropout_fraction}")
        for name in ("depth_noise_per_m2", "depth_quantum", "rgb_noise_std", "light_jitter_deg",
                     "brightness_jitter", "tint_jitter", "ambient", "diffuse"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"CameraConfig.{name} must be >= 0, got {getattr(self, name)}")


def camera_intrinsics(cfg: CameraConfig) -> jnp.ndarray:
    """Pinhole matrix K (3, 3) float32, pixels: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    return jnp.asarray(_intrinsics_np(cfg), jnp.float32)


def _intrinsics_np(cfg: CameraConfig) -> np.ndarray:
    # Host-side float64 so that static camera geometry stays a compile-time constant under jit.
    if cfg.fx > 0:
        fx, fy = cfg.fx, cfg.fy
    else:
        fx = fy = 0.5 * cfg.height / math.tan(math.radians(cfg.fovy_deg) / 2)
    cx = cfg.cx if cfg.cx >= 0 else (cfg.width - 1) / 2
    cy = cfg.cy if cfg.cy >= 0 else (cfg.height - 1) / 2
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_to_world(cfg: CameraConfig) -> jnp.ndarray:
    """Camera pose (4, 4) float32 from position + look-at: columns are the camera's x (right),
    y (down) and z (forward) axes in the world frame, then its centre."""
    return jnp.asarray(_pose_np(cfg), jnp.float32)


def _pose_np(cfg: CameraConfig) -> np.ndarray:
    position = np.asarray(cfg.position, np.float64)
    forward = np.asarray(cfg.look_at, np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(cfg.up, np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
    return pose


def pixel_directions(cfg: CameraConfig) -> jnp.ndarray:
    """Camera-frame ray directions (H*W, 3) with z = 1, row-major (index = v * W + u)."""
    k = _intrinsics_np(cfg)
    v, u = np.meshgrid(np.arange(cfg.height), np.arange(cfg.width), indexing="ij")
    dirs = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, np.float64)], -1)
    return jnp.asarray(dirs.reshape(-1, 3), jnp.float32)


def depth_to_points(depth: jnp.ndarray, intrinsics: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Back-project depth (..., H, W) m with K (..., 3, 3) -> (points (..., H*W, 3) camera frame, m,
    valid (..., H*W) bool = depth > 0). Invalid points are 0. Row-major pixel order (v * W + u)."""
    if depth.ndim < 2:
        raise ValueError(f"depth: expected shape (..., H, W), got {depth.shape}")
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics: expected shape (..., 3, 3), got {intrinsics.shape}")
    height, width = depth.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32),
                        indexing="ij")
    fx, fy = intrinsics[..., 0, 0, None, None], intrinsics[..., 1, 1, None, None]
    cx, cy = intrinsics[..., 0, 2, None, None], intrinsics[..., 1, 2, None, None]
    z = depth.astype(jnp.float32)
    points = jnp.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    return points.reshape(*depth.shape[:-2], height * width, 3), (z > 0).reshape(*depth.shape[:-2], -1)
