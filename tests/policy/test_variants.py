"""Policy variants are config fields (force_encoder, contact_gate, predictor_input) whose defaults come from
the policy's name: a saved config without them means what it meant, and a variant can be built by fields."""

import dataclasses

import jax
import pytest

from foarjax import policy
from foarjax.common.config import apply_overrides, from_dict, to_dict
from foarjax.policy.config import VARIANTS, PolicyConfig
from foarjax.runs import artifacts

VARIANT_FIELDS = ("force_encoder", "contact_gate", "predictor_input")
CLOUD = ("cloud_xyz", "cloud_rgb", "cloud_mask")
# What each name meant when the variants were chosen by name: the observation keys read with point clouds
# and with state observations, and whether a contact predictor is trained with the BCE.
MEANING = {
    "foar": (CLOUD + ("ft", "image"), ("state", "ft"), True),
    "foar_mlp": (CLOUD + ("ft", "image"), ("state", "ft"), True),
    "foar_3dcls": (CLOUD + ("ft",), ("state", "ft"), True),
    "foar_detect": (CLOUD + ("ft",), ("state", "ft"), False),
    "force_concat": (CLOUD + ("ft",), ("state", "ft"), False),
    "rise": (CLOUD, ("state",), False),
    "force_token": (CLOUD + ("ft",), ("state", "ft"), False),
    "dp": (("image",), ("state",), False),
}


def _param_shapes(cfg):
    params, state = jax.eval_shape(lambda key: policy.get(cfg.name).init(key, cfg), jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), (params, state))


def test_every_policy_has_a_variant():
    assert set(VARIANTS) == set(policy.POLICY_NAMES)


@pytest.mark.parametrize("name", policy.POLICY_NAMES)
def test_a_saved_config_without_the_variant_fields_means_the_same(name):
    """config.json files written before the fields existed lack them: read back, they take the name's."""
    cfg = policy.policy_preset("tiny", name)
    saved = to_dict(cfg)
    for field in VARIANT_FIELDS:
        del saved[field]
    for old in (artifacts.config_from_json(PolicyConfig, saved), from_dict(PolicyConfig, saved)):
        assert old == cfg
        assert tuple(getattr(old, f) for f in VARIANT_FIELDS) == VARIANTS[name][1:]
        clouds, states, learned = MEANING[name]
        assert policy.required_obs_keys(old) == clouds
        assert policy.required_obs_keys(dataclasses.replace(old, obs="state", state_dim=5)) == states
        assert policy.has_learned_predictor(old) is learned


@pytest.mark.parametrize("base, fields, named", [
    ("foar", {"contact_gate": "none", "predictor_input": "none"}, "force_concat"),
    ("foar", {"force_encoder": "mlp"}, "foar_mlp"),
    ("foar", {"predictor_input": "scene_feature"}, "foar_3dcls"),
    ("force_concat", {"contact_gate": "detected"}, "foar_detect"),
    ("rise", {"force_encoder": "token"}, "force_token"),
])
def test_a_variant_built_by_fields_is_the_named_one(base, fields, named):
    """Changing the fields of one policy's config builds another's network (traced, nothing compiled)."""
    built = dataclasses.replace(policy.policy_preset("tiny", base), **fields)
    reference = policy.policy_preset("tiny", named)
    assert _param_shapes(built) == _param_shapes(reference)
    assert policy.required_obs_keys(built) == policy.required_obs_keys(reference)
    assert policy.has_learned_predictor(built) == policy.has_learned_predictor(reference)


def test_variant_fields_from_overrides_and_their_errors():
    cfg = apply_overrides(policy.policy_preset("tiny", "foar"), ["force_encoder=mlp", "force_mlp_pool=flatten"])
    assert (cfg.force_encoder, cfg.force_mlp_pool) == ("mlp", "flatten")
    with pytest.raises(ValueError, match="not one of"):
        apply_overrides(cfg, ["force_encoder=lstm"])
    with pytest.raises(ValueError, match="force_encoder must be one of"):
        PolicyConfig(name="foar", force_encoder="lstm")
    with pytest.raises(ValueError, match="policy 'rise' cannot use force_encoder='transformer'"):
        PolicyConfig(name="rise", force_encoder="transformer")
    with pytest.raises(ValueError, match="policy 'dp' cannot use force_encoder='token'"):
        PolicyConfig(name="dp", force_encoder="token")
    with pytest.raises(ValueError, match="gates a separate force branch"):
        PolicyConfig(name="rise", contact_gate="detected")
    with pytest.raises(ValueError, match="does not fit contact_gate"):
        PolicyConfig(name="foar", predictor_input="none")
    with pytest.raises(ValueError, match="does not fit contact_gate"):
        PolicyConfig(name="foar_detect", predictor_input="observation")
