"""Diffusion Policy's ConditionalUnet1D (FiLM scale + bias), channels-last.

sample (B, T, input_dim), diffusion step (B,), global condition (B, global_cond_dim) -> (B, T, input_dim).
Params: {"step_encoder": {"linear1", "linear2"}, "down": {"level0".."": {"res0", "res1", ["downsample"]}},
"mid": {"res0", "res1"}, "up": {"level0"..: {"res0", "res1", ["upsample"]}}, "final": {"block", "conv"}},
each residual block {"block0", "block1": {"conv", "norm"}, "film": dense, ["residual": conv1d 1x1]}.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from foarjax.common.checks import check_array
from foarjax.nn.activations import mish
from foarjax.nn.conv import conv1d, conv_transpose1d, init_conv1d, init_conv_transpose1d
from foarjax.nn.dense import dense, init_dense
from foarjax.nn.norm import group_norm, init_group_norm
from foarjax.nn.posenc import timestep_embedding


@dataclasses.dataclass(frozen=True)
class UNet1DConfig:
    """Sizes; the defaults are FoAR's head (22.72 M parameters with global_cond_dim=1024)."""

    input_dim: int = 10
    global_cond_dim: int = 1024
    step_embed_dim: int = 256
    down_dims: tuple[int, ...] = (256, 512)
    kernel_size: int = 5
    n_groups: int = 8

    def __post_init__(self):
        if self.input_dim <= 0 or self.global_cond_dim < 0 or self.step_embed_dim < 4 or self.step_embed_dim % 2:
            raise ValueError("UNet1DConfig: need input_dim > 0, global_cond_dim >= 0 and an even step_embed_dim >= 4")
        if not self.down_dims or any(d <= 0 or d % self.n_groups for d in self.down_dims):
            raise ValueError(f"UNet1DConfig: down_dims {self.down_dims} must be non-empty and divisible by "
                             f"n_groups={self.n_groups}")
        if self.kernel_size <= 0 or self.kernel_size % 2 == 0:
            raise ValueError(f"UNet1DConfig: kernel_size must be odd (same-length padding k//2), got {self.kernel_size}")

    @property
    def cond_dim(self) -> int:
        """Width of the FiLM input: [step embedding ; global condition]."""
        return self.step_embed_dim + self.global_cond_dim

    @property
    def length_multiple(self) -> int:
        """T must be divisible by this (one halving per down level but the last)."""
        return 2 ** (len(self.down_dims) - 1)


def _init_conv_block(key, c_in: int, c_out: int, kernel: int) -> dict:
    return {"conv": init_conv1d(key, c_in, c_out, kernel), "norm": init_group_norm(c_out)}


def _conv_block(params: dict, x: jax.Array, cfg: UNet1DConfig) -> jax.Array:
    """Conv1d (padding k//2) -> GroupNorm(n_groups) -> Mish."""
    k = params["conv"]["w"].shape[0]
    return mish(group_norm(params["norm"], conv1d(params["conv"], x, padding=k // 2), cfg.n_groups))


def _init_res_block(key, cfg: UNet1DConfig, c_in: int, c_out: int) -> dict:
    keys = jax.random.split(key, 4)
    params = {"block0": _init_conv_block(keys[0], c_in, c_out, cfg.kernel_size),
              "film": init_dense(keys[1], cfg.cond_dim, 2 * c_out),
              "block1": _init_conv_block(keys[2], c_out, c_out, cfg.kernel_size)}
    if c_in != c_out:
        params["residual"] = init_conv1d(keys[3], c_in, c_out, 1)
    return params


def _res_block(params: dict, x: jax.Array, film: jax.Array, cfg: UNet1DConfig) -> jax.Array:
    """ConditionalResidualBlock1D: x (B, T, c_in), the block's FiLM output film (B, 2 c_out) -> (B, T, c_out)."""
    out = _conv_block(params["block0"], x, cfg)
    c_out = out.shape[-1]
    scale, bias = film[:, None, :c_out], film[:, None, c_out:]
    out = _conv_block(params["block1"], scale * out + bias, cfg)
    shortcut = conv1d(params["residual"], x) if "residual" in params else x
    return out + shortcut


def init_unet1d(key, cfg: UNet1DConfig) -> dict:
    """PyTorch default init throughout, as Diffusion Policy leaves it."""
    keys = iter(jax.random.split(key, 6 * len(cfg.down_dims) + 8))
    dims = (cfg.input_dim, *cfg.down_dims)
    levels = list(zip(dims[:-1], dims[1:]))
    step_dim = cfg.step_embed_dim
    params = {"step_encoder": {"linear1": init_dense(next(keys), step_dim, 4 * step_dim),
                               "linear2": init_dense(next(keys), 4 * step_dim, step_dim)}}
    down = {}
    for i, (c_in, c_out) in enumerate(levels):
        level = {"res0": _init_res_block(next(keys), cfg, c_in, c_out),
                 "res1": _init_res_block(next(keys), cfg, c_out, c_out)}
        if i < len(levels) - 1:
            level["downsample"] = init_conv1d(next(keys), c_out, c_out, 3)
        down[f"level{i}"] = level
    params["down"] = down
    mid_dim = cfg.down_dims[-1]
    params["mid"] = {"res0": _init_res_block(next(keys), cfg, mid_dim, mid_dim),
                     "res1": _init_res_block(next(keys), cfg, mid_dim, mid_dim)}
    up = {}
    # Diffusion Policy builds len(levels)-1 up levels, each upsampling; the finest skip goes unused.
    for i, (c_in, c_out) in enumerate(reversed(levels[1:])):
        up[f"level{i}"] = {"res0": _init_res_block(next(keys), cfg, 2 * c_out, c_in),
                           "res1": _init_res_block(next(keys), cfg, c_in, c_in),
                           "upsample": init_conv_transpose1d(next(keys), c_in, c_in, 4)}
    params["up"] = up
    start_dim = cfg.down_dims[0]
    params["final"] = {"block": _init_conv_block(next(keys), start_dim, start_dim, cfg.kernel_size),
                       "conv": init_conv1d(next(keys), start_dim, cfg.input_dim, 1)}
    return params


def res_block_names(cfg: UNet1DConfig) -> tuple[str, ...]:
    """Every residual block as "part/level/res" (e.g. "down/level0/res1", "mid/res0"), in forward order."""
    down = [f"down/level{i}/res{j}" for i in range(len(cfg.down_dims)) for j in (0, 1)]
    up = [f"up/level{i}/res{j}" for i in range(len(cfg.down_dims) - 1) for j in (0, 1)]
    return (*down, "mid/res0", "mid/res1", *up)


def _block(params: dict, name: str) -> dict:
    for part in name.split("/"):
        params = params[part]
    return params


def _step_features(params: dict, cfg: UNet1DConfig, timestep: jax.Array, dtype) -> jax.Array:
    """Diffusion-step encoder: timestep (N,) -> (N, step_embed_dim) in ``dtype``."""
    step = timestep_embedding(timestep, cfg.step_embed_dim).astype(dtype)
    return dense(params["step_encoder"]["linear2"], mish(dense(params["step_encoder"]["linear1"], step)))


def _check_inputs(cfg: UNet1DConfig, sample: jax.Array, global_cond: jax.Array | None) -> tuple[int, int]:
    check_array("unet1d sample", sample, (None, None, cfg.input_dim))
    batch, horizon = sample.shape[:2]
    if global_cond is not None:
        check_array("unet1d global_cond", global_cond, (batch, cfg.global_cond_dim))
    if not jnp.issubdtype(sample.dtype, jnp.floating):
        raise ValueError(f"unet1d sample: expected a float dtype, got {sample.dtype}")
    if horizon == 0 or horizon % cfg.length_multiple:
        raise ValueError(f"unet1d: horizon T={horizon} must be a positive multiple of {cfg.length_multiple} "
                         f"for down_dims={cfg.down_dims}")
    return batch, horizon


def unet1d(params: dict, cfg: UNet1DConfig, sample: jax.Array, timestep: jax.Array,
           global_cond: jax.Array) -> jax.Array:
    """sample (B, T, input_dim), timestep (B,) or scalar int/float, global_cond (B, global_cond_dim)
    -> predicted noise (B, T, input_dim) in sample's dtype. T must be divisible by cfg.length_multiple."""
    batch, _ = _check_inputs(cfg, sample, global_cond)
    timestep = jnp.broadcast_to(jnp.asarray(timestep), (batch,))
    step = _step_features(params, cfg, timestep, sample.dtype)
    cond = mish(jnp.concatenate([step, global_cond.astype(sample.dtype)], axis=-1))
    film = {name: dense(_block(params, name)["film"], cond) for name in res_block_names(cfg)}
    return unet1d_apply(params, cfg, sample, film)


def unet1d_film_parts(params: dict, cfg: UNet1DConfig, timesteps: jax.Array, global_cond: jax.Array
                      ) -> tuple[dict, dict]:
    """The FiLM input is [step features ; global condition] and Mish acts per element, so each block's FiLM
    output splits exactly into a step part and a condition part (their sum is ``unet1d``'s FiLM up to
    float rounding). For a sampler that runs a fixed list of timesteps (N,) with one condition (B, G):
    -> (step parts {block: (N, 2 c)} with the FiLM bias, condition parts {block: (B, 2 c)}), dtype of
    ``global_cond``. Computing them once takes the FiLM layers (about 40 % of the head's weights) and the
    step encoder out of every denoising step; ``unet1d_apply`` takes ``step[i][None] + condition``."""
    check_array("unet1d global_cond", global_cond, (None, cfg.global_cond_dim))
    dtype = global_cond.dtype
    step = mish(_step_features(params, cfg, jnp.asarray(timesteps).reshape(-1), dtype))
    cond = mish(global_cond)
    step_parts, cond_parts = {}, {}
    for name in res_block_names(cfg):
        film = _block(params, name)["film"]
        w = film["w"].astype(dtype)
        step_parts[name] = step @ w[:cfg.step_embed_dim] + film["b"].astype(dtype)
        cond_parts[name] = cond @ w[cfg.step_embed_dim:]
    return step_parts, cond_parts


def unet1d_apply(params: dict, cfg: UNet1DConfig, sample: jax.Array, film: dict) -> jax.Array:
    """The convolutional path: sample (B, T, input_dim) and each residual block's FiLM output
    {block: (B, 2 c) or (1, 2 c)} (see ``res_block_names``) -> predicted noise (B, T, input_dim)."""
    _check_inputs(cfg, sample, None)
    x = sample
    skips = []
    for i in range(len(cfg.down_dims)):
        level = params["down"][f"level{i}"]
        x = _res_block(level["res0"], x, film[f"down/level{i}/res0"], cfg)
        x = _res_block(level["res1"], x, film[f"down/level{i}/res1"], cfg)
        skips.append(x)
        if "downsample" in level:
            x = conv1d(level["downsample"], x, stride=2, padding=1)
    x = _res_block(params["mid"]["res0"], x, film["mid/res0"], cfg)
    x = _res_block(params["mid"]["res1"], x, film["mid/res1"], cfg)
    for i in range(len(cfg.down_dims) - 1):
        level = params["up"][f"level{i}"]
        x = jnp.concatenate([x, skips.pop()], axis=-1)
        x = _res_block(level["res0"], x, film[f"up/level{i}/res0"], cfg)
        x = _res_block(level["res1"], x, film[f"up/level{i}/res1"], cfg)
        x = conv_transpose1d(level["upsample"], x, stride=2, padding=1)
    x = _conv_block(params["final"]["block"], x, cfg)
    return conv1d(params["final"]["conv"], x)
