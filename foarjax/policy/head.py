"""The diffusion action head: Diffusion Policy's ConditionalUnet1D trained with DDPM, sampled with DDIM."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from foarjax.policy import diffusion
from foarjax.nn.unet1d import init_unet1d, unet1d, unet1d_apply, unet1d_film_parts
from foarjax.policy.config import PolicyConfig


def init_action_head(key, cfg: PolicyConfig, cond_dim: int) -> dict:
    """UNet1D params for an observation feature of width ``cond_dim``."""
    return init_unet1d(key, cfg.head_config(cond_dim))


def denoiser(params: dict, cfg: PolicyConfig, cond: jax.Array):
    """``eps_hat(x_t (B, T_a, action_dim), t (B,) int32)`` of the head for observation features ``cond``."""
    unet_cfg = cfg.head_config(cond.shape[-1])
    dtype = jnp.dtype(cfg.compute_dtype)
    return lambda x_t, t: unet1d(params, unet_cfg, x_t.astype(dtype), t, cond.astype(dtype))


def action_loss(params: dict, cfg: PolicyConfig, cond: jax.Array, actions: jax.Array, key) -> jax.Array:
    """Epsilon-prediction MSE (scalar float32) for target chunks ``actions`` (B, T_a, action_dim)."""
    with jax.named_scope("action_head"):
        return diffusion.ddpm_loss(cfg.diffusion, denoiser(params, cfg, cond), actions.astype(jnp.float32),
                                   key)


def sample_actions(params: dict, cfg: PolicyConfig, cond: jax.Array, key) -> jax.Array:
    """DDIM from x_T ~ N(0, I) -> (B, T_a, action_dim) float32, every value in [-clip_sample, clip_sample].

    The FiLM terms of the chain's fixed timesteps and of ``cond`` are computed once, before the chain
    (``unet1d_film_parts``); each denoising step then runs only the UNet's convolutional path."""
    unet_cfg = cfg.head_config(cond.shape[-1])
    dtype = jnp.dtype(cfg.compute_dtype)
    x_T = jax.random.normal(key, (cond.shape[0], cfg.action_horizon, cfg.action_dim), jnp.float32)
    steps = jnp.asarray(diffusion.inference_timesteps(cfg.diffusion))
    step_film, cond_film = unet1d_film_parts(params, unet_cfg, steps, cond.astype(dtype))

    def denoise(x_t, t, step_film_t):
        film = {name: cond_film[name] + step_film_t[name][None] for name in cond_film}
        return unet1d_apply(params, unet_cfg, x_t.astype(dtype), film)

    return diffusion.ddim_sample(cfg.diffusion, denoise, x_T, per_step=step_film)
