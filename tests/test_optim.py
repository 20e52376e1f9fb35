"""AdamW, schedule, clipping and EMA against float64 derivations."""

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.training import optim


def test_adamw_three_steps_match_float64_torch_semantics():
    # Written out from a float64 numpy derivation of torch.optim.AdamW (lr 0.1, wd 0.1, betas 0.95/0.999).
    expected = [[0.89000001, -1.880000003333, 0.3950000005],
                [0.915150195926, -1.818763556317, 0.296978392851],
                [0.919183673505, -1.766814098653, 0.25049299612]]
    grads = [[0.1, -0.3, 2.0], [-0.2, 0.1, 1.0], [0.05, 0.0, -1.0]]
    params = {"w": jnp.array([1.0, -2.0, 0.5], jnp.float32)}
    state = optim.adamw_init(params)
    update = jax.jit(lambda g, s, p: optim.adamw_update(g, s, p, 0.1, weight_decay=0.1))
    for g, want in zip(grads, expected):
        params, state = update({"w": jnp.array(g, jnp.float32)}, state, params)
        np.testing.assert_allclose(np.asarray(params["w"]), want, rtol=1e-6, atol=1e-6)
    assert int(state.count) == 3


def test_adamw_random_pytree_matches_numpy():
    rng = np.random.default_rng(0)
    shapes = {"a": (3, 4), "b": {"c": (5,), "d": [(2,), (1, 2)]}}
    leaves_shapes, treedef = jax.tree_util.tree_flatten(shapes, is_leaf=lambda x: isinstance(x, tuple))
    p_np = [rng.normal(size=s) for s in leaves_shapes]
    m_np = [np.zeros(s) for s in leaves_shapes]
    v_np = [np.zeros(s) for s in leaves_shapes]
    params = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, jnp.float32) for x in p_np])
    state = optim.adamw_init(params)
    lr, wd, b1, b2, eps = 3e-3, 1e-2, 0.9, 0.99, 1e-8
    for k in range(1, 5):
        g_np = [rng.normal(size=s) for s in leaves_shapes]
        grads = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x, jnp.float32) for x in g_np])
        params, state = optim.adamw_update(grads, state, params, lr, b1=b1, b2=b2, eps=eps, weight_decay=wd)
        for i, g in enumerate(g_np):
            p_np[i] = p_np[i] * (1 - lr * wd)
            m_np[i] = b1 * m_np[i] + (1 - b1) * g
            v_np[i] = b2 * v_np[i] + (1 - b2) * g * g
            p_np[i] = p_np[i] - lr / (1 - b1 ** k) * m_np[i] / (np.sqrt(v_np[i]) / np.sqrt(1 - b2 ** k) + eps)
    for got, want in zip(jax.tree_util.tree_leaves(params), p_np):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)


def test_warmup_cosine_key_steps():
    f = lambda s: float(optim.warmup_cosine(s, 2.0, 10, 110))
    assert f(0) == 0.0
    np.testing.assert_allclose(f(5), 1.0, rtol=1e-6)
    np.testing.assert_allclose(f(10), 2.0, rtol=1e-6)
    np.testing.assert_allclose(f(35), 2.0 * 0.5 * (1 + np.cos(np.pi * 0.25)), rtol=1e-6)
    np.testing.assert_allclose(f(60), 1.0, rtol=1e-6)
    assert abs(f(110)) < 1e-6 and abs(f(500)) < 1e-6
    # Jittable with a traced step.
    np.testing.assert_allclose(float(jax.jit(lambda s: optim.warmup_cosine(s, 2.0, 10, 110))(60)), 1.0, rtol=1e-6)


def test_clip_by_global_norm():
    grads = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([[4.0]])}
    clipped, norm = optim.clip_by_global_norm(grads, 1.0)
    np.testing.assert_allclose(float(norm), 5.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(clipped["a"]), [0.6, 0.0], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(clipped["b"]), [[0.8]], rtol=1e-5)
    unclipped, _ = optim.clip_by_global_norm(grads, 10.0)
    np.testing.assert_allclose(np.asarray(unclipped["a"]), [3.0, 0.0])


def test_ema_decay_schedule_and_update():
    # s = count - 1; decay = 1 - (1 + s)^-0.75, 0 for s <= 0, capped at 0.9999.
    np.testing.assert_allclose([float(optim.ema_decay(c)) for c in (0, 1, 2, 3, 10, 100)],
                               [0.0, 0.0, 0.4053964424986395, 0.5613086623491692, 0.8221720589961077,
                                0.9683772233983162], rtol=1e-6)
    np.testing.assert_allclose(float(optim.ema_decay(10 ** 9)), 0.9999, rtol=1e-7)
    ema = optim.ema_init({"w": jnp.array([0.0])})
    ema = optim.ema_update(ema, {"w": jnp.array([4.0])})      # decay 0: copy
    np.testing.assert_allclose(np.asarray(ema.params["w"]), [4.0])
    ema = optim.ema_update(ema, {"w": jnp.array([8.0])})      # decay 0 again (s = 0)
    ema = optim.ema_update(ema, {"w": jnp.array([0.0])})      # decay 0.4054
    np.testing.assert_allclose(np.asarray(ema.params["w"]), [8.0 * 0.4053964424986395], rtol=1e-6)
    assert int(ema.count) == 3
