"""The flat training-state layout (``TrainConfig.flat_update``, ``foarjax.training.flat``): exact round
trips; the update of the tree layout on the same gradients; the tree layout's loss and gradients to float32
rounding (XLA compiles another program); checkpointed as trees, exactly, and resumed into either layout."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import policy as policy_lib
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training import optim
from foarjax.training.flat import FlatTree, as_tree
from foarjax.training.loop import restore_train_state, save_train_state
from foarjax.training.step import (TrainConfig, flat_layout, init_train_state, is_flat, make_train_step,
                                   tree_layout)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x, np.float64), np.asarray(y, np.float64))


def test_a_flat_tree_round_trips_exactly_and_takes_gradients_as_a_flat_tree():
    rng = np.random.default_rng()
    tree = {"conv": {"w": jnp.asarray(rng.normal(size=(3, 2, 5)), jnp.float32), "b": jnp.zeros((0,))},
            "head": [jnp.asarray(rng.normal(size=(7,)), jnp.bfloat16), jnp.asarray(rng.normal(size=()), jnp.float32)]}
    flat = FlatTree.of(tree)
    assert flat.buffer.shape == (30 + 0 + 7 + 1,) and flat.buffer.dtype == jnp.float32
    _leaves_equal(flat.tree(), tree)
    _leaves_equal(jax.jit(lambda f: f.tree())(flat), tree)
    assert as_tree(tree) is tree
    # the same tree's FlatTrees share one pytree structure: tree_map pairs their buffers
    assert jax.tree_util.tree_structure(flat) == jax.tree_util.tree_structure(FlatTree.of(tree))
    g = jax.grad(lambda f: jnp.sum(f.tree()["conv"]["w"] ** 2) + 3.0 * f.tree()["head"][1])(flat)
    assert isinstance(g, FlatTree)
    want = np.concatenate([2 * np.asarray(tree["conv"]["w"]).ravel(), np.zeros(7), [3.0]])
    np.testing.assert_allclose(np.asarray(g.buffer), want, rtol=1e-6)


def test_the_flat_update_is_the_tree_update_on_the_same_gradients():
    """Clip, AdamW and EMA over FlatTrees against the same over the trees, on random gradients."""
    cfg = policy_lib.policy_preset("tiny", "foar")
    state = init_train_state(policy_lib.get("foar"), cfg, TrainConfig(ema=True, flat_update=False))
    rng = np.random.default_rng()
    grads = jax.tree_util.tree_map(lambda p: jnp.asarray(rng.normal(size=p.shape) * 1e-2, p.dtype), state.params)
    flat = flat_layout(state)

    def update(s, g):
        g, norm = optim.clip_by_global_norm(g, 0.5)
        params, opt = optim.adamw_update(g, s.opt_state, s.params, 1e-3)
        opt = optim.adamw_update(g, opt, params, 1e-3)[1]  # a second step: moments that are not zero
        ema = optim.ema_update(optim.EMAState(s.ema_params, jnp.asarray(5)), params)
        return s._replace(params=params, opt_state=opt, ema_params=ema.params), norm

    (a, na), (b, nb) = jax.jit(update)(state, grads), jax.jit(update)(flat, FlatTree(FlatTree.of(grads).buffer,
                                                                                      flat.params.layout))
    assert float(na) > 0.5  # clipping acts
    np.testing.assert_allclose(float(nb), float(na), rtol=1e-6)
    b = tree_layout(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(y, np.float64), np.asarray(x, np.float64), rtol=2e-6, atol=1e-9)


# FoAR's four compilations take ~3 min of a 2-core CPU (suite time): it runs with -m slow; RISE's gradients in
# every run (the update itself: test_the_flat_update_is_the_tree_update_on_the_same_gradients)
@pytest.mark.parametrize("name", [pytest.param("foar", marks=pytest.mark.slow), "rise"])
def test_the_flat_train_step_trains_as_the_tree_step(name):
    """Loss and gradients through the flat params: the tree's, to float32 rounding (XLA compiles another
    program, whose reductions round differently); for FoAR, three train steps of each layout lose alike."""
    cfg = policy_lib.policy_preset("tiny", name)
    pol = policy_lib.get(name)
    seed = int(np.random.default_rng().integers(1 << 20))
    tree_cfg = TrainConfig(batch_size=4, warmup_steps=1, total_steps=10, ema=True, seed=seed, flat_update=False)
    state = init_train_state(pol, cfg, tree_cfg)
    batch, key = synthetic_batch(jax.random.PRNGKey(seed), cfg, 4, 128), jax.random.PRNGKey(seed + 1)

    def loss(p):
        return pol.loss(as_tree(p), state.model_state, cfg, batch, key, train=True)[0]

    la, ga = jax.jit(jax.value_and_grad(loss))(state.params)
    lb, gb = jax.jit(jax.value_and_grad(loss))(FlatTree.of(state.params))
    assert isinstance(gb, FlatTree)
    np.testing.assert_allclose(float(lb), float(la), rtol=1e-6)
    ga = np.asarray(FlatTree.of(ga).buffer, np.float64)
    np.testing.assert_allclose(np.asarray(gb.buffer, np.float64), ga, rtol=0, atol=1e-4 * np.abs(ga).max())
    if name != "foar":  # the whole step's two compilations once, for the larger policy (suite time)
        return
    losses = {}
    for flat in (False, True):
        train_cfg = dataclasses.replace(tree_cfg, flat_update=flat)
        s = init_train_state(pol, cfg, train_cfg)
        assert is_flat(s) == flat
        step = jax.jit(make_train_step(pol, cfg, train_cfg))
        for i in range(3):
            s, m = step(s, synthetic_batch(jax.random.PRNGKey(100 + i), cfg, 4, 128))
        losses[flat] = float(m["loss"])
        assert int(s.step) == 3
    np.testing.assert_allclose(losses[True], losses[False], rtol=1e-3)


def test_a_flat_state_checkpoints_as_trees_and_resumes_into_either_layout(tmp_path):
    cfg = policy_lib.policy_preset("tiny", "rise")
    pol = policy_lib.get("rise")
    flat_cfg = TrainConfig(batch_size=4, total_steps=10, ema=True, flat_update=True)
    state = init_train_state(pol, cfg, flat_cfg)
    state = state._replace(opt_state=state.opt_state._replace(
        mu=FlatTree(jnp.asarray(np.random.default_rng().normal(size=state.params.buffer.shape), jnp.float32),
                    state.params.layout)), step=jnp.asarray(7, jnp.int32))
    save_train_state(str(tmp_path), state, {"note": "test"}, keep=1)
    like_flat = jax.eval_shape(lambda: init_train_state(pol, cfg, flat_cfg))
    like_tree = jax.eval_shape(lambda: init_train_state(pol, cfg, dataclasses.replace(flat_cfg, flat_update=False)))
    back_flat = restore_train_state(str(tmp_path), like_flat, cfg)
    back_tree = restore_train_state(str(tmp_path), like_tree, cfg)
    assert is_flat(back_flat) and not is_flat(back_tree) and int(back_flat.step) == int(back_tree.step) == 7
    _leaves_equal(back_flat, state)
    _leaves_equal(back_tree, tree_layout(state))
    _leaves_equal(flat_layout(back_tree), state)
