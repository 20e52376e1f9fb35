"""Diffusion Policy: ResNet18 (GroupNorm, from scratch) on the global RGB image + the same UNet head.

As in RISE/FoAR there is no proprioception input; phi is reported as 0. With state observations
(``cfg.obs == "state"``) an MLP over the state replaces the ResNet18 (a feature of the same width): the
architecture of RISE's state mode with a wider feature.
"""

from __future__ import annotations

import jax.numpy as jnp

from foarjax.nn.resnet18 import init_resnet18, resnet18
from foarjax.policy import blocks
from foarjax.policy.config import PolicyConfig
from foarjax.policy.core import Encoding, Policy


def init_encoder(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    if cfg.obs == "state":
        return {"state_encoder": blocks.init_state_encoder(key, cfg, cfg.image_encoder.feature_dim)}, {}
    params, state = init_resnet18(key, cfg.image_encoder)
    return {"image_encoder": params}, {"image_encoder": state}


def cond_dim(cfg: PolicyConfig) -> int:
    return cfg.image_encoder.feature_dim  # the ResNet18's feature, or the state MLP's of the same width


def encode(params, state, cfg: PolicyConfig, obs, key, train: bool) -> Encoding:
    if cfg.obs == "state":
        features = blocks.state_feature(params["state_encoder"], obs["state"].astype(jnp.dtype(cfg.compute_dtype)))
        return Encoding(features, None, jnp.zeros((features.shape[0],), jnp.float32), {})
    features, image_state = resnet18(params["image_encoder"], state["image_encoder"], cfg.image_encoder,
                                     obs["image"].astype(jnp.dtype(cfg.compute_dtype)), train=train)
    return Encoding(features, None, jnp.zeros((features.shape[0],), jnp.float32), {"image_encoder": image_state})


POLICIES = {"dp": Policy(name="dp", init_encoder=init_encoder, encode=encode, cond_dim=cond_dim)}
