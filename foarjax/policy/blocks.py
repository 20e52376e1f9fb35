"""Observation encoders shared by FoAR and its baselines: point branch, force branch, contact predictor.

Inputs follow docs/reference/dataset.md: clouds (B, N, 3) camera frame in metres with colours in [0, 1] and a
validity mask, F/T (B, T_o, 6) normalized in the camera frame (oldest first), images (B, H, W, 3) in
[0, 1]. All functions are pure and jittable; ``cfg`` is a static ``PolicyConfig``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from foarjax.nn.activations import relu
from foarjax.nn.dense import dense, init_dense
from foarjax.nn.norm import init_layer_norm, layer_norm
from foarjax.nn.posenc import sinusoidal_positions, sparse_positional_encoding
from foarjax.nn.resnet18 import IMAGENET_MEAN, IMAGENET_STD, init_resnet18, resnet18
from foarjax.nn.sparse import init_sparse_encoder, sparse_encoder
from foarjax.nn.transformer import transformer_readout
from foarjax.policy.config import PolicyConfig


def init_mlp(key, d_in: int, widths: tuple[int, ...], *, layer_norm_each: bool) -> dict:
    """{"linear0".., ["norm0"..]}: Linear layers d_in -> widths[0] -> ... (LayerNorm after each if asked)."""
    keys = jax.random.split(key, len(widths))
    params, d = {}, d_in
    for i, (k, w) in enumerate(zip(keys, widths)):
        params[f"linear{i}"] = init_dense(k, d, w)
        if layer_norm_each:
            params[f"norm{i}"] = init_layer_norm(w)
        d = w
    return params


def mlp(params: dict, x: jax.Array, *, relu_last: bool) -> jax.Array:
    """Linear [-> LayerNorm] -> ReLU per layer; the last ReLU only if ``relu_last``. x (..., d_in)."""
    num = sum(1 for k in params if k.startswith("linear"))
    for i in range(num):
        x = dense(params[f"linear{i}"], x)
        if f"norm{i}" in params:
            x = layer_norm(params[f"norm{i}"], x)
        if i < num - 1 or relu_last:
            x = relu(x)
    return x


def subsample_ft(cfg: PolicyConfig, ft: jax.Array) -> jax.Array:
    """(B, T_o, 6) at 100 Hz -> (B, cfg.ft_tokens, 6) at cfg.ft_rate_hz, always keeping the newest sample."""
    return ft[:, (cfg.ft_history - 1) % cfg.ft_stride::cfg.ft_stride]


def point_features(cloud_xyz: jax.Array, cloud_rgb: jax.Array) -> jax.Array:
    """(B, N, 6) = [xyz (m, camera frame), ImageNet-normalized rgb], the sparse encoder's voxel features."""
    rgb = (cloud_rgb - jnp.asarray(IMAGENET_MEAN, cloud_rgb.dtype)) / jnp.asarray(IMAGENET_STD, cloud_rgb.dtype)
    return jnp.concatenate([cloud_xyz, rgb], axis=-1)


def init_point_encoder(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    return init_sparse_encoder(key, cfg.point_encoder)


def point_tokens(params: dict, state: dict, cfg: PolicyConfig, obs: dict, *, train: bool):
    """-> (tokens (B, L, D), pos (B, L, D) sparse 3-D sinusoidal PE, valid (B, L) bool, new_state).

    Voxelization always uses float32 coordinates; the features (and so the convolutions) use the
    compute dtype. BatchNorm statistics are float32 inside the encoder.
    """
    dtype = jnp.dtype(cfg.compute_dtype)
    xyz = obs["cloud_xyz"].astype(jnp.float32)
    with jax.named_scope("sparse_encoder"):  # names the block in device profiles
        feats = point_features(xyz, obs["cloud_rgb"].astype(jnp.float32)).astype(dtype)
        tokens, coords, valid, new_state = sparse_encoder(params, state, cfg.point_encoder, xyz, feats,
                                                          obs["cloud_mask"], train=train)
        pos = sparse_positional_encoding(coords, cfg.transformer.d_model)
    return tokens.astype(dtype), pos.astype(dtype), valid, new_state


def init_force_encoder(key, cfg: PolicyConfig) -> dict:
    """Per-sample MLP 6 -> 64 -> 128 -> d_model with LayerNorm + ReLU after each Linear (FoAR)."""
    return init_mlp(key, 6, cfg.force_mlp_widths + (cfg.transformer.d_model,), layer_norm_each=True)


def force_tokens(params: dict, cfg: PolicyConfig, ft: jax.Array):
    """ft (B, T_o, 6) -> (tokens (B, T, D), pos (B, T, D) 1-D sinusoidal, valid (B, T) all True)."""
    x = subsample_ft(cfg, ft)
    tokens = mlp(params, x, relu_last=True)
    batch, length = tokens.shape[:2]
    pos = jnp.broadcast_to(sinusoidal_positions(length, cfg.transformer.d_model).astype(tokens.dtype),
                           tokens.shape)
    return tokens, pos, jnp.ones((batch, length), bool)


def readout(params: dict, cfg: PolicyConfig, tokens, pos, valid, key, train: bool, *,
            name: str = "transformer") -> jax.Array:
    """DETR readout of a token set -> (B, D); ``name`` labels the block in device profiles."""
    with jax.named_scope(name):
        return transformer_readout(params, cfg.transformer, tokens, pos, valid, key=key, train=train)


def init_contact_predictor(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    """ResNet18 on the image, MLP on the flattened F/T, linear head on the concatenation -> one logit."""
    key_img, key_ft, key_head = jax.random.split(key, 3)
    image_params, image_state = init_resnet18(key_img, cfg.image_encoder)
    widths = cfg.predictor_force_widths
    params = {"image_encoder": image_params,
              "force_mlp": init_mlp(key_ft, cfg.ft_tokens * 6, widths, layer_norm_each=False),
              "head": init_dense(key_head, cfg.image_encoder.feature_dim + widths[-1], 1)}
    return params, {"image_encoder": image_state}


def contact_predictor_logit(params: dict, state: dict, cfg: PolicyConfig, image: jax.Array, ft: jax.Array, *,
                            train: bool) -> tuple[jax.Array, dict]:
    """image (B, H, W, 3) in [0, 1], ft (B, T_o, 6) -> (logit of future contact (B,), new_state)."""
    with jax.named_scope("contact_predictor"):
        image_features, image_state = resnet18(params["image_encoder"], state["image_encoder"],
                                               cfg.image_encoder, image, train=train)
        flat_ft = subsample_ft(cfg, ft).reshape(ft.shape[0], -1)
        force_features = mlp(params["force_mlp"], flat_ft, relu_last=False)
        both = jnp.concatenate([image_features, force_features.astype(image_features.dtype)], axis=-1)
        return dense(params["head"], both)[:, 0], {"image_encoder": image_state}


def detect_contact(cfg: PolicyConfig, ft: jax.Array) -> jax.Array:
    """Contact *detection* from the newest F/T sample: 1.0 where |F| or |tau| exceeds its threshold, (B,)."""
    newest = ft[:, -1].astype(jnp.float32)
    force = jnp.linalg.norm(newest[:, :3], axis=-1) * cfg.ft_force_scale
    torque = jnp.linalg.norm(newest[:, 3:], axis=-1) * cfg.ft_torque_scale
    hit = (force > cfg.contact_force_threshold) | (torque > cfg.contact_torque_threshold)
    return hit.astype(jnp.float32)


def init_state_encoder(key, cfg: PolicyConfig, out_width: int | None = None) -> dict:
    """MLP state_dim -> state_encoder_widths -> out_width (default d_model), LayerNorm after each Linear."""
    if cfg.state_dim < 1:
        raise ValueError("policy config obs='state' needs state_dim, the task's state size (Task.state_dim); "
                         "the trainer sets it from the task: dataclasses.replace(cfg, state_dim=task.state_dim)")
    width = cfg.transformer.d_model if out_width is None else out_width
    return init_mlp(key, cfg.state_dim, cfg.state_encoder_widths + (width,), layer_norm_each=True)


def state_feature(params: dict, state: jax.Array) -> jax.Array:
    """(B, state_dim) normalized state -> (B, width): Linear -> LayerNorm -> ReLU per hidden layer, the last
    layer's LayerNorm output without ReLU (a normalized feature like the transformer readout's)."""
    with jax.named_scope("state_encoder"):
        return mlp(params, state, relu_last=False)


def init_state_contact_predictor(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    """The contact predictor of state observations: the image branch's ResNet18 becomes a state MLP (its
    own weights, hidden widths ``state_encoder_widths``); F/T MLP and linear head as with images."""
    key_state, key_ft, key_head = jax.random.split(key, 3)
    widths = cfg.predictor_force_widths
    width = cfg.state_encoder_widths[-1]
    params = {"state_encoder": init_state_encoder(key_state, cfg, width),
              "force_mlp": init_mlp(key_ft, cfg.ft_tokens * 6, widths, layer_norm_each=False),
              "head": init_dense(key_head, width + widths[-1], 1)}
    return params, {}


def state_contact_predictor_logit(params: dict, cfg: PolicyConfig, state: jax.Array, ft: jax.Array) -> jax.Array:
    """state (B, state_dim) normalized, ft (B, T_o, 6) -> logit of future contact (B,)."""
    with jax.named_scope("contact_predictor"):
        state_features = relu(state_feature(params["state_encoder"], state))
        flat_ft = subsample_ft(cfg, ft).reshape(ft.shape[0], -1)
        force_features = mlp(params["force_mlp"], flat_ft, relu_last=False)
        return dense(params["head"], jnp.concatenate([state_features, force_features], axis=-1))[:, 0]
