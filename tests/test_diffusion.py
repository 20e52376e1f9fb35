"""DDPM/DDIM against hand-derived values and a float64 numpy reference."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.policy import diffusion
from foarjax.policy.diffusion import DiffusionConfig


def test_schedule_values_match_reference_numbers():
    cfg = DiffusionConfig()
    betas = diffusion.squaredcos_cap_v2_betas(100)
    abar = diffusion.alphas_cumprod(cfg)
    assert betas.shape == (100,)
    np.testing.assert_allclose(betas[0], 6.31e-4, rtol=2e-3)
    assert betas[99] == 0.999
    np.testing.assert_allclose(abar[0], 0.99937, rtol=1e-5)
    np.testing.assert_allclose(abar[49], 0.4938, rtol=1e-3)
    np.testing.assert_allclose(abar[95], 3.88e-3, rtol=2e-3)
    np.testing.assert_allclose(abar[99], 2.4e-7, rtol=5e-2)
    # Uncapped steps telescope: abar_i = abar(i+1 / N) / abar(0).
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    np.testing.assert_allclose(abar[70], f(71 / 100) / f(0), rtol=1e-12)


def test_inference_timesteps_leading_spacing():
    np.testing.assert_array_equal(diffusion.inference_timesteps(DiffusionConfig()), np.arange(95, -1, -5))
    np.testing.assert_array_equal(diffusion.inference_timesteps(DiffusionConfig(100, 8)),
                                  [84, 72, 60, 48, 36, 24, 12, 0])


def test_bad_config_raises():
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionConfig(num_train_steps=10, num_inference_steps=20)
    with pytest.raises(ValueError, match="sampler_unroll"):
        DiffusionConfig(sampler_unroll=0)


def _numpy_ddim_step(x_t, eps, abar_t, abar_prev, clip):
    x0 = (x_t - np.sqrt(1 - abar_t) * eps) / np.sqrt(abar_t)
    x0 = np.clip(x0, -clip, clip)
    return np.sqrt(abar_prev) * x0 + np.sqrt(1 - abar_prev) * eps


def test_ddim_step_matches_numpy_float64():
    rng = np.random.default_rng(0)
    cfg = DiffusionConfig()
    abar = diffusion.alphas_cumprod(cfg)
    x_t = rng.normal(size=(3, 20, 10)) * 1.5
    eps = rng.normal(size=(3, 20, 10))
    for t, prev in [(95, 90), (50, 45), (5, 0)]:
        want = _numpy_ddim_step(x_t, eps, abar[t], abar[prev], 1.0)
        got = diffusion.ddim_step(cfg, jnp.asarray(x_t, jnp.float32), jnp.asarray(eps, jnp.float32),
                                  jnp.float32(abar[t]), jnp.float32(abar[prev]))
        np.testing.assert_allclose(np.asarray(got), want, rtol=2e-4, atol=2e-4)


def test_full_sampler_matches_numpy_chain_with_a_fixed_denoiser():
    rng = np.random.default_rng(1)
    cfg = DiffusionConfig()
    abar = diffusion.alphas_cumprod(cfg)
    w = rng.normal(size=(4, 4)) * 0.3
    x_T = rng.normal(size=(2, 5, 4))

    def eps_np(x, t):
        return np.tanh(x @ w) + t / 100.0

    x = x_T.copy()
    for t in range(95, -1, -5):
        prev = abar[t - 5] if t - 5 >= 0 else 1.0
        x = _numpy_ddim_step(x, eps_np(x, t), abar[t], prev, 1.0)

    wj = jnp.asarray(w, jnp.float32)
    denoiser = lambda xt, t: jnp.tanh(xt @ wj) + t[:, None, None] / 100.0
    got = jax.jit(lambda x0: diffusion.ddim_sample(cfg, denoiser, x0))(jnp.asarray(x_T, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), x, rtol=1e-3, atol=1e-3)
    # per-step inputs arrive in chain order (here t / 100 itself), whatever the unroll
    offsets = jnp.asarray(diffusion.inference_timesteps(cfg) / 100.0, jnp.float32)
    with_inputs = lambda xt, t, offset: jnp.tanh(xt @ wj) + offset
    for unroll in (1, 3, 20):
        run = dataclasses.replace(cfg, sampler_unroll=unroll)
        fed = jax.jit(lambda x0: diffusion.ddim_sample(run, with_inputs, x0, per_step=offsets))
        np.testing.assert_allclose(np.asarray(fed(jnp.asarray(x_T, jnp.float32))), np.asarray(got), atol=1e-6)
    assert np.all(np.abs(x) <= 1.0 + 1e-9)


def test_oracle_denoiser_recovers_x0():
    """With eps_hat the exact noise of x_t around a known x0, every DDIM step reproduces x0."""
    cfg = DiffusionConfig()
    abar = jnp.asarray(diffusion.alphas_cumprod(cfg), jnp.float32)
    x0 = jax.random.uniform(jax.random.PRNGKey(3), (4, 20, 10), minval=-0.9, maxval=0.9)
    x_T = jax.random.normal(jax.random.PRNGKey(4), x0.shape)

    def oracle(x_t, t):
        a = abar[t][:, None, None]
        return (x_t - jnp.sqrt(a) * x0) / jnp.sqrt(1 - a)

    got = jax.jit(lambda x: diffusion.ddim_sample(cfg, oracle, x))(x_T)
    np.testing.assert_allclose(np.asarray(got), np.asarray(x0), atol=2e-3)


def test_add_noise_and_loss():
    cfg = DiffusionConfig()
    abar = diffusion.alphas_cumprod(cfg)
    rng = np.random.default_rng(2)
    x0, noise = rng.normal(size=(3, 2, 2)), rng.normal(size=(3, 2, 2))
    t = np.array([0, 49, 99])
    want = np.sqrt(abar[t])[:, None, None] * x0 + np.sqrt(1 - abar[t])[:, None, None] * noise
    got = diffusion.add_noise(cfg, jnp.asarray(x0, jnp.float32), jnp.asarray(noise, jnp.float32), jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)

    # An oracle denoiser (recovers the noise from x_t and the known x0) gives ~0 loss; zero gives ~1.
    x0j = jnp.asarray(rng.uniform(-1, 1, size=(256, 20, 10)), jnp.float32)
    abar_j = jnp.asarray(abar, jnp.float32)
    oracle = lambda xt, tt: (xt - jnp.sqrt(abar_j[tt])[:, None, None] * x0j) / jnp.sqrt(1 - abar_j[tt])[:, None, None]
    key = jax.random.PRNGKey(0)
    assert float(diffusion.ddpm_loss(cfg, oracle, x0j, key)) < 1e-4
    zero_loss = float(diffusion.ddpm_loss(cfg, lambda xt, tt: jnp.zeros_like(xt), x0j, key))
    assert abs(zero_loss - 1.0) < 0.03
