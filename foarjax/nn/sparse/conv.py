"""Sparse convolution and sum-pooling over kernel maps (gather + one matmul, output-site-major).

For every output site the K neighbour rows are gathered into ``(M_out, K * C_in)`` and multiplied
by the ``(K * C_in, C_out)`` weight: no scatter in the forward pass, and one large matmul instead of
K small ones. Missing neighbours (map value ``M_in``) read a zero row. Outputs on padding rows are 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from foarjax.nn import init_random


def init_sparse_conv(key: jax.Array, c_in: int, c_out: int, kernel_volume: int, *, bias: bool = False) -> dict:
    """MinkowskiEngine init: weight and bias uniform(+-1/sqrt(c_in * kernel_volume)).

    Returns {"w": (kernel_volume, c_in, c_out)} (+ {"b": (c_out,)} with ``bias``), float32.
    """
    bound = 1.0 / (c_in * kernel_volume) ** 0.5
    w_key, b_key = jax.random.split(key)
    params = {"w": init_random.uniform(w_key, (kernel_volume, c_in, c_out), -bound, bound)}
    if bias:
        params["b"] = init_random.uniform(b_key, (c_out,), -bound, bound)
    return params


def gather_neighbours(feats: jax.Array, kernel_map: jax.Array) -> jax.Array:
    """feats (B, M_in, C), kernel_map (B, M_out, K) int32 -> (B, M_out, K, C); row M_in reads zeros."""
    padded = jnp.concatenate([feats, jnp.zeros_like(feats[:, :1])], axis=1)
    return jax.vmap(lambda f, idx: f[idx])(padded, kernel_map)


def sparse_conv(params: dict, feats: jax.Array, kernel_map: jax.Array, output_valid: jax.Array) -> jax.Array:
    """Sparse convolution: feats (B, M_in, C_in) -> (B, M_out, C_out), 0 on invalid output rows.

    Submanifold, strided and 1x1 exact-site convolutions differ only in their kernel map.
    """
    weight = params["w"]
    kernel_volume, c_in, c_out = weight.shape
    if kernel_map.shape[-1] != kernel_volume:
        raise ValueError(f"kernel map has {kernel_map.shape[-1]} offsets, weight has {kernel_volume}")
    if feats.shape[-1] != c_in:
        raise ValueError(f"feats have {feats.shape[-1]} channels, weight expects {c_in}")
    gathered = gather_neighbours(feats, kernel_map)
    batch, num_out = kernel_map.shape[:2]
    out = gathered.reshape(batch, num_out, kernel_volume * c_in) @ weight.reshape(kernel_volume * c_in, c_out)
    if "b" in params:
        out = out + params["b"]
    return jnp.where(output_valid[..., None], out, 0.0)


def sum_pool(feats: jax.Array, kernel_map: jax.Array, output_valid: jax.Array) -> jax.Array:
    """Sum of the K mapped input rows per output site: (B, M_in, C) -> (B, M_out, C)."""
    out = jnp.sum(gather_neighbours(feats, kernel_map), axis=2)
    return jnp.where(output_valid[..., None], out, 0.0)


def linear_sites(params: dict, feats: jax.Array, valid: jax.Array) -> jax.Array:
    """1x1 stride-1 conv (a per-site linear map with the (1, C_in, C_out) weight): (B, M, C_in) -> (B, M, C_out)."""
    out = feats @ params["w"][0]
    if "b" in params:
        out = out + params["b"]
    return jnp.where(valid[..., None], out, 0.0)
