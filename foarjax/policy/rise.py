"""RISE (points only) and RISE force-token (F/T tokens inside the point transformer).

    rise         h = h_s: sparse ResNet14 tokens + sparse 3-D PE -> point transformer readout
    force_token  point tokens (3-D PE) and F/T MLP tokens (1-D PE) concatenated into one transformer

With state observations (``cfg.obs == "state"``) an MLP over the state replaces the point branch: RISE's h
is that feature, and force_token reads out one state token beside the F/T tokens.

The config's ``force_encoder`` chooses between them: "none" (rise) or "token" (force_token).
Neither has a contact predictor; phi is reported as 0 (the reactive controller then always uses
its non-contact buffer, i.e. plain temporal ensembling).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from foarjax.nn.transformer import init_transformer
from foarjax.policy import blocks
from foarjax.policy.config import VARIANTS, PolicyConfig
from foarjax.policy.core import Encoding, Policy


def init_encoder(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    keys = jax.random.split(key, 3)
    if cfg.obs == "state":
        params, state = {"state_encoder": blocks.init_state_encoder(keys[0], cfg)}, {}
        if cfg.force_encoder == "token":
            params["force_encoder"] = blocks.init_force_encoder(keys[2], cfg)
            params["token_transformer"] = init_transformer(keys[1], cfg.transformer)
        return params, state
    point_params, point_state = blocks.init_point_encoder(keys[0], cfg)
    params = {"point_encoder": point_params}
    if cfg.force_encoder == "none":
        params["point_transformer"] = init_transformer(keys[1], cfg.transformer)
    else:
        params["force_encoder"] = blocks.init_force_encoder(keys[2], cfg)
        params["token_transformer"] = init_transformer(keys[1], cfg.transformer)
    return params, {"point_encoder": point_state}


def cond_dim(cfg: PolicyConfig) -> int:
    return cfg.transformer.d_model


def _encode_state(params, state, cfg: PolicyConfig, obs, key, train: bool) -> Encoding:
    h = blocks.state_feature(params["state_encoder"], obs["state"].astype(jnp.dtype(cfg.compute_dtype)))
    if cfg.force_encoder == "token":  # the state feature is one token (no position) beside the F/T tokens
        f_tokens, f_pos, f_valid = blocks.force_tokens(params["force_encoder"], cfg,
                                                       obs["ft"].astype(jnp.dtype(cfg.compute_dtype)))
        tokens = jnp.concatenate([h[:, None], f_tokens], axis=1)
        pos = jnp.concatenate([jnp.zeros_like(h[:, None]), f_pos], axis=1)
        valid = jnp.concatenate([jnp.ones((h.shape[0], 1), bool), f_valid], axis=1)
        h = blocks.readout(params["token_transformer"], cfg, tokens, pos, valid, key, train, name="token_transformer")
    return Encoding(h, None, jnp.zeros((h.shape[0],), jnp.float32), dict(state))


def encode(params, state, cfg: PolicyConfig, obs, key, train: bool) -> Encoding:
    if cfg.obs == "state":
        return _encode_state(params, state, cfg, obs, key, train)
    tokens, pos, valid, point_state = blocks.point_tokens(params["point_encoder"], state["point_encoder"], cfg,
                                                          obs, train=train)
    if cfg.force_encoder == "none":
        h = blocks.readout(params["point_transformer"], cfg, tokens, pos, valid, key, train,
                           name="point_transformer")
    else:
        f_tokens, f_pos, f_valid = blocks.force_tokens(params["force_encoder"], cfg,
                                                       obs["ft"].astype(jnp.dtype(cfg.compute_dtype)))
        h = blocks.readout(params["token_transformer"], cfg, jnp.concatenate([tokens, f_tokens], axis=1),
                           jnp.concatenate([pos, f_pos], axis=1), jnp.concatenate([valid, f_valid], axis=1),
                           key, train, name="token_transformer")
    return Encoding(h, None, jnp.zeros((h.shape[0],), jnp.float32), {**state, "point_encoder": point_state})


POLICIES = {name: Policy(name=name, init_encoder=init_encoder, encode=encode, cond_dim=cond_dim)
            for name, variant in VARIANTS.items() if variant.family == "rise"}
