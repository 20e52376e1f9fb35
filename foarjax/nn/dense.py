"""Fully connected layer: ``y = x @ w + b`` over the last axis.

Params are float32; the matmul runs in the input's dtype (so a bf16 policy computes in bf16).
"""

from __future__ import annotations

import math

import jax

from foarjax.nn import init_random

WEIGHT_INITS = ("torch", "xavier", "normal")


def uniform_init(key, shape, bound: float) -> jax.Array:
    """U(-bound, bound) float32 samples of ``shape``."""
    return init_random.uniform(key, shape, -bound, bound)


def init_dense(key, d_in: int, d_out: int, *, bias: bool = True, w_init: str = "torch") -> dict:
    """-> {"w": (d_in, d_out), "b": (d_out,)} float32 (no "b" when ``bias=False``).

    ``w_init``: "torch" = PyTorch's nn.Linear default (kaiming-uniform a=sqrt(5), i.e.
    U(+-1/sqrt(d_in))); "xavier" = xavier-uniform U(+-sqrt(6/(d_in+d_out))); "normal" = N(0, 1/d_in).
    The bias is always PyTorch's default U(+-1/sqrt(d_in)), which is what a module keeps when only
    its weight is re-initialised (as DETR's transformer does).
    """
    if d_in <= 0 or d_out <= 0:
        raise ValueError(f"init_dense: sizes must be positive, got d_in={d_in}, d_out={d_out}")
    if w_init not in WEIGHT_INITS:
        raise ValueError(f"init_dense: unknown w_init {w_init!r}; known: {WEIGHT_INITS}")
    key_w, key_b = jax.random.split(key)
    torch_bound = 1.0 / math.sqrt(d_in)
    if w_init == "torch":
        w = uniform_init(key_w, (d_in, d_out), torch_bound)
    elif w_init == "xavier":
        w = uniform_init(key_w, (d_in, d_out), math.sqrt(6.0 / (d_in + d_out)))
    else:
        w = init_random.normal(key_w, (d_in, d_out)) / math.sqrt(d_in)
    params = {"w": w}
    if bias:
        params["b"] = uniform_init(key_b, (d_out,), torch_bound)
    return params


def dense(params: dict, x: jax.Array) -> jax.Array:
    """x: (..., d_in) -> (..., d_out), in x's dtype."""
    w = params["w"]
    if x.shape[-1:] != w.shape[:1]:
        raise ValueError(f"dense: input last axis {x.shape[-1:]} does not match weight d_in {w.shape[0]}")
    y = x @ w.astype(x.dtype)
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y
