"""Reactive control (Algorithm 1): each branch by hand, and a closed loop against a line-by-line
plain-Python transcription of the algorithm."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.control.ensemble import EnsembleConfig
from foarjax.control.reactive import (ReactiveConfig, control_tick, init_controller, on_inference,
                                      reset_controller, should_infer)

H, D = 20, 10


def _inputs(batch, rng, phi, force_norm=0.0, torque_norm=0.0):
    chunk = rng.normal(size=(batch, H, D)).astype(np.float32)
    force = np.zeros((batch, 3), np.float32)
    force[:, 2] = force_norm
    torque = np.zeros((batch, 3), np.float32)
    torque[:, 0] = torque_norm
    tcp = rng.normal(size=(batch, 3)).astype(np.float32)
    return (jnp.asarray(np.broadcast_to(np.float32(phi), (batch,))), jnp.asarray(chunk), jnp.asarray(force),
            jnp.asarray(torque), jnp.asarray(tcp))


def _expected_shift(chunk, tcp, eps=0.006, future_steps=5):
    d = chunk[:future_steps, :3].astype(np.float64).mean(axis=0) - tcp
    return eps * d / np.linalg.norm(d)


def test_non_contact_branch_uses_plain_buffer_unshifted():
    rng = np.random.default_rng(1)
    phi, chunk, force, torque, tcp = _inputs(1, rng, phi=0.5)
    ctrl = on_inference(init_controller(ReactiveConfig(), 1), phi, chunk, force, torque, tcp)
    assert not bool(ctrl.use_contact[0]) and not bool(ctrl.shifted[0])
    assert not bool(ctrl.contact.filled.any()) and bool(ctrl.noncontact.filled.any())
    action, valid, _ = control_tick(ctrl)
    assert bool(valid[0])
    np.testing.assert_allclose(np.asarray(action[0]), np.asarray(chunk[0, 0]), rtol=1e-6)


def test_weak_contact_shifts_whole_chunk_by_epsilon_towards_prediction():
    rng = np.random.default_rng(2)
    phi, chunk, force, torque, tcp = _inputs(1, rng, phi=0.95, force_norm=3.0, torque_norm=1.0)
    ctrl = on_inference(init_controller(ReactiveConfig(), 1), phi, chunk, force, torque, tcp)
    assert bool(ctrl.use_contact[0]) and bool(ctrl.shifted[0])
    assert not bool(ctrl.noncontact.filled.any())
    shift = _expected_shift(np.asarray(chunk[0]), np.asarray(tcp[0]))
    np.testing.assert_allclose(np.linalg.norm(shift), 0.006, rtol=1e-9)
    stored = np.asarray(ctrl.contact.chunks[0, 0])  # clock 0 -> slot 0
    np.testing.assert_allclose(stored[:, :3], np.asarray(chunk[0, :, :3]) + shift, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(stored[:, 3:], np.asarray(chunk[0, :, 3:]))
    action, valid, _ = control_tick(ctrl)
    assert bool(valid[0])
    np.testing.assert_allclose(np.asarray(action[0]), stored[0], rtol=1e-6)


@pytest.mark.parametrize("force_norm, torque_norm", [(8.0, 0.0), (12.0, 0.0), (0.0, 5.0), (0.0, 7.0)])
def test_strong_contact_goes_to_contact_buffer_unshifted(force_norm, torque_norm):
    # Thresholds are strict: |F| < 8 and |tau| < 5 are "weak"; equal counts as enough force.
    rng = np.random.default_rng(3)
    phi, chunk, force, torque, tcp = _inputs(1, rng, phi=0.9, force_norm=force_norm, torque_norm=torque_norm)
    ctrl = on_inference(init_controller(ReactiveConfig(), 1), phi, chunk, force, torque, tcp)
    assert bool(ctrl.use_contact[0]) and not bool(ctrl.shifted[0])  # phi == delta_phi is contact
    np.testing.assert_array_equal(np.asarray(ctrl.contact.chunks[0, 0]), np.asarray(chunk[0]))


def test_zero_direction_gives_no_nan_and_no_shift():
    chunk = np.zeros((1, H, D), np.float32)
    chunk[0, :, :3] = [0.1, 0.2, 0.3]
    tcp = jnp.asarray([[0.1, 0.2, 0.3]], jnp.float32)
    zeros = jnp.zeros((1, 3), jnp.float32)
    ctrl = on_inference(init_controller(ReactiveConfig(), 1), jnp.ones((1,)), jnp.asarray(chunk), zeros, zeros, tcp)
    stored = np.asarray(ctrl.contact.chunks[0, 0])
    assert np.all(np.isfinite(stored))
    np.testing.assert_allclose(stored, chunk[0], atol=1e-7)


def test_batched_envs_take_different_branches_in_one_call():
    rng = np.random.default_rng(4)
    chunk = jnp.asarray(rng.normal(size=(4, H, D)).astype(np.float32))
    tcp = jnp.asarray(rng.normal(size=(4, 3)).astype(np.float32))
    phi = jnp.asarray([0.1, 0.99, 0.99, 0.99], jnp.float32)
    force = jnp.asarray([[0, 0, 1.0], [0, 0, 1.0], [0, 0, 20.0], [0, 0, 1.0]], jnp.float32)
    torque = jnp.asarray([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 6.0, 0]], jnp.float32)
    ctrl = jax.jit(on_inference)(init_controller(ReactiveConfig(), 4), phi, chunk, force, torque, tcp)
    np.testing.assert_array_equal(np.asarray(ctrl.use_contact), [False, True, True, True])
    np.testing.assert_array_equal(np.asarray(ctrl.shifted), [False, True, False, False])
    action, valid, ctrl = jax.jit(control_tick)(ctrl)
    assert bool(valid.all())
    want = np.asarray(chunk[:, 0]).copy()
    want[1, :3] += _expected_shift(np.asarray(chunk[1]), np.asarray(tcp[1]))
    np.testing.assert_allclose(np.asarray(action), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(ctrl.noncontact.clock), np.asarray(ctrl.contact.clock))


def test_infer_mask_leaves_other_envs_untouched():
    rng = np.random.default_rng(5)
    phi, chunk, force, torque, tcp = _inputs(2, rng, phi=0.95)
    ctrl = on_inference(init_controller(ReactiveConfig(), 2), phi, chunk, force, torque, tcp,
                        jnp.array([True, False]))
    np.testing.assert_array_equal(np.asarray(ctrl.use_contact), [True, False])
    np.testing.assert_array_equal(np.asarray(ctrl.phi), np.float32([0.95, 0.0]))
    _, valid, _ = control_tick(ctrl)
    np.testing.assert_array_equal(np.asarray(valid), [True, False])


@pytest.mark.parametrize("mode, force_norm, want_contact, want_shift", [
    ("no_reactive", 0.0, False, False),   # phi = 0.99 ignored: always the plain buffer, never shifted
    ("force_phi_one", 0.0, True, True),   # phi = 0.1 overridden to 1: weak force -> shift
    ("detect", 0.0, False, False),        # no force now -> phi = 0
    ("detect", 9.0, True, False),         # force detected -> phi = 1, enough force -> no shift
])
def test_modes(mode, force_norm, want_contact, want_shift):
    rng = np.random.default_rng(6)
    phi_in = 0.99 if mode == "no_reactive" else 0.1
    phi, chunk, force, torque, tcp = _inputs(1, rng, phi=phi_in, force_norm=force_norm)
    ctrl = on_inference(init_controller(ReactiveConfig(mode=mode), 1), phi, chunk, force, torque, tcp)
    assert bool(ctrl.use_contact[0]) == want_contact
    assert bool(ctrl.shifted[0]) == want_shift
    if mode != "no_reactive":
        assert float(ctrl.phi[0]) == float(want_contact)


def test_should_infer():
    cfg = ReactiveConfig(inference_every=8)
    np.testing.assert_array_equal(np.asarray(should_infer(cfg, jnp.arange(17))),
                                  [t % 8 == 0 for t in range(17)])


class _OracleBuffer:
    """Authors' EnsembleBuffer semantics ("act"): get() always advances the clock."""

    def __init__(self, k):
        self.k, self.timestep, self.proposals = k, 0, {}

    def add(self, chunk):
        for i, action in enumerate(chunk):
            self.proposals.setdefault(self.timestep + i, []).append((self.timestep, action))

    def get(self):
        t, self.timestep = self.timestep, self.timestep + 1
        entries = self.proposals.pop(t, [])
        if not entries:
            return None
        w = np.array([np.exp(-self.k * (t - s)) for s, _ in entries])
        return (np.stack([a for _, a in entries]) * (w / w.sum())[:, None]).sum(axis=0)


def _algorithm1(cfg, phis, chunks, forces, torques, tcps, steps):
    """Algorithm 1 transcribed for one environment; inference inputs indexed by inference count."""
    contact_k = cfg.ensemble.k if cfg.contact_k is None else cfg.contact_k
    buffer, contact_buffer, phi, out = _OracleBuffer(cfg.ensemble.k), _OracleBuffer(contact_k), 0.0, []
    for t in range(steps):
        if t % cfg.inference_every == 0:
            i = t // cfg.inference_every
            phi, a = phis[i], chunks[i].astype(np.float64).copy()
            if phi < cfg.phi_threshold:
                buffer.add(a)
            else:
                if np.linalg.norm(forces[i]) < cfg.force_threshold and np.linalg.norm(torques[i]) < cfg.torque_threshold:
                    d = a[:cfg.future_steps, :3].mean(axis=0) - tcps[i]
                    a[:, :3] += cfg.epsilon * d / np.linalg.norm(d)
                contact_buffer.add(a)
        free, touch = buffer.get(), contact_buffer.get()  # both every tick: lockstep clocks
        out.append(free if phi < cfg.phi_threshold else touch)
    return out


@pytest.mark.parametrize("period, contact_k", [(3, None), (7, None), (2, 2.0), (2, -0.3)])
def test_closed_loop_matches_algorithm_1_transcription(period, contact_k):
    # Period 3 < horizon 5: chunks overlap, so the ensemble weights matter (a large k exposes them).
    # Period 7 > horizon 5: the last steps of each period are uncovered (hold still).
    # contact_k: the contact buffer's own decay, the free-motion buffer keeping k = 0.5.
    cfg = ReactiveConfig(inference_every=period, ensemble=EnsembleConfig(horizon=5, action_dim=4, k=0.5),
                         contact_k=contact_k)
    batch, steps = 4, 22
    n_inf = (steps + cfg.inference_every - 1) // cfg.inference_every
    rng = np.random.default_rng(7)
    phis = rng.choice([0.2, 0.95], size=(n_inf, batch)).astype(np.float32)
    chunks = rng.normal(size=(n_inf, batch, 5, 4)).astype(np.float32)
    forces = (rng.normal(size=(n_inf, batch, 3)) * 6).astype(np.float32)
    torques = (rng.normal(size=(n_inf, batch, 3)) * 3).astype(np.float32)
    tcps = rng.normal(size=(n_inf, batch, 3)).astype(np.float32)

    def loop(ctrl):
        def body(ctrl, t):
            i = t // cfg.inference_every
            inputs = [jnp.asarray(x)[i] for x in (phis, chunks, forces, torques, tcps)]
            inferred = on_inference(ctrl, *inputs)
            ctrl = jax.tree_util.tree_map(lambda a, b: jnp.where(should_infer(cfg, t), a, b), inferred, ctrl)
            action, valid, ctrl = control_tick(ctrl)
            return ctrl, (action, valid)
        return jax.lax.scan(body, ctrl, jnp.arange(steps))

    ctrl, (actions, valids) = jax.jit(loop)(init_controller(cfg, batch))
    np.testing.assert_array_equal(np.asarray(ctrl.noncontact.clock), steps)
    np.testing.assert_array_equal(np.asarray(ctrl.contact.clock), steps)
    saw_empty = False
    for b in range(batch):
        want = _algorithm1(cfg, phis[:, b], chunks[:, b], forces[:, b], torques[:, b], tcps[:, b], steps)
        for t, w in enumerate(want):
            assert bool(valids[t, b]) == (w is not None), (b, t)
            saw_empty |= w is None
            if w is not None:
                np.testing.assert_allclose(np.asarray(actions[t, b]), w, rtol=1e-5, atol=1e-6)
    assert saw_empty == (period > 5)


def test_reset_and_bad_inputs():
    rng = np.random.default_rng(8)
    phi, chunk, force, torque, tcp = _inputs(2, rng, phi=0.95)
    ctrl = on_inference(init_controller(ReactiveConfig(), 2), phi, chunk, force, torque, tcp)
    ctrl = reset_controller(ctrl, jnp.array([True, False]))
    np.testing.assert_array_equal(np.asarray(ctrl.use_contact), [False, True])
    _, valid, _ = control_tick(ctrl)
    np.testing.assert_array_equal(np.asarray(valid), [False, True])
    with pytest.raises(ValueError, match="chunk"):
        on_inference(ctrl, phi, chunk[:, :5], force, torque, tcp)
    with pytest.raises(ValueError, match="force"):
        on_inference(ctrl, phi, chunk, force[:, :2], torque, tcp)
    with pytest.raises(ValueError, match="unknown mode"):
        ReactiveConfig(mode="always")
    with pytest.raises(ValueError, match="future_steps"):
        dataclasses.replace(ReactiveConfig(), future_steps=30)
    with pytest.raises(ValueError, match="EnsembleConfig.k must be a finite number"):
        ReactiveConfig(contact_k=float("nan"))
    with pytest.raises(ValueError, match="epsilon must be >= 0"):
        ReactiveConfig(epsilon=-0.001)
    cfg = ReactiveConfig(contact_k=0.3)
    assert cfg.contact_ensemble == EnsembleConfig(k=0.3) and ReactiveConfig().contact_ensemble == EnsembleConfig()
    ctrl = init_controller(cfg, 2)
    assert ctrl.contact.cfg.k == 0.3 and ctrl.noncontact.cfg.k == 0.01
