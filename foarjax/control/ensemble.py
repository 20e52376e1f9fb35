"""Temporal-ensemble action buffer (FoAR/RISE ``EnsembleBuffer``), batched over environments.

A chunk added at clock ``s`` proposes actions for steps ``s, s+1, ..., s+horizon-1``. Every
``pop_action`` returns the combination of all stored proposals for the current step and advances the
clock by one. In ``"act"`` mode the proposal from a chunk added at ``s`` gets the weight
``exp(-k * (t - s))``, normalized over the chunks that cover step ``t``: *newer* chunks weigh more
(the authors' choice; ACT's original weights the oldest most). With k = 0.01 and ages < 20 the weights
lie in [0.83, 1], so it is almost a plain average. ``"new"``, ``"old"`` and ``"avg"`` are the ablations.

Storage is a ring of ``horizon`` chunk slots per environment, indexed by ``clock % horizon``: a chunk
added at ``s`` has expired by the time the slot comes round again (``s + horizon``), so with at most one
add per clock value nothing that still covers a future step is ever overwritten. A second add at the
same clock value replaces the first (the authors' deque would keep both; the controller never does it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.checks import check_array

EnsembleMode = Literal["act", "new", "old", "avg"]
_MODES = ("act", "new", "old", "avg")


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Static sizes of a temporal-ensemble buffer.

    horizon: chunk length T_a (steps at 10 Hz); action_dim: 10 (xyz + 6-D rotation + width);
    k: decay of the "act" weights per step of age; mode: "act" | "new" | "old" | "avg".
    """

    horizon: int = 20
    action_dim: int = 10
    k: float = 0.01
    mode: EnsembleMode = "act"

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"EnsembleConfig.mode: unknown mode {self.mode!r}; known: {list(_MODES)}")
        if self.horizon < 1 or self.action_dim < 1:
            raise ValueError(f"EnsembleConfig: horizon and action_dim must be >= 1, got {self.horizon}, "
                             f"{self.action_dim}")
        # exp(-k * age) for ages up to horizon - 1 must stay a float32 (a negative k weighs older chunks more)
        if not (math.isfinite(self.k) and -self.k * (self.horizon - 1) <= 80.0):
            raise ValueError(f"EnsembleConfig.k must be a finite number >= {-80.0 / max(self.horizon - 1, 1):.3g} "
                             f"for horizon {self.horizon} (the authors' 0.01), got {self.k}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnsembleBuffer:
    """Per-environment ring of chunks (a pytree; ``cfg`` is static).

    chunks: (B, H, H, D) float32, slot -> stored chunk; start: (B, H) int32, clock value at which the
    slot's chunk was added; filled: (B, H) bool, slot holds a chunk; clock: (B,) int32, the step the
    next ``pop_action`` returns.
    """

    chunks: jnp.ndarray
    start: jnp.ndarray
    filled: jnp.ndarray
    clock: jnp.ndarray
    cfg: EnsembleConfig = dataclasses.field(metadata=dict(static=True))


def init_buffer(cfg: EnsembleConfig, batch: int) -> EnsembleBuffer:
    """An empty buffer for ``batch`` environments with every clock at 0."""
    if batch < 1:
        raise ValueError(f"init_buffer: batch must be >= 1, got {batch}")
    h, d = cfg.horizon, cfg.action_dim
    return EnsembleBuffer(
        chunks=jnp.zeros((batch, h, h, d), jnp.float32),
        start=jnp.zeros((batch, h), jnp.int32),
        filled=jnp.zeros((batch, h), bool),
        clock=jnp.zeros((batch,), jnp.int32),
        cfg=cfg,
    )


def clear_buffer(buf: EnsembleBuffer, mask: jnp.ndarray | None = None) -> EnsembleBuffer:
    """Empty the buffers of the environments selected by ``mask`` (B,) bool (all if None), clocks to 0."""
    batch = buf.clock.shape[0]
    mask = jnp.ones((batch,), bool) if mask is None else mask
    check_array("clear_buffer mask", mask, (batch,), dtype_kind="b")
    return dataclasses.replace(
        buf,
        filled=buf.filled & ~mask[:, None],
        clock=jnp.where(mask, 0, buf.clock),
    )


def add_chunk(buf: EnsembleBuffer, chunk: jnp.ndarray, mask: jnp.ndarray | None = None) -> EnsembleBuffer:
    """Store ``chunk`` (B, H, D), whose first action is for the current clock, where ``mask`` (B,) is True."""
    cfg = buf.cfg
    batch = buf.clock.shape[0]
    check_array("add_chunk chunk", chunk, (batch, cfg.horizon, cfg.action_dim), dtype_kind="f")
    mask = jnp.ones((batch,), bool) if mask is None else mask
    check_array("add_chunk mask", mask, (batch,), dtype_kind="b")
    slot = jax.nn.one_hot(buf.clock % cfg.horizon, cfg.horizon, dtype=bool) & mask[:, None]  # (B, H)
    return dataclasses.replace(
        buf,
        chunks=jnp.where(slot[:, :, None, None], chunk.astype(jnp.float32)[:, None], buf.chunks),
        start=jnp.where(slot, buf.clock[:, None], buf.start),
        filled=buf.filled | slot,
    )


def pop_action(buf: EnsembleBuffer) -> tuple[jnp.ndarray, jnp.ndarray, EnsembleBuffer]:
    """Ensembled action for the current step, then advance the clock by one.

    Returns action (B, D) float32 (zeros where invalid), valid (B,) bool (False when no stored chunk
    covers this step: the robot should hold still) and the new buffer.
    """
    cfg = buf.cfg
    age = buf.clock[:, None] - buf.start  # (B, H) steps since each slot's chunk was added
    covers = buf.filled & (age >= 0) & (age < cfg.horizon)
    index = jnp.clip(age, 0, cfg.horizon - 1)
    proposals = jnp.take_along_axis(buf.chunks, index[:, :, None, None], axis=2)[:, :, 0]  # (B, H, D)
    if cfg.mode == "act":
        weights = jnp.where(covers, jnp.exp(-cfg.k * age.astype(jnp.float32)), 0.0)
    elif cfg.mode == "avg":
        weights = covers.astype(jnp.float32)
    else:
        # "new" keeps the most recent chunk (largest start), "old" the oldest; ties cannot occur because
        # covering chunks have distinct start clocks.
        key = buf.start if cfg.mode == "new" else -buf.start
        key = jnp.where(covers, key, jnp.iinfo(jnp.int32).min)
        weights = jax.nn.one_hot(jnp.argmax(key, axis=1), cfg.horizon) * covers
    total = jnp.sum(weights, axis=1, keepdims=True)
    valid = total[:, 0] > 0
    weights = weights / jnp.where(total > 0, total, 1.0)
    action = jnp.sum(weights[:, :, None] * proposals, axis=1)
    return action, valid, dataclasses.replace(buf, clock=buf.clock + 1)
