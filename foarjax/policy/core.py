"""A policy = an observation encoder (one per family) + the shared diffusion action head.

A family supplies ``init_encoder(key, cfg) -> (params, state)``, ``cond_dim(cfg) -> int`` and
``encode(params, state, cfg, obs, key, train) -> Encoding``; ``Policy`` turns that into the public
``init`` / ``loss`` / ``sample`` triple.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from foarjax.nn import init_random
from foarjax.policy.config import PolicyConfig
from foarjax.policy.head import action_loss, init_action_head, sample_actions
from foarjax.policy.validate import validate_batch


class Encoding(NamedTuple):
    """cond: (B, cond_dim) observation feature for the head; contact_logit: (B,) float32 or None
    (no learned predictor); contact_prob: (B,) float32 phi in [0, 1]; state: the new model state."""

    cond: jax.Array
    contact_logit: Optional[jax.Array]
    contact_prob: jax.Array
    state: dict


def cast_floats(tree, dtype):
    """Cast the floating leaves of a pytree (params stay float32 in storage; this is the compute copy)."""
    dtype = jnp.dtype(dtype)
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def binary_cross_entropy_with_logits(logit: jax.Array, label: jax.Array) -> jax.Array:
    """Mean of -[y log sigmoid(z) + (1 - y) log(1 - sigmoid(z))], from logits for stability; float32."""
    z = logit.astype(jnp.float32)
    y = label.astype(jnp.float32)
    return jnp.mean(jax.nn.softplus(z) - y * z)


@dataclasses.dataclass(frozen=True)
class Policy:
    """``init(key, cfg) -> (params, state)``;
    ``loss(params, state, cfg, batch, key, *, train=True) -> (loss, (new_state, metrics))``;
    ``sample(params, state, cfg, obs, key) -> (future_contact_prob (B,), actions (B, T_a, action_dim))``.
    """

    name: str
    init_encoder: Callable
    encode: Callable
    cond_dim: Callable[[PolicyConfig], int]

    def _check_cfg(self, cfg: PolicyConfig) -> None:
        if not isinstance(cfg, PolicyConfig):
            raise ValueError(f"policy {self.name!r}: cfg must be a PolicyConfig, got {type(cfg).__name__}")
        if cfg.name != self.name:
            raise ValueError(f"policy {self.name!r} was given a config for {cfg.name!r}")

    def init(self, key, cfg: PolicyConfig) -> tuple[dict, dict]:
        """Params (nested dict, float32, top level = module names) and model state (BatchNorm stats).

        Called outside jit, the init is compiled and run on the host CPU and the result placed on the
        default device (see ``on_host``); inside a trace it is inlined.
        """
        self._check_cfg(cfg)
        if isinstance(key, jax.core.Tracer):
            return _init_jit(self, key, cfg)
        return on_host(_init_jit, self, key, cfg)

    def loss(self, params, state, cfg: PolicyConfig, batch, key, *, train: bool = True):
        """L_action + alpha * BCE(phi, contact) (the BCE only for a learned predictor). Pure and jittable.

        metrics: loss, action_loss, bce, contact_prob_mean (float32 scalars).
        """
        self._check_cfg(cfg)
        validate_batch(cfg, batch, training=True)
        key_enc, key_diff = jax.random.split(key)
        compute = cast_floats(params, cfg.compute_dtype)
        enc = self.encode(compute, state, cfg, batch, key_enc, train)
        l_action = action_loss(compute["action_head"], cfg, enc.cond, batch["action"], key_diff)
        if enc.contact_logit is not None:
            bce = binary_cross_entropy_with_logits(enc.contact_logit, batch["contact"])
        else:
            bce = jnp.zeros((), jnp.float32)
        total = l_action + cfg.alpha * bce
        metrics = {"loss": total, "action_loss": l_action, "bce": bce,
                   "contact_prob_mean": jnp.mean(enc.contact_prob.astype(jnp.float32))}
        return total, (enc.state, metrics)

    def sample(self, params, state, cfg: PolicyConfig, obs, key):
        """Check ``obs`` on the host, then run the jitted encoder + 20-step DDIM (one compile per batch size)."""
        self._check_cfg(cfg)
        validate_batch(cfg, obs, training=False)
        return _sample_jit(self, params, state, cfg, {k: obs[k] for k in obs if k not in ("action", "contact")},
                           key)

    def sample_fn(self, cfg: PolicyConfig) -> Callable:
        """The pure ``(params, state, obs, key) -> (phi, actions)`` sampler, unjitted, for composing."""
        self._check_cfg(cfg)
        return functools.partial(_sample, self, cfg=cfg)


def host_device():
    """The first CPU device, or None when the CPU backend is not enabled (``JAX_PLATFORMS`` without cpu)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def on_host(fn: Callable, *args):
    """``fn(*args)`` (a jitted function) compiled and run on the host CPU, its outputs then placed on the
    default device; array arguments are moved to the host first.

    Initialization programs are hundreds of small random ops: XLA compiles them in ~18 s on a 2-core
    CPU, while the GPU compile of the same FoAR ``small`` train-state init took ~100 s on one NVIDIA
    H200. Running them on the host also makes a seed give the same params on every backend.
    """
    cpu = host_device()
    if cpu is None:  # no CPU backend in this process (e.g. JAX_PLATFORMS=cuda): compile where we are
        return fn(*args)
    args = [jax.device_put(a, cpu) if isinstance(a, jax.Array) else a for a in args]
    with jax.default_device(cpu):
        out = fn(*args)
    if jax.default_backend() == "cpu":
        return out
    return jax.device_put(out, jax.devices()[0])


@functools.partial(jax.jit, static_argnums=(0, 2))
def _init_jit(policy: Policy, key, cfg: PolicyConfig):
    # One compiled program instead of hundreds of eagerly dispatched random ops (each a compile), with
    # every weight drawn from one buffer (``init_random.pooled``): one random-bit generator instead of
    # hundreds, each of which XLA compiled separately. The buffer comes from an "rbg" key, whose
    # RngBitGenerator compiles faster than inlined threefry on the CPU. Same key -> same params.
    init_key = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
    return init_random.pooled(_init_modules, init_key, policy, cfg)


def _init_modules(key, policy: Policy, cfg: PolicyConfig):
    key_enc, key_head = jax.random.split(key)
    params, state = policy.init_encoder(key_enc, cfg)
    params = {**params, "action_head": init_action_head(key_head, cfg, policy.cond_dim(cfg))}
    return params, state


def _sample(policy: Policy, params, state, obs, key, *, cfg: PolicyConfig):
    compute = cast_floats(params, cfg.compute_dtype)
    enc = policy.encode(compute, state, cfg, obs, None, False)
    actions = sample_actions(compute["action_head"], cfg, enc.cond, key)
    return enc.contact_prob.astype(jnp.float32), actions


@functools.partial(jax.jit, static_argnums=(0, 3))
def _sample_jit(policy: Policy, params, state, cfg: PolicyConfig, obs, key):
    return _sample(policy, params, state, obs, key, cfg=cfg)
