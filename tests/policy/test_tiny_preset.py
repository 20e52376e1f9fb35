"""The ``tiny`` preset is tiny for every policy, its image encoder included (counted abstractly)."""

import pytest

from foarjax import policy
from foarjax.train import parameter_counts


@pytest.mark.parametrize("name", policy.POLICY_NAMES)
def test_every_tiny_policy_has_under_half_a_million_parameters(name):
    report = parameter_counts(name, "tiny")
    assert 0 < report["params_total"] < 500_000, report["params_by_module"]


def test_the_tiny_resnet18_is_narrow():
    cfg = policy.policy_preset("tiny", "dp")
    assert cfg.image_encoder.widths == (16, 16, 16, 16) and cfg.image_encoder.feature_dim == 16
    by_module = parameter_counts("dp", "tiny")["params_by_module"]
    assert by_module["image_encoder"] < 50_000  # the full-width ResNet18 has 11.2 M
