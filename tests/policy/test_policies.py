"""Every registered policy: structure and shapes (abstractly, no compile), config and input errors,
and the small numeric pieces (F/T subsampling, contact detection, BCE, synthetic data) against numpy."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import policy, train
from foarjax.policy import blocks
from foarjax.policy.core import binary_cross_entropy_with_logits
from foarjax.policy.synthetic import synthetic_batch


def _count(tree):
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))


@pytest.mark.parametrize("name", policy.POLICY_NAMES)
def test_init_loss_sample_shapes(name):
    cfg = policy.policy_preset("tiny", name)
    pol = policy.get(name)
    key = jax.random.PRNGKey(0)
    # Abstract batch: everything below is traced, never compiled (compiles are the slow part on a CPU).
    batch = jax.eval_shape(lambda k: synthetic_batch(k, cfg, 3, 128), key)

    def everything(key, batch):
        params, state = pol.init(key, cfg)
        loss, (new_state, metrics) = pol.loss(params, state, cfg, batch, key)
        phi, actions = pol.sample_fn(cfg)(params, state, batch, key)
        return params, state, loss, new_state, metrics, phi, actions

    params, state, loss, new_state, metrics, phi, actions = jax.eval_shape(everything, key, batch)
    assert loss.shape == () and loss.dtype == jnp.float32
    assert set(metrics) == {"loss", "action_loss", "bce", "contact_prob_mean"}
    assert phi.shape == (3,) and actions.shape == (3, 20, 10) and actions.dtype == jnp.float32
    assert jax.tree_util.tree_structure(new_state) == jax.tree_util.tree_structure(state)
    assert "action_head" in params
    expected_modules = {
        "foar": {"point_encoder", "point_transformer", "force_encoder", "force_transformer", "contact_predictor",
                 "fusion", "action_head"},
        "foar_3dcls": {"point_encoder", "point_transformer", "force_encoder", "force_transformer",
                       "contact_predictor", "fusion", "action_head"},
        "foar_mlp": {"point_encoder", "point_transformer", "force_encoder", "contact_predictor", "fusion",
                     "action_head"},
        "foar_detect": {"point_encoder", "point_transformer", "force_encoder", "force_transformer", "fusion",
                        "action_head"},
        "force_concat": {"point_encoder", "point_transformer", "force_encoder", "force_transformer", "action_head"},
        "rise": {"point_encoder", "point_transformer", "action_head"},
        "force_token": {"point_encoder", "force_encoder", "token_transformer", "action_head"},
        "dp": {"image_encoder", "action_head"},
    }[name]
    assert set(params) == expected_modules


def test_on_host_runs_on_the_cpu_and_matches_a_direct_call(monkeypatch):
    fn = jax.jit(lambda key, scale: jax.random.normal(key, (5, 3)) * scale)
    key, scale = jax.random.PRNGKey(1), jnp.float32(2.0)
    got = policy.core.on_host(fn, key, scale)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(fn(key, scale)))
    assert got.devices() == {jax.devices()[0]}
    monkeypatch.setattr(policy.core, "host_device", lambda: None)  # a process without a CPU backend
    np.testing.assert_array_equal(np.asarray(policy.core.on_host(fn, key, scale)), np.asarray(got))


def test_init_on_host_equals_init_inside_jit():
    """Outside jit ``init`` compiles on the host CPU; inside a trace it is inlined: the same numbers."""
    from foarjax.training.step import TrainConfig, init_train_state

    # rise: no ResNet18, so each init compile takes ~10 s on a 2-core CPU, not ~20 s
    cfg, pol = policy.policy_preset("tiny", "rise"), policy.get("rise")
    train_cfg = TrainConfig(ema=True, seed=5)
    key_init = jax.random.split(jax.random.PRNGKey(train_cfg.seed))[0]  # init_train_state's key for params
    host, _ = pol.init(key_init, cfg)
    traced = jax.jit(lambda: init_train_state(pol, cfg, train_cfg))().params
    leaves = jax.tree_util.tree_leaves(host)
    assert len(leaves) == len(jax.tree_util.tree_leaves(traced)) > 10
    for a, b in zip(leaves, jax.tree_util.tree_leaves(traced)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    other, _ = pol.init(jax.random.PRNGKey(4), cfg)
    other_leaves = jax.tree_util.tree_leaves(other)
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(other_leaves, leaves))


def test_paper_parameter_counts_match_the_authors():
    foar = train.parameter_counts("foar", "paper")
    by = foar["params_by_module"]
    assert round(by["point_encoder"] / 1e6, 2) == 14.61
    assert round(by["point_transformer"] / 1e6, 2) == round(by["force_transformer"] / 1e6, 2) == 16.82
    assert round(by["action_head"] / 1e6, 2) == 22.72
    assert by["fusion"] == 512 and by["force_encoder"] == 76224
    # Paper predictor widths (128, 512): 1200*128+128 + 128*512+512 + (512+512)+1 over ResNet18's 11,176,512.
    assert by["contact_predictor"] == 11176512 + 153728 + 66048 + 1025
    assert foar["params_total"] == 82436619
    code = train.parameter_counts("foar", "paper", ["predictor_force_widths=(128, 256)"])
    assert round(code["params_total"] / 1e6, 2) == 82.40
    rise = train.parameter_counts("rise", "paper")
    assert round(rise["params_total"] / 1e6, 2) == 51.00
    assert round(rise["params_by_module"]["action_head"] / 1e6, 2) == 19.58


def test_dry_run_cli_prints_json_last(capsys):
    assert train.main(["--policy", "rise", "--preset", "tiny", "--dry-run"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    report = json.loads(last)
    assert report["params_total"] == sum(report["params_by_module"].values()) > 0
    assert train.main(["--policy", "nope", "--dry-run"]) == 2
    capsys.readouterr()
    assert train.main(["--dry-run"]) == 0  # the run defaults: foar, small
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (report["policy"], report["preset"]) == ("foar", "small")


@pytest.mark.parametrize("preset", sorted(policy.PRESETS))
def test_every_preset_builds_for_every_policy(preset):
    for name in policy.POLICY_NAMES:
        report = train.parameter_counts(name, preset)
        assert report["params_total"] > 0


def test_unknown_names_and_bad_configs():
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        policy.get("nope")
    with pytest.raises(ValueError, match="unknown policy"):
        policy.policy_preset("tiny", "nope")
    with pytest.raises(ValueError, match="unknown policy preset 'huge'"):
        policy.policy_preset("huge")
    cfg = policy.policy_preset("tiny")
    with pytest.raises(ValueError, match="ft_rate_hz"):
        dataclasses.replace(cfg, ft_rate_hz=50)
    with pytest.raises(ValueError, match="action_horizon"):
        dataclasses.replace(cfg, action_horizon=7)
    with pytest.raises(ValueError, match="must equal"):
        dataclasses.replace(cfg, transformer=dataclasses.replace(cfg.transformer, d_model=48))
    with pytest.raises(ValueError, match="config for 'foar'"):
        policy.get("rise").init(jax.random.PRNGKey(0), cfg)


def test_validate_batch_errors():
    cfg = policy.policy_preset("tiny")
    good = jax.tree_util.tree_map(np.asarray, synthetic_batch(jax.random.PRNGKey(0), cfg, 2, 64))
    policy.validate_batch(cfg, good)
    with pytest.raises(ValueError, match=r"lacks key\(s\) \['contact'\]"):
        policy.validate_batch(cfg, {k: v for k, v in good.items() if k != "contact"})
    policy.validate_batch(cfg, {k: v for k, v in good.items() if k not in ("contact", "action")}, training=False)
    with pytest.raises(ValueError, match=r"ft: expected shape \(2, 20, 6\)"):
        policy.validate_batch(cfg, {**good, "ft": good["ft"][:, :10]})
    with pytest.raises(ValueError, match="image: expected shape"):
        policy.validate_batch(cfg, {**good, "image": good["image"][:, :16]})
    bad = good["cloud_xyz"].copy()
    bad[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="cloud_xyz: contains 1 NaN"):
        policy.validate_batch(cfg, {**good, "cloud_xyz": bad})
    with pytest.raises(ValueError, match="cloud_mask: expected dtype kind"):
        policy.validate_batch(cfg, {**good, "cloud_mask": good["cloud_mask"].astype(np.float32)})
    with pytest.raises(ValueError, match="no points"):
        policy.validate_batch(cfg, {**good, "cloud_xyz": good["cloud_xyz"][:, :0], "cloud_rgb": good["cloud_rgb"][:, :0],
                                    "cloud_mask": good["cloud_mask"][:, :0]})
    with pytest.raises(ValueError, match="action: expected shape"):
        policy.validate_batch(cfg, {**good, "action": good["action"][:, :, :9]})
    # rise needs neither F/T nor image nor contact; dp needs only the image.
    rise = policy.policy_preset("tiny", "rise")
    policy.validate_batch(rise, {k: good[k] for k in ("cloud_xyz", "cloud_rgb", "cloud_mask", "action")})
    dp = policy.policy_preset("tiny", "dp")
    policy.validate_batch(dp, {k: good[k] for k in ("image",)}, training=False)
    nan_obs = {**good, "image": np.full_like(good["image"], np.nan)}
    with pytest.raises(ValueError, match="image: contains"):
        policy.get("dp").sample(None, None, dp, nan_obs, jax.random.PRNGKey(0))


@pytest.mark.parametrize("rate,stride", [(100, 1), (10, 10), (2, 50)])
def test_ft_subsampling_keeps_the_newest(rate, stride):
    cfg = dataclasses.replace(policy.policy_preset("paper"), ft_rate_hz=rate)
    ft = np.random.default_rng(0).normal(size=(2, 200, 6)).astype(np.float32)
    got = np.asarray(blocks.subsample_ft(cfg, jnp.asarray(ft)))
    want = ft[:, ::-1][:, ::stride][:, ::-1]
    np.testing.assert_array_equal(got, want)
    assert got.shape[1] == cfg.ft_tokens == 200 // stride
    np.testing.assert_array_equal(got[:, -1], ft[:, -1])


def test_contact_detection_thresholds():
    cfg = policy.policy_preset("tiny", "foar_detect")
    rng = np.random.default_rng(1)
    ft = rng.normal(size=(64, cfg.ft_history, 6)).astype(np.float32) * np.array([0.1] * 3 + [0.5] * 3, np.float32)
    force = np.linalg.norm(ft[:, -1, :3].astype(np.float64), axis=-1) * 80.0
    torque = np.linalg.norm(ft[:, -1, 3:].astype(np.float64), axis=-1) * 10.0
    want = ((force > 8.0) | (torque > 5.0)).astype(np.float32)
    assert 0 < want.sum() < 64
    np.testing.assert_array_equal(np.asarray(blocks.detect_contact(cfg, jnp.asarray(ft))), want)


def test_bce_with_logits_matches_numpy():
    rng = np.random.default_rng(2)
    z = rng.normal(size=50) * 4
    y = (rng.uniform(size=50) > 0.5).astype(np.float64)
    p = 1 / (1 + np.exp(-z))
    want = -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))
    got = float(binary_cross_entropy_with_logits(jnp.asarray(z, jnp.float32), jnp.asarray(y, jnp.float32)))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_point_features_imagenet_normalization():
    rng = np.random.default_rng(3)
    xyz, rgb = rng.normal(size=(2, 5, 3)), rng.uniform(size=(2, 5, 3))
    got = np.asarray(blocks.point_features(jnp.asarray(xyz, jnp.float32), jnp.asarray(rgb, jnp.float32)))
    want = np.concatenate([xyz, (rgb - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]], axis=-1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_synthetic_batch_follows_the_interface():
    cfg = policy.policy_preset("tiny")
    b = synthetic_batch(jax.random.PRNGKey(0), cfg, 2, 300)
    assert b["cloud_xyz"].shape == (2, 300, 3) and b["cloud_mask"].dtype == jnp.bool_
    assert float(b["cloud_rgb"].min()) >= 0 and float(b["cloud_rgb"].max()) <= 1
    assert float(jnp.abs(b["action"]).max()) <= 0.8 and b["contact"].shape == (2,)
    assert 0.45 < float(b["cloud_xyz"][..., 2].min()) and float(b["cloud_xyz"][..., 2].max()) < 1.05
