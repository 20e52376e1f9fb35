"""The action head's DDIM sampler (precomputed FiLM terms, optional unrolled chain) against the plain chain."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.policy import diffusion
from foarjax.nn.unet1d import unet1d
from foarjax.policy import policy_preset
from foarjax.policy.head import init_action_head, sample_actions

CFG = policy_preset("tiny", "foar")
COND_DIM = 12


def _plain_chain(params, cfg, cond, key):
    """The chain as a textbook sampler writes it: the whole UNet (FiLM included) at every step."""
    unet_cfg = cfg.head_config(cond.shape[-1])
    x_T = jax.random.normal(key, (cond.shape[0], cfg.action_horizon, cfg.action_dim), jnp.float32)
    return diffusion.ddim_sample(cfg.diffusion, lambda x, t: unet1d(params, unet_cfg, x, t, cond), x_T)


def test_sampler_matches_the_plain_chain_and_does_not_depend_on_unroll():
    params = init_action_head(jax.random.PRNGKey(0), CFG, COND_DIM)
    cond = jax.random.normal(jax.random.PRNGKey(1), (3, COND_DIM))
    key = jax.random.PRNGKey(2)
    want = np.asarray(jax.jit(_plain_chain, static_argnums=1)(params, CFG, cond, key))
    sample = jax.jit(sample_actions, static_argnums=1)
    got = np.asarray(sample(params, CFG, cond, key))
    assert got.shape == (3, CFG.action_horizon, CFG.action_dim)
    # two float32 programs of the same 20-step chain: their roundings differ by up to ~1.5e-5 (more with the
    # suite's cheaper LLVM optimization level, tests/conftest.py), far below any effect of a wrong step
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=2e-5)
    assert np.all(np.abs(got) <= CFG.diffusion.clip_sample)
    unrolled = dataclasses.replace(CFG, diffusion=dataclasses.replace(CFG.diffusion, sampler_unroll=4))
    np.testing.assert_allclose(np.asarray(sample(params, unrolled, cond, key)), got, rtol=1e-4, atol=2e-5)
