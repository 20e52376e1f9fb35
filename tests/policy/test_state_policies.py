"""State observations (``obs="state"``) for every policy: structure and shapes, the state MLP against
float64 numpy, what each policy reads, and the input checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import policy
from foarjax.policy import blocks

STATE_DIM = 11


def _cfg(name, **changes):
    return dataclasses.replace(policy.policy_preset("tiny", name), obs="state", state_dim=STATE_DIM, **changes)


def _batch(cfg, batch=3, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return {"state": jax.random.uniform(k[0], (batch, STATE_DIM), minval=-1, maxval=1),
            "ft": 0.2 * jax.random.normal(k[1], (batch, cfg.ft_history, 6)),
            "action": jax.random.uniform(k[2], (batch, cfg.action_horizon, 10), minval=-1, maxval=1),
            "contact": (jax.random.uniform(k[3], (batch,)) > 0.5).astype(jnp.float32)}


EXPECTED_MODULES = {
    "foar": {"state_encoder", "force_encoder", "force_transformer", "contact_predictor", "fusion", "action_head"},
    "foar_3dcls": {"state_encoder", "force_encoder", "force_transformer", "contact_predictor", "fusion", "action_head"},
    "foar_mlp": {"state_encoder", "force_encoder", "contact_predictor", "fusion", "action_head"},
    "foar_detect": {"state_encoder", "force_encoder", "force_transformer", "fusion", "action_head"},
    "force_concat": {"state_encoder", "force_encoder", "force_transformer", "action_head"},
    "rise": {"state_encoder", "action_head"},
    "force_token": {"state_encoder", "force_encoder", "token_transformer", "action_head"},
    "dp": {"state_encoder", "action_head"},
}


@pytest.mark.parametrize("name", policy.POLICY_NAMES)
def test_state_mode_structure_and_shapes(name):
    cfg = _cfg(name)
    pol = policy.get(name)
    key = jax.random.PRNGKey(0)
    batch = jax.eval_shape(lambda: _batch(cfg))

    def everything(key, batch):
        params, state = pol.init(key, cfg)
        loss, (new_state, metrics) = pol.loss(params, state, cfg, batch, key)
        phi, actions = pol.sample_fn(cfg)(params, state, {k: batch[k] for k in ("state", "ft")}, key)
        return params, state, loss, phi, actions

    params, state, loss, phi, actions = jax.eval_shape(everything, key, batch)
    assert set(params) == EXPECTED_MODULES[name]
    assert not any(k in str(jax.tree_util.tree_structure(params)) for k in ("point_encoder", "image_encoder"))
    assert loss.shape == () and phi.shape == (3,) and actions.shape == (3, cfg.action_horizon, 10)
    encoder = params["state_encoder"]
    assert encoder["linear0"]["w"].shape == (STATE_DIM, cfg.state_encoder_widths[0])
    last = f"linear{len(cfg.state_encoder_widths)}"
    assert encoder[last]["w"].shape[1] == (cfg.image_encoder.feature_dim if name == "dp" else cfg.transformer.d_model)
    if name in ("foar", "foar_mlp"):  # the predictor reads the state through its own MLP, not an image
        assert params["contact_predictor"]["state_encoder"]["linear0"]["w"].shape == (STATE_DIM,
                                                                                      cfg.state_encoder_widths[0])
        assert state == {"contact_predictor": {}}


def test_required_keys_follow_the_mode():
    assert policy.required_obs_keys(_cfg("foar")) == ("state", "ft")
    assert policy.required_obs_keys(_cfg("rise")) == ("state",)
    assert policy.required_obs_keys(_cfg("dp")) == ("state",)
    assert policy.required_obs_keys(_cfg("force_token")) == ("state", "ft")


def _layer_norm_np(x, p, eps):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * np.asarray(p["scale"], np.float64) + np.asarray(p["bias"], np.float64)


def test_state_feature_against_numpy():
    cfg = _cfg("rise", state_encoder_widths=(7, 5))
    params = blocks.init_state_encoder(jax.random.PRNGKey(4), cfg)
    noise = iter(np.random.default_rng(2).normal(size=(64, 64)))
    params = jax.tree_util.tree_map(lambda p: p + 0.2 * jnp.asarray(next(noise)[:p.shape[-1]], p.dtype), params)
    x = np.random.default_rng(1).normal(size=(6, STATE_DIM))
    got = np.asarray(blocks.state_feature(params, jnp.asarray(x, jnp.float32)))
    h = x
    eps = _layer_norm_eps()
    for i in range(3):
        lin = params[f"linear{i}"]
        h = h @ np.asarray(lin["w"], np.float64) + np.asarray(lin["b"], np.float64)
        h = _layer_norm_np(h, params[f"norm{i}"], eps)
        if i < 2:
            h = np.maximum(h, 0.0)
    assert got.shape == (6, cfg.transformer.d_model)
    np.testing.assert_allclose(got, h, atol=2e-5)


def _layer_norm_eps():
    import inspect

    from foarjax.nn.norm import layer_norm
    return inspect.signature(layer_norm).parameters["eps"].default


def test_force_reaches_foar_but_not_rise():
    """A change of the F/T history changes FoAR-state's conditioning (through h_f and phi) and leaves
    RISE-state's untouched; a change of the state changes both."""
    for name, reads_ft in (("foar", True), ("rise", False), ("force_concat", True)):
        cfg = _cfg(name)
        pol = policy.get(name)
        params, state = pol.init(jax.random.PRNGKey(2), cfg)
        obs = _batch(cfg)
        encode = jax.jit(lambda o: pol.encode(params, state, cfg, o, None, False))
        base = np.asarray(encode(obs).cond)
        other_ft = np.asarray(encode(dict(obs, ft=obs["ft"] + 0.3)).cond)
        other_state = np.asarray(encode(dict(obs, state=obs["state"][::-1])).cond)
        assert (np.abs(other_ft - base).max() > 1e-4) == reads_ft, name
        assert np.abs(other_state - base).max() > 1e-4, name


def test_foar_state_fusion_is_the_gate():
    """cond = [h_s ; phi h_f + (1 - phi) h*] with phi = sigmoid(the state predictor's logit)."""
    cfg = _cfg("foar")
    pol = policy.get("foar")
    params, state = pol.init(jax.random.PRNGKey(5), cfg)
    obs = _batch(cfg, seed=3)
    enc = pol.encode(params, state, cfg, obs, None, False)
    h_s = blocks.state_feature(params["state_encoder"], obs["state"])
    tokens, pos, valid = blocks.force_tokens(params["force_encoder"], cfg, obs["ft"])
    h_f = blocks.readout(params["force_transformer"], cfg, tokens, pos, valid, None, False)
    logit = blocks.state_contact_predictor_logit(params["contact_predictor"], cfg, obs["state"], obs["ft"])
    phi = jax.nn.sigmoid(logit)[:, None]
    want = np.concatenate([h_s, phi * h_f + (1 - phi) * params["fusion"]["flat_embed"]], axis=-1)
    np.testing.assert_allclose(np.asarray(enc.cond), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(enc.contact_prob), np.asarray(phi[:, 0]), atol=1e-6)


def test_state_input_errors():
    cfg = _cfg("foar")
    batch = _batch(cfg)
    with pytest.raises(ValueError, match="lacks key.*'state'"):
        policy.validate_batch(cfg, {k: v for k, v in batch.items() if k != "state"})
    with pytest.raises(ValueError, match="state"):
        policy.validate_batch(cfg, dict(batch, state=batch["state"][:, :5]))
    with pytest.raises(ValueError, match="NaN|Inf|finite"):
        policy.validate_batch(cfg, dict(batch, state=batch["state"].at[0, 0].set(jnp.nan)))
    with pytest.raises(ValueError, match="state_dim"):
        policy.get("foar").init(jax.random.PRNGKey(0), dataclasses.replace(cfg, state_dim=0))
    with pytest.raises(ValueError, match="obs must be one of"):
        dataclasses.replace(cfg, obs="depth")
