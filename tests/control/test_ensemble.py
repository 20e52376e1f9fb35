"""Temporal-ensemble buffer against a plain-Python model of the authors' EnsembleBuffer semantics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.control.ensemble import EnsembleConfig, add_chunk, clear_buffer, init_buffer, pop_action


class OracleBuffer:
    """The authors' buffer as described: per future step a list of (add time, action); every get advances
    the clock; the "act" weight of a proposal made at s is exp(-k (t - s)), normalized."""

    def __init__(self, mode, k):
        self.mode, self.k, self.timestep, self.proposals = mode, k, 0, {}

    def add(self, chunk):
        for i, action in enumerate(chunk):
            self.proposals.setdefault(self.timestep + i, []).append((self.timestep, np.asarray(action, float)))

    def get(self):
        t = self.timestep
        self.timestep += 1
        entries = sorted(self.proposals.pop(t, []), key=lambda e: e[0])
        if not entries:
            return None
        actions = np.stack([a for _, a in entries])
        times = np.array([s for s, _ in entries], float)
        if self.mode == "new":
            return actions[-1]
        if self.mode == "old":
            return actions[0]
        if self.mode == "avg":
            return actions.mean(axis=0)
        weights = np.exp(-self.k * (t - times))
        return (actions * (weights / weights.sum())[:, None]).sum(axis=0)


@pytest.mark.parametrize("mode", ["act", "new", "old", "avg"])
def test_random_sequences_match_oracle(mode):
    rng = np.random.default_rng(0)
    batch, horizon, dim, k = 3, 5, 4, 0.3  # a large k so "act" differs visibly from "avg"
    cfg = EnsembleConfig(horizon=horizon, action_dim=dim, k=k, mode=mode)
    buf = init_buffer(cfg, batch)
    oracles = [OracleBuffer(mode, k) for _ in range(batch)]
    add, pop = jax.jit(add_chunk), jax.jit(pop_action)
    for _ in range(40):
        if rng.random() < 0.6:
            chunk = rng.normal(size=(batch, horizon, dim)).astype(np.float32)
            mask = rng.random(batch) < 0.6
            buf = add(buf, jnp.asarray(chunk), jnp.asarray(mask))
            for b in np.flatnonzero(mask):
                oracles[b].add(chunk[b])
        action, valid, buf = pop(buf)
        for b in range(batch):
            want = oracles[b].get()
            assert bool(valid[b]) == (want is not None)
            if want is None:
                np.testing.assert_array_equal(np.asarray(action[b]), 0.0)
            else:
                np.testing.assert_allclose(np.asarray(action[b]), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(buf.clock), 40)


def test_act_weights_favour_newer_chunks():
    # Two constant chunks, added at clocks 0 and 3: at t = 3 the weights are exp(-3k) and exp(0).
    cfg = EnsembleConfig(horizon=6, action_dim=1, k=0.2, mode="act")
    buf = add_chunk(init_buffer(cfg, 1), jnp.zeros((1, 6, 1)))
    for _ in range(3):
        _, _, buf = pop_action(buf)
    buf = add_chunk(buf, jnp.ones((1, 6, 1)))
    action, valid, _ = pop_action(buf)
    old, new = math.exp(-0.2 * 3), 1.0
    assert bool(valid[0])
    np.testing.assert_allclose(float(action[0, 0]), new / (old + new), rtol=1e-6)
    assert float(action[0, 0]) > 0.5


def test_empty_and_expired_steps_are_invalid():
    cfg = EnsembleConfig(horizon=3, action_dim=2)
    buf = init_buffer(cfg, 2)
    action, valid, buf = pop_action(buf)
    assert not np.any(np.asarray(valid)) and np.all(np.asarray(action) == 0)
    buf = add_chunk(buf, jnp.ones((2, 3, 2)), jnp.array([True, False]))
    valids = []
    for _ in range(5):
        _, valid, buf = pop_action(buf)
        valids.append(np.asarray(valid))
    # env 0 is covered for exactly the chunk's 3 steps, env 1 never.
    np.testing.assert_array_equal(np.stack(valids), [[1, 0], [1, 0], [1, 0], [0, 0], [0, 0]])


def test_ring_wraps_without_losing_live_chunks():
    # Adding every step keeps exactly `horizon` live chunks; the ring must hold them all.
    horizon = 4
    cfg = EnsembleConfig(horizon=horizon, action_dim=1, mode="avg")
    buf = init_buffer(cfg, 1)
    oracle = OracleBuffer("avg", 0.0)
    for t in range(11):
        chunk = np.full((horizon, 1), float(t)) + np.arange(horizon)[:, None] * 0.1
        buf = add_chunk(buf, jnp.asarray(chunk[None], jnp.float32))
        oracle.add(chunk)
        action, _, buf = pop_action(buf)
        np.testing.assert_allclose(float(action[0, 0]), oracle.get()[0], rtol=1e-6)


def test_clear_resets_selected_envs_only():
    cfg = EnsembleConfig(horizon=3, action_dim=1)
    buf = add_chunk(init_buffer(cfg, 2), jnp.ones((2, 3, 1)))
    _, _, buf = pop_action(buf)
    buf = clear_buffer(buf, jnp.array([True, False]))
    np.testing.assert_array_equal(np.asarray(buf.clock), [0, 1])
    _, valid, _ = pop_action(buf)
    np.testing.assert_array_equal(np.asarray(valid), [False, True])


def test_bad_inputs_raise():
    cfg = EnsembleConfig(horizon=3, action_dim=2)
    buf = init_buffer(cfg, 2)
    with pytest.raises(ValueError, match="shape"):
        add_chunk(buf, jnp.ones((2, 4, 2)))
    with pytest.raises(ValueError, match="dtype"):
        add_chunk(buf, jnp.ones((2, 3, 2)), jnp.ones((2,), jnp.int32))
    with pytest.raises(ValueError, match="NaN"):
        add_chunk(buf, jnp.full((2, 3, 2), jnp.nan))
    with pytest.raises(ValueError, match="unknown mode"):
        EnsembleConfig(mode="hato")
    for k in (float("nan"), float("inf"), -5.0):  # -5 * 19 ages: exp(95) is no float32
        with pytest.raises(ValueError, match="EnsembleConfig.k must be a finite number >= -4.21"):
            EnsembleConfig(k=k)
    assert EnsembleConfig(k=-4.0).k == -4.0  # older chunks weigh more, still finite
