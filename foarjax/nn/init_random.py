"""Random draws for parameter initialization, optionally served from one shared buffer.

Every ``init_*`` function draws its weights through ``uniform`` and ``normal`` below. Called as is, they
are ``jax.random.uniform`` / ``jax.random.normal`` on the key given, so each module's init is a pure
function of its key.

A whole model's init has hundreds of draws, and XLA compiles each as its own random-bit generator and
conversion (~45 ms apiece on a 2-core CPU; the FoAR ``small`` init compiled in ~20 s). ``pooled(fn, key)``
traces ``fn`` twice inside one program: first to count the draws, then serving them in call order from
slices of a single uniform buffer drawn from ``key``. The keys passed to the ``init_*`` functions are then
unused, and XLA removes their splits. The result is a pure function of ``key`` too, with the same
distributions, but different values from the per-key draws.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from typing import Callable

import jax
import jax.numpy as jnp

_SOURCE: contextvars.ContextVar = contextvars.ContextVar("foarjax_init_random_source", default=None)


class _Counter:
    """First pass: counts the float32 samples each draw asks for; returns zeros of the right shape."""

    def __init__(self):
        self.total = 0

    def take(self, shape: tuple[int, ...]) -> jax.Array:
        self.total += math.prod(shape)
        return jnp.zeros(shape, jnp.float32)


class _Buffer:
    """Second pass: hands out consecutive slices of one (total,) buffer of U[0, 1) samples."""

    def __init__(self, samples: jax.Array):
        self.samples = samples
        self.offset = 0

    def take(self, shape: tuple[int, ...]) -> jax.Array:
        size = math.prod(shape)
        if self.offset + size > self.samples.shape[0]:
            raise RuntimeError(f"init_random.pooled: the second pass drew more than the {self.samples.shape[0]} "
                               "samples the first counted; the init must draw the same shapes in the same "
                               "order every time")
        out = jax.lax.slice_in_dim(self.samples, self.offset, self.offset + size).reshape(shape)
        self.offset += size
        return out


@contextlib.contextmanager
def _serving(source):
    token = _SOURCE.set(source)
    try:
        yield source
    finally:
        _SOURCE.reset(token)


def uniform(key: jax.Array, shape: tuple[int, ...], low: float, high: float) -> jax.Array:
    """``shape`` float32 samples of U[low, high)."""
    source = _SOURCE.get()
    if source is None:
        return jax.random.uniform(key, shape, jnp.float32, low, high)
    return low + (high - low) * source.take(tuple(shape))


def normal(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """``shape`` float32 samples of N(0, 1)."""
    source = _SOURCE.get()
    if source is None:
        return jax.random.normal(key, shape, jnp.float32)
    # Inverse CDF of a uniform kept inside the open interval (-1, 1), as jax.random.normal does.
    tiny = jnp.finfo(jnp.float32).eps
    u = jnp.clip(2.0 * source.take(tuple(shape)) - 1.0, -1.0 + tiny, 1.0 - tiny)
    return math.sqrt(2.0) * jax.lax.erf_inv(u)


def pooled(fn: Callable, key: jax.Array, *args, **kwargs):
    """``fn(key, *args, **kwargs)`` with every ``uniform``/``normal`` draw inside it served from one
    buffer of U[0, 1) samples drawn from ``key``; meant for a model's whole init inside ``jax.jit``."""
    if _SOURCE.get() is not None:  # already inside a pooled init: share its buffer
        return fn(key, *args, **kwargs)
    with _serving(_Counter()) as counter:
        jax.eval_shape(lambda k: fn(k, *args, **kwargs), key)
    samples = jax.random.uniform(key, (max(counter.total, 1),), jnp.float32)
    with _serving(_Buffer(samples)) as buffer:
        out = fn(key, *args, **kwargs)
    if buffer.offset != counter.total:
        raise RuntimeError(f"init_random.pooled: the two passes drew {counter.total} and {buffer.offset} "
                           "samples; the init must draw the same shapes in the same order every time")
    return out
