"""Channels-last 1-D / 2-D convolutions and the 1-D transposed convolution, PyTorch semantics.

Weights are stored kernel-first: conv1d (k, c_in, c_out), conv2d (kh, kw, c_in, c_out) (HWIO),
conv_transpose1d (k, c_in, c_out). Params are float32; the convolution runs in the input's dtype.
PyTorch default init everywhere unless ``w_init`` says otherwise: U(+-1/sqrt(fan_in)) for weight
and bias, with fan_in = c_in * kernel volume (c_out * k for the transposed conv, as PyTorch
computes it from its (c_in, c_out, k) weight).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp
from jax import lax

from foarjax.nn import init_random
from foarjax.nn.dense import uniform_init

CONV_INITS = ("torch", "he_fan_out")


def _init_conv(key, kernel_shape: tuple[int, ...], c_in: int, c_out: int, fan_in: int, *,
               bias: bool, w_init: str, where: str) -> dict:
    if c_in <= 0 or c_out <= 0 or any(k <= 0 for k in kernel_shape):
        raise ValueError(f"{where}: sizes must be positive, got c_in={c_in}, c_out={c_out}, kernel={kernel_shape}")
    if w_init not in CONV_INITS:
        raise ValueError(f"{where}: unknown w_init {w_init!r}; known: {CONV_INITS}")
    key_w, key_b = jax.random.split(key)
    shape = (*kernel_shape, c_in, c_out)
    bound = 1.0 / math.sqrt(fan_in)
    if w_init == "torch":
        w = uniform_init(key_w, shape, bound)
    else:
        # kaiming_normal_(mode="fan_out", nonlinearity="relu"), torchvision's ResNet init.
        fan_out = c_out * math.prod(kernel_shape)
        w = init_random.normal(key_w, shape) * math.sqrt(2.0 / fan_out)
    params = {"w": w}
    if bias:
        params["b"] = uniform_init(key_b, (c_out,), bound)
    return params


def init_conv1d(key, c_in: int, c_out: int, kernel: int, *, bias: bool = True, w_init: str = "torch") -> dict:
    """-> {"w": (kernel, c_in, c_out), "b": (c_out,)} float32."""
    return _init_conv(key, (kernel,), c_in, c_out, c_in * kernel, bias=bias, w_init=w_init, where="init_conv1d")


def init_conv2d(key, c_in: int, c_out: int, kernel: int | tuple[int, int], *, bias: bool = True,
                w_init: str = "torch") -> dict:
    """-> {"w": (kh, kw, c_in, c_out), "b": (c_out,)} float32. ``w_init="he_fan_out"`` = torchvision."""
    kh, kw = (kernel, kernel) if isinstance(kernel, int) else kernel
    return _init_conv(key, (kh, kw), c_in, c_out, c_in * kh * kw, bias=bias, w_init=w_init, where="init_conv2d")


def init_conv_transpose1d(key, c_in: int, c_out: int, kernel: int, *, bias: bool = True) -> dict:
    """-> {"w": (kernel, c_in, c_out), "b": (c_out,)} float32; PyTorch's fan_in here is c_out * kernel."""
    return _init_conv(key, (kernel,), c_in, c_out, c_out * kernel, bias=bias, w_init="torch",
                      where="init_conv_transpose1d")


def _check_input(where: str, x: jax.Array, w: jax.Array, spatial_dims: int) -> None:
    if x.ndim != spatial_dims + 2:
        raise ValueError(f"{where}: expected input of rank {spatial_dims + 2} (batch, spatial..., channels), "
                         f"got shape {x.shape}")
    if x.shape[-1] != w.shape[-2]:
        raise ValueError(f"{where}: input has {x.shape[-1]} channels, weight expects {w.shape[-2]}")


def _as_pairs(value: int | Sequence[int], n: int, where: str) -> tuple[int, ...]:
    values = (value,) * n if isinstance(value, int) else tuple(value)
    if len(values) != n or any(v < 0 for v in values):
        raise ValueError(f"{where}: expected {n} non-negative integer(s), got {value!r}")
    return values


def _add_bias(params: dict, y: jax.Array) -> jax.Array:
    return y + params["b"].astype(y.dtype) if "b" in params else y


def conv1d(params: dict, x: jax.Array, *, stride: int = 1, padding: int = 0, dilation: int = 1) -> jax.Array:
    """x: (B, L, c_in) -> (B, L_out, c_out), L_out = (L + 2p - dilation*(k-1) - 1) // stride + 1."""
    w = params["w"]
    _check_input("conv1d", x, w, 1)
    (p,) = _as_pairs(padding, 1, "conv1d padding")
    y = lax.conv_general_dilated(x, w.astype(x.dtype), window_strides=(stride,), padding=[(p, p)],
                                 rhs_dilation=(dilation,), dimension_numbers=("NWC", "WIO", "NWC"))
    return _add_bias(params, y)


def conv2d(params: dict, x: jax.Array, *, stride: int | tuple[int, int] = 1,
           padding: int | tuple[int, int] = 0) -> jax.Array:
    """x: (B, H, W, c_in) -> (B, H_out, W_out, c_out); symmetric zero padding per spatial axis."""
    w = params["w"]
    _check_input("conv2d", x, w, 2)
    strides = _as_pairs(stride, 2, "conv2d stride")
    pads = _as_pairs(padding, 2, "conv2d padding")
    y = lax.conv_general_dilated(x, w.astype(x.dtype), window_strides=strides, padding=[(p, p) for p in pads],
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return _add_bias(params, y)


def conv_transpose1d(params: dict, x: jax.Array, *, stride: int = 1, padding: int = 0,
                     output_padding: int = 0) -> jax.Array:
    """PyTorch ConvTranspose1d: x (B, L, c_in) -> (B, (L-1)*stride - 2*padding + k + output_padding, c_out).

    y[n] = sum_{i, j : n = i*stride - padding + j} x[i] @ w[j]. Computed as a correlation of the
    stride-dilated input with the flipped kernel, padded by k-1-padding on each side.
    """
    w = params["w"]
    _check_input("conv_transpose1d", x, w, 1)
    k = w.shape[0]
    if padding > k - 1 or output_padding >= max(stride, 1):
        raise ValueError(f"conv_transpose1d: need padding <= k-1 and output_padding < stride, got "
                         f"k={k}, padding={padding}, output_padding={output_padding}, stride={stride}")
    edge = k - 1 - padding
    y = lax.conv_general_dilated(x, jnp.flip(w, axis=0).astype(x.dtype), window_strides=(1,),
                                 padding=[(edge, edge + output_padding)], lhs_dilation=(stride,),
                                 dimension_numbers=("NWC", "WIO", "NWC"))
    return _add_bias(params, y)
