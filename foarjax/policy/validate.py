"""Host-side checks of observation and training batches (docs/interfaces.md), before anything is jitted."""

from __future__ import annotations

from typing import Mapping

from foarjax.common.checks import check_array
from foarjax.policy.config import PolicyConfig

_POINT_KEYS = ("cloud_xyz", "cloud_rgb", "cloud_mask")


def required_obs_keys(cfg: PolicyConfig) -> tuple[str, ...]:
    """Observation keys the policy reads."""
    if cfg.obs == "state":
        return ("state",) if cfg.name in ("dp", "rise") else ("state", "ft")
    if cfg.name == "dp":
        return ("image",)
    keys = _POINT_KEYS
    if cfg.name != "rise":
        keys = keys + ("ft",)
    if cfg.name in ("foar", "foar_mlp"):
        keys = keys + ("image",)
    return keys


def validate_batch(cfg: PolicyConfig, batch: Mapping, *, training: bool = True) -> None:
    """Raise ValueError naming the first missing key, wrong shape/dtype or NaN/Inf value.

    With ``training`` the target ``action`` (B, T_a, action_dim) and, for policies with a learned
    contact predictor, ``contact`` (B,) are required too. Works on concrete arrays (values checked)
    and on tracers (shapes only).
    """
    if not isinstance(batch, Mapping):
        raise ValueError(f"batch must be a mapping of arrays, got {type(batch).__name__}")
    keys = required_obs_keys(cfg)
    if training:
        keys = keys + ("action",) + (("contact",) if has_learned_predictor(cfg) else ())
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"batch for policy {cfg.name!r} lacks key(s) {missing}; has {sorted(batch)}")
    first = batch[keys[0]]
    if len(getattr(first, "shape", ())) == 0 or first.shape[0] == 0:
        raise ValueError(f"batch[{keys[0]!r}]: expected a non-empty leading batch axis, got shape "
                         f"{getattr(first, 'shape', None)}")
    b = first.shape[0]
    if "cloud_xyz" in keys:
        check_array("cloud_xyz", batch["cloud_xyz"], (b, None, 3), dtype_kind="f")
        n = batch["cloud_xyz"].shape[1]
        if n == 0:
            raise ValueError("cloud_xyz: the cloud has no points (N = 0)")
        check_array("cloud_rgb", batch["cloud_rgb"], (b, n, 3), dtype_kind="f")
        check_array("cloud_mask", batch["cloud_mask"], (b, n), dtype_kind="b")
    if "state" in keys:
        check_array("state", batch["state"], (b, cfg.state_dim), dtype_kind="f")
    if "ft" in keys:
        check_array("ft", batch["ft"], (b, cfg.ft_history, 6), dtype_kind="f")
    if "image" in keys:
        check_array("image", batch["image"], (b, cfg.image_size, cfg.image_size, 3), dtype_kind="f")
    if training:
        check_array("action", batch["action"], (b, cfg.action_horizon, cfg.action_dim), dtype_kind="f")
        if "contact" in keys:
            check_array("contact", batch["contact"], (b,), dtype_kind="fb")


def has_learned_predictor(cfg: PolicyConfig) -> bool:
    """True for the policies trained with the BCE term (a contact predictor with parameters)."""
    return cfg.name in ("foar", "foar_mlp", "foar_3dcls")
