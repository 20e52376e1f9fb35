"""Wrist force/torque sensor model: what a small 6-axis F/T sensor between flange and gripper reports.

The physical signal comes from MuJoCo's ``force`` and ``torque`` sensors at the flange site: the
wrench that the flange side exerts on everything beyond it (gripper, held tool, contacts), expressed
in the site frame. It therefore already contains the gripper + tool weight and the inertial load
when the wrist accelerates; this module adds what makes real readings hard to use:

    reading = raw + bias + noise,   bias ~ N(0, diag(bias_std^2)) once per episode,
                                    noise ~ N(0, diag(noise_std^2)) per sample (white, 100 Hz),

optionally clipped at the sensor's full scale and smoothed by a first-order low-pass (the
anti-aliasing filter of the sensor electronics). All functions are pure and vmappable; the six
channels are ordered (Fx, Fy, Fz, Tx, Ty, Tz) in N and N*m. Parameters and their justification:
docs/decisions/sensors.md.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp


Six = tuple[float, float, float, float, float, float]


@dataclasses.dataclass(frozen=True)
class FTSensorConfig:
    """A 6-axis wrist F/T sensor (defaults: a small optical/strain-gauge sensor such as an OptoForce
    HEX-E or ATI Mini45 carrying a ~1 kg gripper). Per-axis tuples are (Fx, Fy, Fz, Tx, Ty, Tz).

    rate_hz: sampling rate (the task samples the physics every ``1 / (rate_hz * dt)`` substeps).
    bias_std: std of the per-episode constant offset (N, N*m): the sensor is not tared.
    noise_std: std of the white measurement noise per sample (N, N*m).
    full_scale: saturation limits (N, N*m), or None for no clipping.
    low_pass_cutoff_hz: first-order low-pass cutoff; 0 disables it (``low_pass_ft`` is then identity).
    """

    rate_hz: float = 100.0
    bias_std: Six = (2.0, 2.0, 2.0, 0.1, 0.1, 0.1)
    noise_std: Six = (0.1, 0.1, 0.2, 0.005, 0.005, 0.003)
    full_scale: Optional[Six] = (200.0, 200.0, 200.0, 15.0, 15.0, 15.0)
    low_pass_cutoff_hz: float = 0.0

    def __post_init__(self):
        if not self.rate_hz > 0:
            raise ValueError(f"FTSensorConfig.rate_hz must be > 0, got {self.rate_hz}")
        for name in ("bias_std", "noise_std") + (("full_scale",) if self.full_scale is not None else ()):
            values = getattr(self, name)
            if len(values) != 6 or any(not math.isfinite(v) or v < 0 for v in values):
                raise ValueError(f"FTSensorConfig.{name} must be 6 finite values >= 0, got {values}")
        if not 0 <= self.low_pass_cutoff_hz < self.rate_hz / 2:
            raise ValueError(f"FTSensorConfig.low_pass_cutoff_hz must be in [0, rate_hz/2), "
                             f"got {self.low_pass_cutoff_hz}")


def sample_ft_bias(key: jax.Array, cfg: FTSensorConfig) -> jnp.ndarray:
    """Per-episode constant offset (6,) float32, N and N*m, sensor frame."""
    return jax.random.normal(key, (6,), jnp.float32) * jnp.asarray(cfg.bias_std, jnp.float32)


def read_ft(cfg: FTSensorConfig, raw_force_torque: jnp.ndarray, bias: jnp.ndarray,
            key: jax.Array) -> jnp.ndarray:
    """Sensor readings (..., 6) from the raw MJX force/torque sensor output (..., 6), sensor frame.

    ``raw_force_torque`` is (force, torque) of the flange site as MJX computes it (load + contacts);
    ``bias`` (6,) from ``sample_ft_bias``; each sample gets independent white noise from ``key``.
    """
    if raw_force_torque.shape[-1:] != (6,):
        raise ValueError(f"raw_force_torque: expected shape (..., 6), got {raw_force_torque.shape}")
    if bias.shape != (6,):
        raise ValueError(f"bias: expected shape (6,), got {bias.shape}")
    noise = jax.random.normal(key, raw_force_torque.shape, jnp.float32)
    reading = raw_force_torque + bias + noise * jnp.asarray(cfg.noise_std, jnp.float32)
    if cfg.full_scale is not None:
        limit = jnp.asarray(cfg.full_scale, jnp.float32)
        reading = jnp.clip(reading, -limit, limit)
    return reading.astype(jnp.float32)


def low_pass_ft(cfg: FTSensorConfig, readings: jnp.ndarray, previous: jnp.ndarray
                ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """First-order low-pass over a window of consecutive samples (T, 6), oldest first.

    ``previous`` (6,) is the last filtered sample of the previous window (use the first reading at
    episode start). Returns (filtered (T, 6), last filtered sample (6,)) so the caller can carry the
    filter state across control steps. Identity when ``cfg.low_pass_cutoff_hz == 0``.
    """
    if readings.ndim != 2 or readings.shape[-1] != 6:
        raise ValueError(f"readings: expected shape (T, 6), got {readings.shape}")
    if cfg.low_pass_cutoff_hz == 0:
        return readings, readings[-1]
    # Exact discretization of dy/dt = (x - y) / tau with x held over one sample period.
    alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.low_pass_cutoff_hz / cfg.rate_hz)

    def step(state, x):
        state = state + alpha * (x - state)
        return state, state

    last, filtered = jax.lax.scan(step, previous.astype(readings.dtype), readings)
    return filtered, last
