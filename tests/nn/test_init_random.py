"""``foarjax.nn.init_random``: per-key draws outside ``pooled``; one shared buffer inside it."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.nn import init_random
from foarjax.nn.dense import init_dense


def _two_draws(key):
    k1, k2 = jax.random.split(key)
    return {"u": init_random.uniform(k1, (3, 4), -2.0, 2.0), "n": init_random.normal(k2, (5000,))}


def test_outside_pooled_the_draws_are_jax_random_on_the_key():
    key = jax.random.PRNGKey(int(np.random.default_rng().integers(1 << 30)))
    np.testing.assert_array_equal(init_random.uniform(key, (7, 3), -0.5, 1.5),
                                  jax.random.uniform(key, (7, 3), jnp.float32, -0.5, 1.5))
    np.testing.assert_array_equal(init_random.normal(key, (11,)), jax.random.normal(key, (11,), jnp.float32))


def test_pooled_serves_consecutive_slices_of_one_uniform_buffer():
    """Against float64 numpy: the uniform draw is the buffer's first 12 samples scaled, the normal draw's
    CDF gives back the next 5000 samples."""
    key = jax.random.PRNGKey(int(np.random.default_rng().integers(1 << 30)))
    out = jax.jit(lambda k: init_random.pooled(_two_draws, k))(key)
    buffer = np.asarray(jax.random.uniform(key, (12 + 5000,), jnp.float32), np.float64)
    np.testing.assert_allclose(np.asarray(out["u"]), (-2.0 + 4.0 * buffer[:12]).reshape(3, 4), rtol=1e-6, atol=1e-6)
    z = np.asarray(out["n"], np.float64)
    cdf = 0.5 * (1.0 + np.vectorize(math.erf)(z / math.sqrt(2.0)))
    np.testing.assert_allclose(cdf, buffer[12:], atol=2e-6)
    assert abs(z.mean()) < 0.06 and abs(z.std() - 1.0) < 0.05
    again = jax.jit(lambda k: init_random.pooled(_two_draws, k))(key)  # same key, same values
    np.testing.assert_array_equal(out["n"], again["n"])
    other = jax.jit(lambda k: init_random.pooled(_two_draws, k))(jax.random.fold_in(key, 1))
    assert not np.array_equal(out["n"], other["n"])


def test_pooled_layer_keeps_its_distribution():
    """A pooled torch-default dense layer has the per-key layer's bounds and spread: U(+-1/sqrt(d_in))."""
    d_in, d_out = 64, 256
    pooled = jax.jit(lambda k: init_random.pooled(init_dense, k, d_in, d_out))(jax.random.PRNGKey(3))
    bound = 1.0 / math.sqrt(d_in)
    for name in ("w", "b"):
        values = np.asarray(pooled[name])
        assert values.shape == ((d_in, d_out) if name == "w" else (d_out,))
        assert np.abs(values).max() <= bound
    assert abs(np.asarray(pooled["w"]).std() - bound / math.sqrt(3.0)) < 0.02 * bound
    assert not np.array_equal(pooled["w"], init_dense(jax.random.PRNGKey(3), d_in, d_out)["w"])


def test_pooled_rejects_an_init_that_draws_differently_each_time():
    calls = []

    def unstable(key):
        calls.append(None)
        return init_random.uniform(key, (len(calls),), 0.0, 1.0)

    with pytest.raises(RuntimeError, match="the init must draw the same shapes in the same order"):
        jax.jit(lambda k: init_random.pooled(unstable, k))(jax.random.PRNGKey(0))

    def shrinking(key):
        calls.append(None)
        return init_random.uniform(key, (10 - len(calls),), 0.0, 1.0)

    calls.clear()
    with pytest.raises(RuntimeError, match="the two passes drew 9 and 8 samples"):
        jax.jit(lambda k: init_random.pooled(shrinking, k))(jax.random.PRNGKey(0))


def test_nested_pooled_shares_the_outer_buffer():
    key = jax.random.PRNGKey(5)
    nested = jax.jit(lambda k: init_random.pooled(lambda kk: init_random.pooled(_two_draws, kk), k))(key)
    flat = jax.jit(lambda k: init_random.pooled(_two_draws, k))(key)
    np.testing.assert_array_equal(nested["u"], flat["u"])
