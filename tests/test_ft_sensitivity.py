"""experiments/ft_sensitivity.py: the F/T change it makes, and the height changes it reports for a stand-in
policy whose chunk height is a known linear function of the force it reads."""

import os
import sys

import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import ft_sensitivity as fs  # noqa: E402

SCALE = 80.0
NORM = {"trans_min": [-1.0, -1.0, -1.0], "trans_max": [1.0, 1.0, 1.0], "width_min": 0.0, "width_max": 1.0,
        "ft_scale": [SCALE] * 3 + [10.0] * 3}  # positions unnormalize to themselves


def _unit_rows(rng, n):
    v = rng.normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def test_changed_ft_moves_only_the_force_along_up():
    rng = np.random.default_rng(0)
    ft = jnp.asarray(rng.normal(size=(5, 7, 6)), jnp.float32)
    up = jnp.asarray(_unit_rows(rng, 5))
    pressed = np.asarray(fs.changed_ft(ft, up, SCALE, "press", 12.0))
    delta = pressed - np.asarray(ft)
    np.testing.assert_allclose(np.einsum("btc,bc->bt", delta[..., :3], up) * SCALE, -12.0, rtol=1e-4)
    sideways = delta[..., :3] - np.einsum("btc,bc->bt", delta[..., :3], up)[..., None] * np.asarray(up)[:, None]
    np.testing.assert_allclose(sideways, 0.0, atol=1e-6)
    np.testing.assert_array_equal(delta[..., 3:], 0.0)
    risen = np.asarray(fs.changed_ft(ft, up, SCALE, "rise", 12.0)) - np.asarray(ft)
    np.testing.assert_array_equal(risen[:, :6], 0.0)  # 7 samples: only the newest 7 // 4 = 1 changes
    np.testing.assert_allclose(np.einsum("btc,bc->bt", risen[:, 6:, :3], up) * SCALE, -12.0, rtol=1e-4)
    scaled = np.asarray(fs.changed_ft(ft, up, SCALE, "scale", 2.0))
    np.testing.assert_allclose(scaled[..., :3], 2 * np.asarray(ft)[..., :3], rtol=1e-6)
    np.testing.assert_array_equal(scaled[..., 3:], np.asarray(ft)[..., 3:])
    with pytest.raises(ValueError, match="kind"):
        fs.changed_ft(ft, up, SCALE, "shift", 1.0)


def test_a_linear_force_policy_is_measured_exactly():
    """Stand-in: every action of the chunk sits k m per N of the newest force along up above a base point, and
    the chunk's last action adds a descent of ``slope`` per N; φ = 0.01 per N. 'press +v' and 'rise +v' both
    lower that (newest) force by v."""
    rng = np.random.default_rng(1)
    batch, horizon, k, slope = 8, 5, 0.0004, 0.0002
    up = _unit_rows(rng, batch)
    ft = rng.normal(size=(batch, 4, 6)).astype(np.float32) * 0.1

    def sample(params, state, obs, key):
        force = jnp.einsum("bc,bc->b", obs["ft"][:, -1, :3], obs["up"]) * SCALE  # N
        ramp = jnp.linspace(0.0, 1.0, horizon)
        height = k * force[:, None] + slope * force[:, None] * ramp  # (B, T_a) m
        xyz = obs["base"][:, None, :] + height[..., None] * obs["up"][:, None, :]
        rest = jnp.zeros((batch, horizon, 7))
        return 0.01 * force, jnp.concatenate([xyz, rest], axis=-1)

    # the demonstrated chunks: the first half descends 20 mm along up, the second half holds
    drop = np.where(np.arange(batch) < batch // 2, -0.02, 0.0)
    action = np.zeros((batch, horizon, 10), np.float32)
    action[..., :3] = (drop[:, None, None] * np.linspace(0, 1, horizon)[None, :, None]) * up[:, None, :]
    obs = {"ft": jnp.asarray(ft), "up": jnp.asarray(up), "base": jnp.asarray(rng.normal(size=(batch, 3)) * 0.1,
                                                                             jnp.float32),
           "action": jnp.asarray(action), "contact": jnp.zeros(batch)}
    out = fs.sensitivity(sample, {}, {}, obs, jnp.asarray(up), NORM, repeats=2)
    assert out["descending"]["frames"] == batch // 2 and out["holding"]["frames"] == batch // 2
    assert out["descending"]["demo_drop_mm"] == pytest.approx(-20.0, abs=1e-3)
    for group in ("descending", "holding"):
        for kind, v in [(kind, v) for kind in ("press", "rise") for v in fs.OFFSETS_N]:
            row = out[group]["changes"][f"{kind} {v:+g}"]
            assert row["first"] == pytest.approx(-k * v * 1e3, abs=2e-3)
            assert row["last"] == pytest.approx(-(k + slope) * v * 1e3, abs=2e-3)
            assert row["mean"] == pytest.approx(-(k + slope / 2) * v * 1e3, abs=2e-3)
            assert row["phi"] == pytest.approx(-0.01 * v, abs=1e-4)
    # scale 0 removes the force the stand-in read: its change is minus its own force term
    force = np.einsum("bc,bc->b", ft[:, -1, :3], up) * SCALE
    mask = np.arange(batch) < batch // 2
    row = out["descending"]["changes"]["scale +0"]
    assert row["first"] == pytest.approx(float(np.mean(-k * force[mask])) * 1e3, abs=2e-3)
    assert "holding" in fs.format_table(out)
