"""FoAR and the variants that keep its two-transformer layout (the "foar" family of ``policy.config.VARIANTS``).

    foar          h = [h_s ; phi h_f + (1 - phi) h*], phi = sigmoid(predictor(image, F/T)), trained with BCE
    foar_mlp      as foar, but h_f from an MLP instead of the force transformer (cfg.force_mlp_pool)
    foar_3dcls    as foar, but phi = sigmoid(linear(h_s)) (predicted from the point feature)
    foar_detect   as foar, but phi = 1[|F| > 8 N or |tau| > 5 N m] on the newest F/T sample; no BCE
    force_concat  h = [h_s ; h_f], no gating (RISE force-concat); phi reported as 0

The config's ``force_encoder`` ("transformer" | "mlp"), ``contact_gate`` ("none" | "predicted" | "detected")
and ``predictor_input`` ("observation" | "scene_feature") choose among these; each name sets its defaults.

h_s: sparse ResNet14 tokens -> point transformer readout (state observations: an MLP over the state); h_f: per-sample F/T MLP tokens with 1-D
sinusoidal positions -> force transformer readout. phi is not detached: the action loss trains the
predictor too, as in the authors' code.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from foarjax.nn import init_random
from foarjax.nn.dense import dense, init_dense
from foarjax.nn.transformer import init_transformer
from foarjax.policy import blocks
from foarjax.policy.config import VARIANTS, PolicyConfig
from foarjax.policy.core import Encoding, Policy

FAMILY = tuple(name for name, variant in VARIANTS.items() if variant.family == "foar")


def init_encoder(key, cfg: PolicyConfig) -> tuple[dict, dict]:
    keys = jax.random.split(key, 6)
    d = cfg.transformer.d_model
    if cfg.obs == "state":
        params, state = {"state_encoder": blocks.init_state_encoder(keys[0], cfg)}, {}
    else:
        point_params, point_state = blocks.init_point_encoder(keys[0], cfg)
        params = {"point_encoder": point_params, "point_transformer": init_transformer(keys[1], cfg.transformer)}
        state = {"point_encoder": point_state}
    if cfg.force_encoder == "mlp" and cfg.force_mlp_pool == "flatten":
        params["force_encoder"] = blocks.init_mlp(keys[2], cfg.ft_tokens * 6, cfg.force_mlp_widths + (d,),
                                                  layer_norm_each=True)
    else:
        params["force_encoder"] = blocks.init_force_encoder(keys[2], cfg)
    if cfg.force_encoder == "transformer":
        params["force_transformer"] = init_transformer(keys[3], cfg.transformer)
    if cfg.predictor_input == "observation":
        init_predictor = blocks.init_state_contact_predictor if cfg.obs == "state" else blocks.init_contact_predictor
        params["contact_predictor"], state["contact_predictor"] = init_predictor(keys[4], cfg)
    elif cfg.predictor_input == "scene_feature":
        params["contact_predictor"] = {"head": init_dense(keys[4], d, 1)}
    if cfg.contact_gate != "none":
        params["fusion"] = {"flat_embed": init_random.normal(keys[5], (d,))}
    return params, state


def cond_dim(cfg: PolicyConfig) -> int:
    return 2 * cfg.transformer.d_model


def _force_feature(params, cfg: PolicyConfig, ft, key, train) -> jax.Array:
    if cfg.force_encoder == "mlp":
        if cfg.force_mlp_pool == "flatten":
            flat = blocks.subsample_ft(cfg, ft).reshape(ft.shape[0], -1)
            return blocks.mlp(params["force_encoder"], flat, relu_last=True)
        tokens, _, _ = blocks.force_tokens(params["force_encoder"], cfg, ft)
        return jnp.mean(tokens, axis=1)
    tokens, pos, valid = blocks.force_tokens(params["force_encoder"], cfg, ft)
    return blocks.readout(params["force_transformer"], cfg, tokens, pos, valid, key, train,
                          name="force_transformer")


def encode(params, state, cfg: PolicyConfig, obs, key, train: bool) -> Encoding:
    key_points, key_force = jax.random.split(key) if key is not None else (None, None)
    dtype = jnp.dtype(cfg.compute_dtype)
    if cfg.obs == "state":
        new_state = dict(state)
        h_s = blocks.state_feature(params["state_encoder"], obs["state"].astype(dtype))
    else:
        tokens, pos, valid, point_state = blocks.point_tokens(params["point_encoder"], state["point_encoder"], cfg,
                                                              obs, train=train)
        new_state = {**state, "point_encoder": point_state}
        h_s = blocks.readout(params["point_transformer"], cfg, tokens, pos, valid, key_points, train,
                             name="point_transformer")
    ft = obs["ft"].astype(dtype)
    h_f = _force_feature(params, cfg, ft, key_force, train)
    batch = h_s.shape[0]
    if cfg.contact_gate == "none":
        return Encoding(jnp.concatenate([h_s, h_f], axis=-1), None, jnp.zeros((batch,), jnp.float32), new_state)

    logit = None
    if cfg.predictor_input == "observation" and cfg.obs == "state":
        logit = blocks.state_contact_predictor_logit(params["contact_predictor"], cfg, obs["state"].astype(dtype), ft)
    elif cfg.predictor_input == "observation":
        logit, predictor_state = blocks.contact_predictor_logit(
            params["contact_predictor"], state["contact_predictor"], cfg, obs["image"].astype(dtype), ft,
            train=train)
        new_state["contact_predictor"] = predictor_state
    elif cfg.predictor_input == "scene_feature":
        logit = dense(params["contact_predictor"]["head"], h_s)[:, 0]
    if logit is None:
        phi = blocks.detect_contact(cfg, obs["ft"])
    else:
        logit = logit.astype(jnp.float32)
        phi = jax.nn.sigmoid(logit)
    w = phi.astype(dtype)[:, None]
    gated = w * h_f + (1.0 - w) * params["fusion"]["flat_embed"][None, :]
    return Encoding(jnp.concatenate([h_s, gated], axis=-1), logit, phi, new_state)


POLICIES = {name: Policy(name=name, init_encoder=init_encoder, encode=encode, cond_dim=cond_dim) for name in FAMILY}

# Notebook use as in the design: foarjax.policy.foar.init(key, cfg) / .loss(...) / .sample(...).
init, loss, sample = POLICIES["foar"].init, POLICIES["foar"].loss, POLICIES["foar"].sample
