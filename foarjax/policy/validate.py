"""Host-side checks of observation and training batches (docs/reference/dataset.md), before anything is jitted."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from foarjax.common.checks import check_array
from foarjax.policy.config import PolicyConfig

_POINT_KEYS = ("cloud_xyz", "cloud_rgb", "cloud_mask")
_NONFINITE_HINTS = {  # what to do about a NaN/Inf in each field: the jitted sampler would not tell
    "cloud_xyz": "mark points without a finite depth cloud_mask=False and set their xyz to 0, as "
                 "foarjax.data.pipeline.build_observation does (the jitted sampler drops them silently)",
    "cloud_rgb": "colours are RGB in [0, 1]; check the frame the cloud was coloured from",
    "image": "the image is RGB in [0, 1]; check the frame it was resized from",
    "ft": "replace a dropped F/T sample by the last finite one, as foarjax.evaluation's update_ft does "
          "(a NaN F/T reading makes that environment's actions NaN)",
    "state": "the simulation behind this state diverged (reset that environment), or the state was not "
             "normalized with the run's norm stats",
    "action": "the dataset's action targets are broken; regenerate or re-validate the dataset",
    "contact": "the contact labels are broken; regenerate or re-validate the dataset",
}


def required_obs_keys(cfg: PolicyConfig) -> tuple[str, ...]:
    """Observation keys the policy reads."""
    ft = () if cfg.force_encoder == "none" else ("ft",)
    if cfg.obs == "state":
        return ("state",) + ft
    if cfg.family == "dp":
        return ("image",)
    return _POINT_KEYS + ft + (("image",) if cfg.predictor_input == "observation" else ())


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
    for key in keys:
        _check_finite(key, batch[key])
    if "cloud_xyz" in keys:
        check_array("cloud_xyz", batch["cloud_xyz"], (b, None, 3), finite=False, dtype_kind="f")
        n = batch["cloud_xyz"].shape[1]
        if n == 0:
            raise ValueError("cloud_xyz: the cloud has no points (N = 0)")
        check_array("cloud_rgb", batch["cloud_rgb"], (b, n, 3), finite=False, dtype_kind="f")
        check_array("cloud_mask", batch["cloud_mask"], (b, n), dtype_kind="b")
    if "state" in keys:
        check_array("state", batch["state"], (b, cfg.state_dim), finite=False, dtype_kind="f")
    if "ft" in keys:
        check_array("ft", batch["ft"], (b, cfg.ft_history, 6), finite=False, dtype_kind="f")
    if "image" in keys:
        check_array("image", batch["image"], (b, cfg.image_size, cfg.image_size, 3), finite=False,
                    dtype_kind="f")
    if training:
        check_array("action", batch["action"], (b, cfg.action_horizon, cfg.action_dim), finite=False,
                    dtype_kind="f")
        if "contact" in keys:
            check_array("contact", batch["contact"], (b,), finite=False, dtype_kind="fb")


def _check_finite(key: str, x) -> None:
    """One line naming the field, the samples and what to do, if a concrete float array holds NaN/Inf."""
    import jax
    import jax.numpy as jnp

    if isinstance(x, jax.core.Tracer) or not hasattr(x, "dtype") or not jnp.issubdtype(x.dtype, jnp.floating):
        return
    finite = np.isfinite(np.asarray(x, np.float32))
    if finite.all():
        return
    per_sample = (~finite).reshape(finite.shape[0], -1).sum(axis=1) if finite.ndim else np.array([1])
    samples = np.flatnonzero(per_sample).tolist()
    shown = ", ".join(map(str, samples[:8])) + (", ..." if len(samples) > 8 else "")
    raise ValueError(f"{key}: contains {int(per_sample.sum())} NaN/Inf value(s) in sample(s) [{shown}] of "
                     f"{finite.shape[0] if finite.ndim else 1}; {_NONFINITE_HINTS.get(key, 'replace them')}")


def has_learned_predictor(cfg: PolicyConfig) -> bool:
    """True for the policies trained with the BCE term (a contact predictor with parameters)."""
    return cfg.has_learned_predictor
