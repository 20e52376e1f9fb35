import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nn_numpy_reference as ref
from foarjax.nn import UNet1DConfig, init_unet1d, unet1d
from foarjax.nn.unet1d import res_block_names, unet1d_apply, unet1d_film_parts

TINY = UNet1DConfig(input_dim=3, global_cond_dim=6, step_embed_dim=8, down_dims=(8, 16), kernel_size=3, n_groups=2)


def _np_step_embedding(t, dim):
    half = dim // 2
    f = np.exp(-np.arange(half) * math.log(10000.0) / (half - 1))
    return np.concatenate([np.sin(t[:, None] * f), np.cos(t[:, None] * f)], axis=-1)


def _np_conv_block(p, x, groups):
    k = p["conv"]["w"].shape[0]
    return ref.mish(ref.group_norm(p["norm"], ref.conv1d(p["conv"], x, 1, k // 2), groups))


def _np_res_block(p, x, cond, groups):
    out = _np_conv_block(p["block0"], x, groups)
    film = ref.dense(p["film"], ref.mish(cond))
    c = out.shape[-1]
    out = film[:, None, :c] * out + film[:, None, c:]
    out = _np_conv_block(p["block1"], out, groups)
    return out + (ref.conv1d(p["residual"], x) if "residual" in p else x)


def _np_unet(p, cfg, sample, t, global_cond):
    """Diffusion Policy's ConditionalUnet1D.forward, channels-last, float64."""
    step = _np_step_embedding(t, cfg.step_embed_dim)
    step = ref.dense(p["step_encoder"]["linear2"], ref.mish(ref.dense(p["step_encoder"]["linear1"], step)))
    cond = np.concatenate([step, global_cond], axis=-1)
    x, skips = sample, []
    for i in range(len(cfg.down_dims)):
        level = p["down"][f"level{i}"]
        x = _np_res_block(level["res1"], _np_res_block(level["res0"], x, cond, cfg.n_groups), cond, cfg.n_groups)
        skips.append(x)
        if i < len(cfg.down_dims) - 1:
            x = ref.conv1d(level["downsample"], x, 2, 1)
    for name in ("res0", "res1"):
        x = _np_res_block(p["mid"][name], x, cond, cfg.n_groups)
    for i in range(len(cfg.down_dims) - 1):
        level = p["up"][f"level{i}"]
        x = np.concatenate([x, skips.pop()], axis=-1)
        x = _np_res_block(level["res1"], _np_res_block(level["res0"], x, cond, cfg.n_groups), cond, cfg.n_groups)
        x = ref.conv_transpose1d(level["upsample"], x, 2, 1)
    return ref.conv1d(p["final"]["conv"], _np_conv_block(p["final"]["block"], x, cfg.n_groups))


def _perturb_norms(rng, tree):
    if set(tree) == {"scale", "bias"}:
        return {k: v + jnp.asarray(rng.normal(scale=0.3, size=v.shape), jnp.float32) for k, v in tree.items()}
    return {k: _perturb_norms(rng, v) if isinstance(v, dict) else v for k, v in tree.items()}


unet = jax.jit(unet1d, static_argnums=1)


@pytest.mark.parametrize("down_dims,horizon", [((8, 16), 8), ((8, 16, 16), 12)])
def test_unet_matches_numpy(down_dims, horizon):
    rng = np.random.default_rng(91 + horizon)
    cfg = UNet1DConfig(input_dim=3, global_cond_dim=6, step_embed_dim=8, down_dims=down_dims, kernel_size=3,
                       n_groups=2)
    params = _perturb_norms(rng, init_unet1d(jax.random.key(horizon), cfg))
    sample, cond = rng.normal(size=(2, horizon, 3)), rng.normal(size=(2, 6))
    t = np.array([3, 97])
    out = unet(params, cfg, jnp.asarray(sample, jnp.float32), jnp.asarray(t), jnp.asarray(cond, jnp.float32))
    want = _np_unet(ref.f64(params), cfg, sample, t.astype(np.float64), cond)
    assert out.shape == sample.shape
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-4, atol=1e-4)


def test_film_split_into_step_and_condition_parts_matches_the_direct_film():
    """The sampler's precomputed FiLM (step part of each timestep + condition part) against ``unet1d``."""
    rng = np.random.default_rng(93)
    cfg = UNet1DConfig(input_dim=3, global_cond_dim=6, step_embed_dim=8, down_dims=(8, 16, 16), kernel_size=3,
                       n_groups=2)
    params = _perturb_norms(rng, init_unet1d(jax.random.key(7), cfg))
    timesteps = np.array([95, 40, 0])
    sample = jnp.asarray(rng.normal(size=(2, 12, 3)), jnp.float32)
    cond = jnp.asarray(rng.normal(size=(2, 6)), jnp.float32)
    step_parts, cond_parts = unet1d_film_parts(params, cfg, jnp.asarray(timesteps), cond)
    assert set(step_parts) == set(cond_parts) == set(res_block_names(cfg)) and len(res_block_names(cfg)) == 12
    assert step_parts["mid/res0"].shape == (3, 32) and cond_parts["down/level0/res1"].shape == (2, 16)
    apply = jax.jit(unet1d_apply, static_argnums=1)
    for i, t in enumerate(timesteps):
        film = {name: cond_parts[name] + step_parts[name][i][None] for name in cond_parts}
        np.testing.assert_allclose(np.asarray(apply(params, cfg, sample, film)),
                                   np.asarray(unet(params, cfg, sample, jnp.array([t, t]), cond)), rtol=1e-5, atol=1e-5)


def test_structure_film_residual_and_unused_skip():
    params = init_unet1d(jax.random.key(0), TINY)
    down0 = params["down"]["level0"]
    assert "residual" in down0["res0"] and "residual" not in down0["res1"]  # 1x1 conv only where in != out
    assert down0["res0"]["residual"]["w"].shape == (1, 3, 8)
    assert down0["res0"]["film"]["w"].shape == (TINY.cond_dim, 2 * 8)  # scale and bias from [step ; cond]
    assert "downsample" in down0 and "downsample" not in params["down"]["level1"]
    assert params["up"]["level0"]["res0"]["block0"]["conv"]["w"].shape == (3, 2 * 16, 8)
    assert params["up"]["level0"]["upsample"]["w"].shape == (4, 8, 8)
    assert set(params["up"]) == {"level0"}  # two down levels -> one up level; the down0 skip is unused
    # FiLM: zero weights and bias (1, .., 1 | 0, .., 0) make the modulation an identity.
    rng = np.random.default_rng(92)
    sample = jnp.asarray(rng.normal(size=(1, 8, 3)), jnp.float32)
    cond_a, cond_b = (jnp.asarray(rng.normal(size=(1, 6)), jnp.float32) for _ in range(2))
    def neutral_film(tree):
        out = {}
        for name, value in tree.items():
            if name == "film":
                c = value["w"].shape[1] // 2
                value = {"w": jnp.zeros_like(value["w"]), "b": jnp.concatenate([jnp.ones(c), jnp.zeros(c)])}
            elif isinstance(value, dict):
                value = neutral_film(value)
            out[name] = value
        return out

    original, params = params, neutral_film(params)
    a = unet(params, TINY, sample, jnp.array([5]), cond_a)
    b = unet(params, TINY, sample, jnp.array([50]), cond_b)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)  # condition no longer matters
    c = unet(original, TINY, sample, jnp.array([5]), cond_a)
    assert not np.allclose(np.asarray(c), np.asarray(a))


def test_scalar_timestep_broadcasts_and_bf16():
    params = init_unet1d(jax.random.key(1), TINY)
    sample = jnp.ones((2, 8, 3), jnp.float32)
    cond = jnp.ones((2, 6), jnp.float32)
    np.testing.assert_allclose(np.asarray(unet(params, TINY, sample, jnp.array(7), cond)),
                               np.asarray(unet(params, TINY, sample, jnp.array([7, 7]), cond)), atol=1e-6)
    out = unet(params, TINY, sample.astype(jnp.bfloat16), jnp.array([7, 7]), cond.astype(jnp.bfloat16))
    assert out.dtype == jnp.bfloat16 and np.all(np.isfinite(np.asarray(out, np.float32)))


@pytest.mark.parametrize("global_cond_dim,millions", [(1024, 22.72), (512, 19.58)])
def test_paper_size_parameter_count_and_shape(global_cond_dim, millions):
    cfg = UNet1DConfig(global_cond_dim=global_cond_dim)
    shapes = jax.eval_shape(lambda k: init_unet1d(k, cfg), jax.random.key(0))
    assert round(sum(math.prod(x.shape) for x in jax.tree.leaves(shapes)) / 1e6, 2) == millions
    out = jax.eval_shape(lambda p, s, t, c: unet1d(p, cfg, s, t, c), shapes, jax.ShapeDtypeStruct((4, 20, 10), jnp.float32),
                         jax.ShapeDtypeStruct((4,), jnp.int32), jax.ShapeDtypeStruct((4, global_cond_dim), jnp.float32))
    assert out.shape == (4, 20, 10)


def test_bad_inputs():
    params = init_unet1d(jax.random.key(2), TINY)
    with pytest.raises(ValueError, match="multiple of 2"):
        unet1d(params, TINY, jnp.ones((1, 7, 3)), jnp.array([1]), jnp.ones((1, 6)))
    with pytest.raises(ValueError, match="global_cond"):
        unet1d(params, TINY, jnp.ones((1, 8, 3)), jnp.array([1]), jnp.ones((1, 5)))
    with pytest.raises(ValueError, match="NaN"):
        unet1d(params, TINY, jnp.full((1, 8, 3), jnp.nan), jnp.array([1]), jnp.ones((1, 6)))
    with pytest.raises(ValueError, match="kernel_size"):
        UNet1DConfig(kernel_size=4)
