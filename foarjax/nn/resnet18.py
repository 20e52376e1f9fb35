"""torchvision ResNet18 without its fc layer: images (B, H, W, 3) -> globally pooled features (B, 512).

Norm layers are GroupNorm (Diffusion Policy's from-scratch choice, groups = channels // 16) or
BatchNorm (torchvision; needed to load ImageNet weights). Params:
{"conv1", "norm1", "layer1".."layer4": {"block0", "block1": {"conv1", "norm1", "conv2", "norm2",
["downsample": {"conv", "norm"}]}}}; state mirrors the norm entries ({} with GroupNorm).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import jax
import jax.numpy as jnp
from jax import lax

from foarjax.common.checks import check_array
from foarjax.nn.activations import relu
from foarjax.nn.conv import conv2d, init_conv2d
from foarjax.nn.norm import batch_norm, group_norm, init_batch_norm, init_group_norm

STAGE_CHANNELS = (64, 128, 256, 512)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class ResNet18Config:
    """norm: "group" or "batch"; group_norm_groups None = channels // 16 per layer (Diffusion Policy).

    ``imagenet_normalize`` applies (x - mean) / std to [0, 1] RGB inputs inside the network, as the
    authors' preprocessing does before torchvision's ResNet.
    """

    norm: Literal["group", "batch"] = "group"
    group_norm_groups: Optional[int] = None
    widths: tuple[int, int, int, int] = STAGE_CHANNELS  # stage widths; the stem has widths[0] channels
    in_channels: int = 3
    bn_momentum: float = 0.1
    imagenet_normalize: bool = True

    def __post_init__(self):
        if self.norm not in ("group", "batch"):
            raise ValueError(f"ResNet18Config: norm must be 'group' or 'batch', got {self.norm!r}")
        if len(self.widths) != 4 or min(self.widths) < 1:
            raise ValueError(f"ResNet18Config: widths must be 4 positive stage widths, got {self.widths}")
        if self.norm == "group" and self.group_norm_groups is None and any(c % 16 for c in self.widths):
            raise ValueError(f"ResNet18Config: with GroupNorm of width // 16 groups every stage width must be a "
                             f"multiple of 16, got {self.widths}")
        if self.group_norm_groups is not None and any(c % self.group_norm_groups for c in self.widths):
            raise ValueError(f"ResNet18Config: group_norm_groups={self.group_norm_groups} must divide "
                             f"every stage width {self.widths}")
        if self.in_channels <= 0:
            raise ValueError(f"ResNet18Config: in_channels must be positive, got {self.in_channels}")
        if self.imagenet_normalize and self.in_channels != 3:
            raise ValueError("ResNet18Config: imagenet_normalize needs in_channels=3")

    @property
    def feature_dim(self) -> int:
        """Width of the pooled feature (512 for torchvision's ResNet18)."""
        return self.widths[-1]


def _groups(cfg: ResNet18Config, channels: int) -> int:
    return cfg.group_norm_groups or channels // 16


def _init_norm(cfg: ResNet18Config, channels: int) -> tuple[dict, dict | None]:
    if cfg.norm == "batch":
        return init_batch_norm(channels)
    return init_group_norm(channels), None


def _init_block(key, cfg: ResNet18Config, c_in: int, c_out: int, stride: int) -> tuple[dict, dict]:
    keys = jax.random.split(key, 3)
    params, state = {}, {}
    params["conv1"] = init_conv2d(keys[0], c_in, c_out, 3, bias=False, w_init="he_fan_out")
    params["norm1"], state["norm1"] = _init_norm(cfg, c_out)
    params["conv2"] = init_conv2d(keys[1], c_out, c_out, 3, bias=False, w_init="he_fan_out")
    params["norm2"], state["norm2"] = _init_norm(cfg, c_out)
    if stride != 1 or c_in != c_out:
        norm_params, norm_state = _init_norm(cfg, c_out)
        params["downsample"] = {"conv": init_conv2d(keys[2], c_in, c_out, 1, bias=False, w_init="he_fan_out"),
                                "norm": norm_params}
        state["downsample"] = {"norm": norm_state}
    return params, state


def _drop_empty(tree: dict) -> dict:
    """Remove GroupNorm's None state entries and the dicts they leave empty."""
    out = {}
    for name, value in tree.items():
        if isinstance(value, dict):
            value = _drop_empty(value)
            if value:
                out[name] = value
        elif value is not None:
            out[name] = value
    return out


def init_resnet18(key, cfg: ResNet18Config) -> tuple[dict, dict]:
    """-> (params, state); torchvision init (conv kaiming-normal fan_out, norm scale 1 / bias 0)."""
    keys = jax.random.split(key, 1 + 2 * len(cfg.widths))
    params, state = {}, {}
    params["conv1"] = init_conv2d(keys[0], cfg.in_channels, cfg.widths[0], 7, bias=False, w_init="he_fan_out")
    params["norm1"], state["norm1"] = _init_norm(cfg, cfg.widths[0])
    c_in = cfg.widths[0]
    for stage, c_out in enumerate(cfg.widths):
        layer_params, layer_state = {}, {}
        for block in range(2):
            stride = 2 if stage > 0 and block == 0 else 1
            layer_params[f"block{block}"], layer_state[f"block{block}"] = _init_block(
                keys[1 + 2 * stage + block], cfg, c_in, c_out, stride)
            c_in = c_out
        params[f"layer{stage + 1}"], state[f"layer{stage + 1}"] = layer_params, layer_state
    return params, _drop_empty(state)


def _norm(cfg: ResNet18Config, params: dict, state: dict, name: str, x: jax.Array, train: bool,
          new_state: dict) -> jax.Array:
    if cfg.norm == "group":
        return group_norm(params[name], x, _groups(cfg, x.shape[-1]))
    y, new_state[name] = batch_norm(params[name], state[name], x, train=train, momentum=cfg.bn_momentum)
    return y


def _block(cfg: ResNet18Config, params: dict, state: dict, x: jax.Array, stride: int, train: bool):
    new_state: dict = {}
    y = relu(_norm(cfg, params, state, "norm1", conv2d(params["conv1"], x, stride=stride, padding=1), train,
                   new_state))
    y = _norm(cfg, params, state, "norm2", conv2d(params["conv2"], y, padding=1), train, new_state)
    shortcut = x
    if "downsample" in params:
        down_state: dict = {}
        shortcut = _norm(cfg, params["downsample"], state.get("downsample", {}), "norm",
                         conv2d(params["downsample"]["conv"], x, stride=stride), train, down_state)
        if down_state:
            new_state["downsample"] = down_state
    return relu(y + shortcut), new_state


def _max_pool_3x3_s2(x: jax.Array) -> jax.Array:
    """MaxPool2d(3, stride 2, padding 1); the padding is -inf so it never wins.

    The init value is a Python scalar: an array init value makes reverse-mode autodiff fail under jit
    with sharded inputs ("Linearization failed to produce known values").
    """
    return lax.reduce_window(x, -float("inf"), lax.max, (1, 3, 3, 1), (1, 2, 2, 1),
                             ((0, 0), (1, 1), (1, 1), (0, 0)))


def resnet18(params: dict, state: dict, cfg: ResNet18Config, images: jax.Array, *,
             train: bool) -> tuple[jax.Array, dict]:
    """images (B, H, W, in_channels) float (RGB in [0, 1] when imagenet_normalize) -> (features (B,
    cfg.feature_dim), state).

    With BatchNorm, ``train`` selects batch statistics and returns the updated running stats;
    with GroupNorm the state is {} and ``train`` has no effect. Runs in the images' dtype.
    """
    check_array("resnet18 images", images, (None, None, None, cfg.in_channels))
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"resnet18 images: expected a float dtype (RGB in [0, 1]), got {images.dtype}")
    x = images
    if cfg.imagenet_normalize:
        x = (x - jnp.asarray(IMAGENET_MEAN, x.dtype)) / jnp.asarray(IMAGENET_STD, x.dtype)
    new_state: dict = {}
    x = relu(_norm(cfg, params, state, "norm1", conv2d(params["conv1"], x, stride=2, padding=3), train, new_state))
    x = _max_pool_3x3_s2(x)
    for stage in range(len(cfg.widths)):
        name = f"layer{stage + 1}"
        layer_state: dict = {}
        for block in range(2):
            stride = 2 if stage > 0 and block == 0 else 1
            block_name = f"block{block}"
            x, block_state = _block(cfg, params[name][block_name], state.get(name, {}).get(block_name, {}), x,
                                    stride, train)
            if block_state:
                layer_state[block_name] = block_state
        if layer_state:
            new_state[name] = layer_state
    return jnp.mean(x, axis=(1, 2)), new_state
