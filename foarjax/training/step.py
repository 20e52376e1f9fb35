"""One pure, jittable training step: loss + gradients, optional clipping, AdamW, warmup+cosine, optional EMA.

    state = init_train_state(policy, policy_cfg, train_cfg)
    step_fn = jax.jit(make_train_step(policy, policy_cfg, train_cfg), donate_argnums=0)
    state, metrics = step_fn(state, batch)

Nothing here places data on devices: data parallelism is a sharding of ``state`` and ``batch`` chosen
by the caller (the step is written for the global batch, so XLA inserts the gradient all-reduce).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from foarjax.nn.sparse import overflowing_levels
from foarjax.training import optim
from foarjax.training.flat import FlatTree, as_tree
from foarjax.policy import Policy, PolicyConfig, required_obs_keys
from foarjax.policy.core import on_host


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimizer and schedule (the authors' values by default). ``clip_grad_norm`` None = no clipping;
    ``ema`` keeps Diffusion Policy's power-schedule EMA of the params (power 0.75, max 0.9999).
    ``flat_update``: the state keeps params, AdamW moments and EMA as flat buffers (``training.flat``), so
    clipping, AdamW and EMA are a few kernels instead of ~10 per parameter array; checkpoints store trees
    either way. The tree layout's values to float32 rounding, not bit for bit: XLA compiles another program
    (docs/decisions/training.md; tests/test_flat_update.py)."""

    lr: float = 3e-4
    beta1: float = 0.95
    beta2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 1e-6
    warmup_steps: int = 2000
    total_steps: int = 100_000
    batch_size: int = 240
    clip_grad_norm: Optional[float] = None
    ema: bool = False
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 233
    flat_update: bool = False

    def __post_init__(self):
        if self.lr <= 0 or self.total_steps < 1 or self.batch_size < 1 or self.warmup_steps < 0:
            raise ValueError("TrainConfig: need lr > 0, total_steps >= 1, batch_size >= 1, warmup_steps >= 0")
        if self.clip_grad_norm is not None and self.clip_grad_norm <= 0:
            raise ValueError(f"TrainConfig: clip_grad_norm must be positive or None, got {self.clip_grad_norm}")


class TrainState(NamedTuple):
    """params (float32 dict), model_state (BatchNorm stats), opt_state (AdamWState), ema_params (like
    params, or None without EMA), step (int32 scalar, optimizer steps done), rng (PRNG key). With
    ``TrainConfig.flat_update`` params, the moments and ema_params are ``FlatTree``s; ``tree_layout``
    gives the dicts back (``policy.loss(tree_layout(state).params, ...)``)."""

    params: Any
    model_state: Any
    opt_state: optim.AdamWState
    ema_params: Any
    step: jax.Array
    rng: jax.Array


def init_train_state(policy: Policy, policy_cfg: PolicyConfig, train_cfg: TrainConfig,
                     key: jax.Array | None = None) -> TrainState:
    """Fresh params and optimizer state; ``key`` defaults to PRNGKey(train_cfg.seed)."""
    key = jax.random.PRNGKey(train_cfg.seed) if key is None else key
    key_init, key_rng = jax.random.split(key)
    params, model_state = policy.init(key_init, policy_cfg)
    ema_params = jax.tree_util.tree_map(jnp.copy, params) if train_cfg.ema else None
    state = TrainState(params=params, model_state=model_state, opt_state=optim.adamw_init(params),
                       ema_params=ema_params, step=jnp.zeros((), jnp.int32), rng=key_rng)
    return flat_layout(state) if train_cfg.flat_update else state


def is_flat(state: TrainState) -> bool:
    """Whether ``state`` is in the flat layout (``TrainConfig.flat_update``)."""
    return isinstance(state.params, FlatTree)


def flat_layout(state: TrainState) -> TrainState:
    """``state`` with params, moments and EMA as FlatTrees of the params' layout (unchanged if flat)."""
    if is_flat(state):
        return state
    params = FlatTree.of(state.params)

    def flat(tree):  # the params' layout, so tree_map pairs every buffer with the params'
        return None if tree is None else FlatTree(FlatTree.of(tree).buffer, params.layout)

    opt = state.opt_state._replace(mu=flat(state.opt_state.mu), nu=flat(state.opt_state.nu))
    return state._replace(params=params, opt_state=opt, ema_params=flat(state.ema_params))


def tree_layout(state: TrainState) -> TrainState:
    """``state`` with params, moments and EMA as trees again (what checkpoints store); exact."""
    if not is_flat(state):
        return state
    opt = state.opt_state._replace(mu=state.opt_state.mu.tree(jnp.float32), nu=state.opt_state.nu.tree(jnp.float32))
    return state._replace(params=state.params.tree(), opt_state=opt,
                          ema_params=None if state.ema_params is None else state.ema_params.tree())


def init_train_state_on_host(policy: Policy, policy_cfg: PolicyConfig, train_cfg: TrainConfig) -> TrainState:
    """``init_train_state`` as one program compiled and run on the host CPU, then placed on the default
    device (``policy.core.on_host``: seconds where the GPU compile took ~100 s; same values on every
    backend). Place the result with ``parallel.put_replicated`` for data parallelism."""
    return on_host(jax.jit(lambda: init_train_state(policy, policy_cfg, train_cfg)))


def make_train_step(policy: Policy, policy_cfg: PolicyConfig, train_cfg: TrainConfig
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """-> ``train_step(state, batch) -> (state, metrics)``; pure, to be wrapped in ``jax.jit``.

    metrics: the policy's (loss, action_loss, bce, contact_prob_mean) plus lr and grad_norm (before
    clipping), float32 scalars, and for a policy that reads a point cloud ``sparse_overflow_metrics``.
    ``train_step(state, batch, schedule)`` with ``schedule`` an int32 (2,) array [warm-up steps, total
    steps] (``schedule_array``) takes the schedule's length as data instead of ``train_cfg``'s constants,
    so it can change without a recompilation (``foarjax.training.fit``).
    """
    def loss_fn(params, model_state, batch, key):  # params a dict or a FlatTree: gradients come alike
        return policy.loss(as_tree(params), model_state, policy_cfg, batch, key, train=True)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    reads_cloud = "cloud_xyz" in required_obs_keys(policy_cfg)

    def train_step(state: TrainState, batch: dict, schedule: jax.Array | None = None) -> tuple[TrainState, dict]:
        rng, key = jax.random.split(state.rng)
        (_, (model_state, metrics)), grads = grad_fn(state.params, state.model_state, batch, key)
        if train_cfg.clip_grad_norm is not None:
            grads, grad_norm = optim.clip_by_global_norm(grads, train_cfg.clip_grad_norm)
        else:
            grad_norm = optim.global_norm(grads)
        warmup, total = ((train_cfg.warmup_steps, train_cfg.total_steps) if schedule is None
                         else (schedule[0], schedule[1]))
        lr = optim.warmup_cosine(state.step, train_cfg.lr, warmup, total)
        with jax.named_scope("optimizer"):  # names the update in device profiles
            params, opt_state = optim.adamw_update(grads, state.opt_state, state.params, lr, b1=train_cfg.beta1,
                                                   b2=train_cfg.beta2, eps=train_cfg.eps,
                                                   weight_decay=train_cfg.weight_decay)
        ema_params = state.ema_params
        if train_cfg.ema:
            with jax.named_scope("ema"):
                ema = optim.ema_update(optim.EMAState(state.ema_params, state.step), params,
                                       power=train_cfg.ema_power, max_value=train_cfg.ema_max_decay)
            ema_params = ema.params
        new_state = TrainState(params=params, model_state=model_state, opt_state=opt_state, ema_params=ema_params,
                               step=state.step + 1, rng=rng)
        overflow = sparse_overflow_metrics(policy_cfg, batch) if reads_cloud else {}
        return new_state, {**metrics, "lr": lr, "grad_norm": grad_norm, **overflow}

    return train_step


def sparse_overflow_metrics(policy_cfg: PolicyConfig, batch: dict) -> dict:
    """Whether this batch's clouds overflowed the sparse encoder's static capacities (the overflowing level
    is thinned: the encoder sees a sparser scene than it was sized for). float32 scalars, computed on the
    device (no host round trip): sparse_overflow, the number of levels thinned (0: everything fit);
    sparse_overflow_levels, their bitmask (bit i: the level of stride ``point_encoder.strides[i]``,
    ``foarjax.nn.sparse.overflow_strides`` decodes it)."""
    with jax.named_scope("sparse_overflow"):
        bits = overflowing_levels(policy_cfg.point_encoder, batch["cloud_xyz"].astype(jnp.float32),
                                  batch["cloud_mask"])
    return {"sparse_overflow": jax.lax.population_count(bits).astype(jnp.float32),
            "sparse_overflow_levels": bits.astype(jnp.float32)}


def schedule_array(train_cfg: TrainConfig) -> jax.Array:
    """int32 (2,) [warmup_steps, total_steps]: the schedule argument of ``make_train_step``'s step."""
    return jnp.asarray([train_cfg.warmup_steps, train_cfg.total_steps], jnp.int32)
