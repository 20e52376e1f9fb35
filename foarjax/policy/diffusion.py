"""DDPM training loss and DDIM sampler for the action head (diffusers' DDIMScheduler semantics).

Schedule: ``squaredcos_cap_v2`` betas over ``num_train_steps`` (100) steps. Training predicts the noise
(epsilon prediction). Inference is deterministic DDIM (eta 0) with "leading" timestep spacing
(t = 95, 90, ..., 0 for 100/20), the predicted x0 clipped to [-clip_sample, clip_sample], and the
*unclipped* model output used as the noise direction (diffusers' default ``use_clipped_model_output=False``,
which is what FoAR/RISE/Diffusion Policy run), with alpha_bar_prev = 1 after the last step
(``set_alpha_to_one=True``). The whole sampler is one ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """Noise schedule and sampler sizes. ``clip_sample`` <= 0 disables the x0 clamp. ``sampler_unroll``:
    denoising steps per iteration of the sampler's loop (``lax.scan``'s unroll; 1 = a loop of
    ``num_inference_steps`` iterations, ``num_inference_steps`` = straight-line code, which compiles longer
    and saves the loop's per-iteration overhead at small batches). The numbers do not depend on it."""

    num_train_steps: int = 100
    num_inference_steps: int = 20
    clip_sample: float = 1.0
    sampler_unroll: int = 1

    def __post_init__(self):
        if self.num_train_steps < 1:
            raise ValueError(f"num_train_steps must be >= 1, got {self.num_train_steps}")
        if not 1 <= self.num_inference_steps <= self.num_train_steps:
            raise ValueError(f"num_inference_steps must be in [1, num_train_steps={self.num_train_steps}], "
                             f"got {self.num_inference_steps}")
        if not 1 <= self.sampler_unroll <= self.num_inference_steps:
            raise ValueError(f"sampler_unroll must be in [1, num_inference_steps={self.num_inference_steps}], "
                             f"got {self.sampler_unroll}")


def squaredcos_cap_v2_betas(num_train_steps: int) -> np.ndarray:
    """(N,) float64 betas: min(1 - abar((i+1)/N) / abar(i/N), 0.999), abar(t) = cos((t+0.008)/1.008 pi/2)^2."""
    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    n = num_train_steps
    return np.array([min(1.0 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)],
                    dtype=np.float64)


def alphas_cumprod(cfg: DiffusionConfig) -> np.ndarray:
    """(N,) float64 cumulative product of (1 - beta)."""
    return np.cumprod(1.0 - squaredcos_cap_v2_betas(cfg.num_train_steps))


def inference_timesteps(cfg: DiffusionConfig) -> np.ndarray:
    """(num_inference_steps,) int32, descending, diffusers "leading" spacing with steps_offset 0."""
    ratio = cfg.num_train_steps // cfg.num_inference_steps
    return (np.arange(cfg.num_inference_steps) * ratio)[::-1].astype(np.int32)


def add_noise(cfg: DiffusionConfig, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.  x0, noise: (B, ...); t: (B,) int."""
    abar = jnp.asarray(alphas_cumprod(cfg), jnp.float32)[t]
    abar = abar.reshape(abar.shape + (1,) * (x0.ndim - 1))
    return (jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise).astype(x0.dtype)


def ddpm_loss(cfg: DiffusionConfig, denoiser: Callable[[jax.Array, jax.Array], jax.Array], x0: jax.Array,
              key: jax.Array) -> jax.Array:
    """Epsilon-prediction MSE averaged over all elements.

    ``denoiser(x_t (B, ...), t (B,) int32) -> eps_hat (B, ...)``; x0 (B, ...) float; returns a scalar float32.
    """
    key_t, key_noise = jax.random.split(key)
    batch = x0.shape[0]
    t = jax.random.randint(key_t, (batch,), 0, cfg.num_train_steps, dtype=jnp.int32)
    noise = jax.random.normal(key_noise, x0.shape, x0.dtype)
    eps_hat = denoiser(add_noise(cfg, x0, noise, t), t)
    return jnp.mean(jnp.square(eps_hat.astype(jnp.float32) - noise.astype(jnp.float32)))


def ddim_step(cfg: DiffusionConfig, x_t: jax.Array, eps_hat: jax.Array, abar_t: jax.Array,
              abar_prev: jax.Array) -> jax.Array:
    """One deterministic DDIM update (eta 0) from x_t to x_prev; abar_* are scalars."""
    x0_hat = (x_t - jnp.sqrt(1.0 - abar_t) * eps_hat) / jnp.sqrt(abar_t)
    if cfg.clip_sample > 0:
        x0_hat = jnp.clip(x0_hat, -cfg.clip_sample, cfg.clip_sample)
    return jnp.sqrt(abar_prev) * x0_hat + jnp.sqrt(1.0 - abar_prev) * eps_hat


def ddim_sample(cfg: DiffusionConfig, denoiser: Callable[..., jax.Array], x_T: jax.Array, per_step=None
                ) -> jax.Array:
    """Run the DDIM chain from x_T (B, ...) (usually N(0, I)) to x_0 with one ``lax.scan``.

    ``denoiser(x_t, t (B,) int32) -> eps_hat`` is traced once; call this inside ``jax.jit``. ``per_step``:
    an optional pytree whose leaves have a leading axis of ``num_inference_steps``, in chain order
    (t = 95, 90, ..., 0 for 100/20; see ``inference_timesteps``); the denoiser is then called as
    ``denoiser(x_t, t, per_step_i)`` with step i's slice (e.g. timestep features computed once for the chain).
    """
    abar = alphas_cumprod(cfg)
    steps = inference_timesteps(cfg)
    ratio = cfg.num_train_steps // cfg.num_inference_steps
    prev = steps - ratio
    abar_t = jnp.asarray(abar[steps], jnp.float32)
    abar_prev = jnp.asarray(np.where(prev >= 0, abar[np.maximum(prev, 0)], 1.0), jnp.float32)
    batch = x_T.shape[0]

    def body(x, scan_in):
        t, a_t, a_prev, extra = scan_in
        t_batch = jnp.full((batch,), t, jnp.int32)
        eps_hat = denoiser(x, t_batch) if per_step is None else denoiser(x, t_batch, extra)
        x_next = ddim_step(cfg, x.astype(jnp.float32), eps_hat.astype(jnp.float32), a_t, a_prev)
        return x_next.astype(x_T.dtype), None

    x0, _ = jax.lax.scan(body, x_T, (jnp.asarray(steps), abar_t, abar_prev, per_step), unroll=cfg.sampler_unroll)
    return x0
