"""ChunkedLoop: one call and chunks of steps give the same results; shapes, progress and errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.common.chunked_loop import ChunkedLoop


def _loop(num_steps, steps_per_call):
    """carry: (B, 3) state driven by a weight matrix (an extra); outputs per step: the state and t."""

    def init(weights, start):
        return start, weights

    def body(state, t, weights):
        state = jnp.tanh(state @ weights + 0.1 * t)
        return state, {"state": state, "t": t}

    def finish(state, outputs, weights, _, start):
        return {"final": state, "states": jnp.swapaxes(outputs["state"], 0, 1), "t": outputs["t"],
                "start": start}

    return ChunkedLoop(init, body, finish, num_steps=num_steps, steps_per_call=steps_per_call)


def _reference(weights, start, num_steps):
    """numpy float64 recurrence."""
    state, states = np.asarray(start, np.float64), []
    for t in range(num_steps):
        state = np.tanh(state @ np.asarray(weights, np.float64) + 0.1 * t)
        states.append(state)
    return state, np.stack(states, axis=1)


@pytest.mark.parametrize("steps_per_call", [None, 1, 3, 4, 7, 50])
def test_chunks_equal_one_call_and_the_reference(steps_per_call):
    key_w, key_s = jax.random.split(jax.random.PRNGKey(11))
    weights = 0.5 * jax.random.normal(key_w, (3, 3))
    start = jax.random.normal(key_s, (5, 3))
    out = _loop(7, steps_per_call)(weights, start)
    whole = _loop(7, None)(weights, start)
    final, states = _reference(weights, start, 7)
    assert out["states"].shape == (5, 7, 3) and out["t"].shape == (7,)
    np.testing.assert_array_equal(np.asarray(out["t"]), np.arange(7))
    np.testing.assert_allclose(np.asarray(out["states"]), states, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["final"]), final, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["states"]), np.asarray(whole["states"]), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out["start"]), np.asarray(start))


def test_chunk_lengths_progress_and_compiled_runner():
    loop = _loop(10, 4)
    assert loop.chunk_lengths == [4, 4, 2]
    assert _loop(10, None).chunk_lengths == [10] and _loop(10, 10).chunk_lengths == [10]
    weights, start = jnp.eye(3) * 0.9, jnp.ones((2, 3))
    seen = []
    direct = loop(weights, start, on_chunk=lambda done, total: seen.append((done, total)))
    assert seen == [(4, 10), (8, 10), (10, 10)]
    runner = loop.compile(weights, start)
    seen.clear()
    compiled = runner(weights, start, on_chunk=lambda done, total: seen.append(done))
    assert seen == [4, 8, 10]
    np.testing.assert_array_equal(np.asarray(compiled["states"]), np.asarray(direct["states"]))
    whole_runner = _loop(10, None).compile(weights, start)
    np.testing.assert_allclose(np.asarray(whole_runner(weights, start)["final"]), np.asarray(direct["final"]),
                               atol=1e-6)


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="num_steps"):
        _loop(0, None)
    with pytest.raises(ValueError, match="steps_per_call"):
        _loop(5, 0)
