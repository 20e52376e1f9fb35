"""AdamW, warmup+cosine learning-rate schedule, global-norm clipping and EMA as pure pytree functions.

Semantics follow the authors' stack: ``torch.optim.AdamW`` (decoupled decay applied before the
bias-corrected Adam step), diffusers' ``get_cosine_schedule_with_warmup`` and Diffusion Policy's
``EMAModel`` power schedule. Everything is jittable and works on any pytree of float arrays.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


class AdamWState(NamedTuple):
    """``count``: int32 scalar, steps taken; ``mu``/``nu``: first/second moments shaped like the params."""

    count: jax.Array
    mu: PyTree
    nu: PyTree


def adamw_init(params: PyTree) -> AdamWState:
    """Zero moments (float32) and a zero step count."""
    zeros = jax.tree_util.tree_map(lambda p: jnp.zeros(jnp.shape(p), jnp.float32), params)
    return AdamWState(count=jnp.zeros((), jnp.int32), mu=zeros,
                      nu=jax.tree_util.tree_map(jnp.zeros_like, zeros))


def adamw_update(grads: PyTree, opt_state: AdamWState, params: PyTree, lr, *, b1: float = 0.95,
                 b2: float = 0.999, eps: float = 1e-8, weight_decay: float = 1e-6
                 ) -> tuple[PyTree, AdamWState]:
    """One AdamW step with PyTorch semantics; ``lr`` may be a traced scalar. Returns (params, opt_state).

    p <- p (1 - lr wd);  m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2;
    p <- p - lr / (1 - b1^k) * m / (sqrt(v) / sqrt(1 - b2^k) + eps), with k the 1-based step count.
    """
    count = opt_state.count + 1
    k = count.astype(jnp.float32)
    lr = jnp.asarray(lr, jnp.float32)
    # 1 - b^k as -expm1(k log b): direct subtraction loses ~3 digits in float32 for b2 = 0.999.
    step_size = lr / -jnp.expm1(k * math.log(b1))
    sqrt_bias2 = jnp.sqrt(-jnp.expm1(k * math.log(b2)))
    mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1.0 - b1) * g.astype(jnp.float32), opt_state.mu, grads)
    nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1.0 - b2) * jnp.square(g.astype(jnp.float32)),
                                opt_state.nu, grads)

    def new_param(p, m, v):
        p32 = p.astype(jnp.float32) * (1.0 - lr * weight_decay)
        return (p32 - step_size * m / (jnp.sqrt(v) / sqrt_bias2 + eps)).astype(p.dtype)

    params = jax.tree_util.tree_map(new_param, params, mu, nu)
    return params, AdamWState(count=count, mu=mu, nu=nu)


def warmup_cosine(step, base_lr: float, warmup_steps: int, total_steps: int) -> jax.Array:
    """Learning rate at ``step`` (0-based): linear warmup k/warmup, then half a cosine from 1 to 0.

    Same factor as diffusers' ``get_cosine_schedule_with_warmup(num_cycles=0.5)``; float32 scalar.
    """
    step = jnp.asarray(step, jnp.float32)
    # warmup_steps / total_steps may be traced (a schedule fitted after compilation, foarjax.training.fit).
    warmup_steps, total_steps = jnp.asarray(warmup_steps, jnp.float32), jnp.asarray(total_steps, jnp.float32)
    warm = step / jnp.maximum(1.0, warmup_steps)
    # Clamped so that steps past ``total_steps`` stay at 0 (diffusers' cosine would rise again).
    progress = jnp.clip((step - warmup_steps) / jnp.maximum(1.0, total_steps - warmup_steps), 0.0, 1.0)
    cosine = 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
    return base_lr * jnp.where(step < warmup_steps, warm, cosine)


def global_norm(tree: PyTree) -> jax.Array:
    """sqrt(sum of squares over every leaf), float32 scalar."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def clip_by_global_norm(grads: PyTree, max_norm: float) -> tuple[PyTree, jax.Array]:
    """Scale ``grads`` so their global norm is at most ``max_norm`` (torch ``clip_grad_norm_``, eps 1e-6).

    Returns (clipped grads, the norm before clipping).
    """
    norm = global_norm(grads)
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
    return jax.tree_util.tree_map(lambda g: (g * scale).astype(g.dtype), grads), norm


class EMAState(NamedTuple):
    """``params``: the averaged weights; ``count``: int32 updates applied so far."""

    params: PyTree
    count: jax.Array


def ema_init(params: PyTree) -> EMAState:
    """Start the average at a copy of ``params``."""
    return EMAState(params=jax.tree_util.tree_map(jnp.asarray, params), count=jnp.zeros((), jnp.int32))


def ema_decay(count, *, update_after_step: int = 0, inv_gamma: float = 1.0, power: float = 0.75,
              min_value: float = 0.0, max_value: float = 0.9999) -> jax.Array:
    """Diffusion Policy's decay for the ``count``-th update: 1 - (1 + s/inv_gamma)^-power, s = count - after - 1.

    It is 0 for s <= 0 (the first update copies the weights) and is clipped to [min_value, max_value].
    """
    s = jnp.maximum(0.0, jnp.asarray(count, jnp.float32) - update_after_step - 1)
    value = 1.0 - (1.0 + s / inv_gamma) ** -power
    return jnp.where(s <= 0, 0.0, jnp.clip(value, min_value, max_value))


def ema_update(ema: EMAState, params: PyTree, **decay_kwargs) -> EMAState:
    """ema <- decay ema + (1 - decay) params, decay from ``ema_decay(ema.count)``; then count + 1."""
    decay = ema_decay(ema.count, **decay_kwargs)
    averaged = jax.tree_util.tree_map(
        lambda e, p: (decay * e.astype(jnp.float32) + (1.0 - decay) * p.astype(jnp.float32)).astype(e.dtype),
        ema.params, params)
    return EMAState(params=averaged, count=ema.count + 1)
