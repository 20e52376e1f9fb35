"""FoAR's reactive control (paper Algorithm 1), batched over environments and jittable.

Per environment, every ``inference_every`` control steps the policy returns a contact probability φ
and a 20-step chunk (world/base frame, unnormalized: xyz m + 6-D rotation + width m):

- φ < δ_φ (non-contact phase): the chunk goes to the non-contact buffer;
- otherwise (contact phase): if the latest |F| < δ_f and |τ| < δ_τ the contact is too weak, so the whole
  chunk's positions are shifted by ε along d = mean(first T_f predicted positions) - current TCP
  position; the chunk goes to the contact buffer in both cases (the authors' issue #6 fix).

Every control tick pops *both* buffers so that their clocks stay in lockstep, and executes the action
of the buffer selected by the most recent φ. Ablation switches (``mode``): ``"no_reactive"`` always uses
the non-contact buffer and never shifts; ``"force_phi_one"`` sets φ := 1; ``"detect"`` replaces φ by
contact *detection* from the current F/T (1 if |F| >= δ_f or |τ| >= δ_τ) — then the shift never fires,
because detection already implies enough force.

Typical loop (inside one jitted ``lax.scan`` over t):

    ctrl = init_controller(cfg, batch)
    ...  if should_infer(cfg, t): ctrl = on_inference(ctrl, phi, chunk, force, torque, tcp_pos)
    action, valid, ctrl = control_tick(ctrl)      # valid False: hold still
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.checks import check_array
from foarjax.control.ensemble import EnsembleBuffer, EnsembleConfig, add_chunk, clear_buffer, init_buffer, pop_action

ReactiveMode = Literal["reactive", "no_reactive", "force_phi_one", "detect"]
_MODES = ("reactive", "no_reactive", "force_phi_one", "detect")


@dataclasses.dataclass(frozen=True)
class ReactiveConfig:
    """Algorithm 1's constants (paper and authors' evaluation script defaults).

    inference_every: N_inference, control steps between policy calls; phi_threshold: δ_φ;
    force_threshold: δ_f (N) and torque_threshold: δ_τ (N·m) on the latest raw F/T magnitudes;
    epsilon: ε, shift length (m); future_steps: T_f, predicted positions averaged for the direction;
    mode: "reactive" | "no_reactive" | "force_phi_one" | "detect"; ensemble: both buffers' config;
    contact_k: the contact buffer's own "act" decay (None: ``ensemble.k``, the authors' one ensemble), so
    that chunks sampled in contact can be trusted sooner than those of free motion.
    """

    inference_every: int = 8
    phi_threshold: float = 0.9
    force_threshold: float = 8.0
    torque_threshold: float = 5.0
    epsilon: float = 0.006
    future_steps: int = 5
    mode: ReactiveMode = "reactive"
    ensemble: EnsembleConfig = EnsembleConfig()
    contact_k: float | None = None

    @property
    def contact_ensemble(self) -> EnsembleConfig:
        """The contact buffer's config: ``ensemble`` with ``contact_k`` as its decay where set."""
        return self.ensemble if self.contact_k is None else dataclasses.replace(self.ensemble, k=self.contact_k)

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"ReactiveConfig.mode: unknown mode {self.mode!r}; known: {list(_MODES)}")
        if self.inference_every < 1:
            raise ValueError(f"ReactiveConfig.inference_every must be >= 1, got {self.inference_every}")
        if not 1 <= self.future_steps <= self.ensemble.horizon:
            raise ValueError(f"ReactiveConfig.future_steps must be in [1, {self.ensemble.horizon}], "
                             f"got {self.future_steps}")
        if self.ensemble.action_dim < 3:
            raise ValueError("ReactiveConfig.ensemble.action_dim must be >= 3 (xyz comes first)")
        if not self.epsilon >= 0.0:
            raise ValueError(f"ReactiveConfig.epsilon must be >= 0 (m), got {self.epsilon}")
        self.contact_ensemble  # an unusable contact_k is EnsembleConfig's error


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Controller:
    """Reactive-control state (a pytree; ``cfg`` is static).

    noncontact, contact: the two ensemble buffers (clocks always equal); phi: (B,) float32, the φ used
    at the latest inference (after the mode's override; 0 before the first); use_contact: (B,) bool,
    the latest φ selected the contact buffer; shifted: (B,) bool, the latest inference shifted its chunk.
    """

    noncontact: EnsembleBuffer
    contact: EnsembleBuffer
    phi: jnp.ndarray
    use_contact: jnp.ndarray
    shifted: jnp.ndarray
    cfg: ReactiveConfig = dataclasses.field(metadata=dict(static=True))


def init_controller(cfg: ReactiveConfig, batch: int) -> Controller:
    """Both buffers empty (Algorithm 1, lines 1-2), φ = 0 so the non-contact buffer is selected."""
    zeros = jnp.zeros((batch,), bool)
    return Controller(
        noncontact=init_buffer(cfg.ensemble, batch),
        contact=init_buffer(cfg.contact_ensemble, batch),
        phi=jnp.zeros((batch,), jnp.float32),
        use_contact=zeros,
        shifted=zeros,
        cfg=cfg,
    )


def reset_controller(ctrl: Controller, mask: jnp.ndarray) -> Controller:
    """Restart the environments selected by ``mask`` (B,) bool: buffers cleared, clocks and φ to 0."""
    return dataclasses.replace(
        ctrl,
        noncontact=clear_buffer(ctrl.noncontact, mask),
        contact=clear_buffer(ctrl.contact, mask),
        phi=jnp.where(mask, 0.0, ctrl.phi),
        use_contact=ctrl.use_contact & ~mask,
        shifted=ctrl.shifted & ~mask,
    )


def should_infer(cfg: ReactiveConfig, t: jnp.ndarray) -> jnp.ndarray:
    """Algorithm 1, line 4: True at control steps ``t`` (int, any shape) where the policy runs."""
    return jnp.asarray(t) % cfg.inference_every == 0


def shift_direction(chunk_xyz: jnp.ndarray, tcp_pos: jnp.ndarray, future_steps: int) -> jnp.ndarray:
    """Unit vector d/|d| with d = mean(chunk_xyz[:, :future_steps]) - tcp_pos; (B, 3), zero where d = 0."""
    d = jnp.mean(chunk_xyz[:, :future_steps], axis=1) - tcp_pos
    norm = jnp.linalg.norm(d, axis=-1, keepdims=True)
    # The double where keeps both the value and its gradient finite when the TCP sits exactly at the target.
    return jnp.where(norm > 0, d / jnp.where(norm > 0, norm, 1.0), 0.0)


def on_inference(ctrl: Controller, phi: jnp.ndarray, chunk: jnp.ndarray, force: jnp.ndarray,
                 torque: jnp.ndarray, tcp_pos: jnp.ndarray, mask: jnp.ndarray | None = None) -> Controller:
    """Algorithm 1, lines 5-17, for the environments where ``mask`` (B,) is True (all if None).

    phi: (B,) predicted future-contact probability; chunk: (B, T_a, D) world frame, unnormalized
    (xyz m first); force, torque: (B, 3) latest raw F/T (N, N·m; only magnitudes matter, so any frame);
    tcp_pos: (B, 3) current TCP position, same frame as the chunk (m).
    """
    cfg = ctrl.cfg
    batch = ctrl.phi.shape[0]
    check_array("on_inference phi", phi, (batch,), dtype_kind="f")
    check_array("on_inference chunk", chunk, (batch, cfg.ensemble.horizon, cfg.ensemble.action_dim),
                dtype_kind="f")
    for name, x in (("force", force), ("torque", torque), ("tcp_pos", tcp_pos)):
        check_array(f"on_inference {name}", x, (batch, 3), dtype_kind="f")
    mask = jnp.ones((batch,), bool) if mask is None else mask
    check_array("on_inference mask", mask, (batch,), dtype_kind="b")

    force_norm = jnp.linalg.norm(force, axis=-1)
    torque_norm = jnp.linalg.norm(torque, axis=-1)
    weak_contact = (force_norm < cfg.force_threshold) & (torque_norm < cfg.torque_threshold)
    phi = phi.astype(jnp.float32)
    if cfg.mode == "force_phi_one":
        phi = jnp.ones_like(phi)
    elif cfg.mode == "detect":
        phi = jnp.where(weak_contact, 0.0, 1.0)
    contact = phi >= cfg.phi_threshold
    if cfg.mode == "no_reactive":
        contact = jnp.zeros_like(contact)

    shift = contact & weak_contact
    chunk = chunk.astype(jnp.float32)
    step = cfg.epsilon * shift_direction(chunk[..., :3], tcp_pos, cfg.future_steps)
    shifted_xyz = chunk[..., :3] + jnp.where(shift[:, None, None], step[:, None, :], 0.0)
    chunk = jnp.concatenate([shifted_xyz, chunk[..., 3:]], axis=-1)
    return dataclasses.replace(
        ctrl,
        noncontact=add_chunk(ctrl.noncontact, chunk, mask & ~contact),
        contact=add_chunk(ctrl.contact, chunk, mask & contact),
        phi=jnp.where(mask, phi, ctrl.phi),
        use_contact=jnp.where(mask, contact, ctrl.use_contact),
        shifted=jnp.where(mask, shift, ctrl.shifted),
    )


def control_tick(ctrl: Controller) -> tuple[jnp.ndarray, jnp.ndarray, Controller]:
    """Algorithm 1, line 18: pop both buffers (lockstep clocks), return the selected buffer's action.

    Returns action (B, D) world frame, valid (B,) bool (False: no chunk covers this step, hold still)
    and the new controller.
    """
    action_free, valid_free, noncontact = pop_action(ctrl.noncontact)
    action_contact, valid_contact, contact = pop_action(ctrl.contact)
    use = ctrl.use_contact
    action = jnp.where(use[:, None], action_contact, action_free)
    valid = jnp.where(use, valid_contact, valid_free)
    return action, valid, dataclasses.replace(ctrl, noncontact=noncontact, contact=contact)
