"""FoAR and its baselines behind one registry: ``foarjax.policy.get(name)``."""

from foarjax.policy.config import POLICY_NAMES, PRESETS, VARIANTS, PolicyConfig, policy_preset
from foarjax.policy.core import Encoding, Policy
from foarjax.policy.registry import get, names
from foarjax.policy.validate import has_learned_predictor, required_obs_keys, validate_batch
