"""The executed-target perturbations (``make_collector(contact_noise=..., contact_noise_xy=...,
approach_noise_xy=...)``): the Ornstein–Uhlenbeck step against its closed-form statistics, ``perturb``'s
phases and entries, and on wipe episodes that only contact work is perturbed, only what is executed (the TCP
follows the perturbed target) and never what is recorded before it, vertically or sideways."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import foarjax.sim as sim
from foarjax.collect.generate import DemoRequest
from foarjax.sim.rollout import (CONTACT_NOISE_TAU_S, PERTURBATIONS, collect_expert_episodes, contact_noise_step,
                                 keys_from_seeds, make_collector, perturb, zero_perturbations)
from foarjax.sim.scene import CONTROL_DT

STEPS = 70  # the default wipe expert starts its contact work at step ~50


def test_ou_step_has_the_stationary_std_and_the_autocorrelation():
    std, chains, length = 0.003, 4000, 40
    keys = jax.random.split(jax.random.PRNGKey(11), length)
    delta = jnp.asarray(np.random.default_rng(0).normal(size=chains) * std, jnp.float32)  # stationary start
    trace = [delta]
    for key in keys:
        delta = contact_noise_step(delta, key, std)
        trace.append(delta)
    trace = np.asarray(jnp.stack(trace), np.float64)  # (length + 1, chains)
    assert trace.std() == pytest.approx(std, rel=0.03)
    a = np.exp(-CONTROL_DT / CONTACT_NOISE_TAU_S)
    lag1 = np.mean(trace[1:] * trace[:-1]) / np.mean(trace[:-1] ** 2)
    assert lag1 == pytest.approx(a, abs=0.01)
    lag5 = np.mean(trace[5:] * trace[:-5]) / np.mean(trace[:-5] ** 2)
    assert lag5 == pytest.approx(a ** 5, abs=0.02)


@pytest.mark.parametrize("name, phase, moved", [("contact_noise", 1, [2]), ("contact_noise_xy", 1, [0, 1]),
                                                 ("approach_noise_xy", 0, [0, 1])])
def test_perturb_moves_its_entries_in_its_phase_only(name, phase, moved):
    stds = {n: 0.0 for n, *_ in PERTURBATIONS}
    stds[name] = 0.004
    target = jnp.arange(10, dtype=jnp.float32)
    deltas = zero_perturbations()
    key = jax.random.PRNGKey(4)
    for other in {0, 1, 2} - {phase}:  # outside its phase: nothing moves and the process restarts at 0
        executed, out = perturb(target, deltas, stds, jnp.int32(other), key, 3)
        np.testing.assert_array_equal(executed, target)
        assert all(float(jnp.abs(d).max()) == 0.0 for d in out)
    executed, out = perturb(target, deltas, stds, jnp.int32(phase), key, 3)
    changed = np.flatnonzero(np.asarray(executed) != np.asarray(target)).tolist()
    assert changed == moved
    i = [n for n, *_ in PERTURBATIONS].index(name)
    np.testing.assert_allclose(np.asarray(executed)[moved] - np.asarray(target)[moved], np.atleast_1d(out[i]), atol=1e-6)
    # each process has its own stream: the same key and step give another process other numbers
    if name != "contact_noise_xy":
        stds2 = dict(stds, **{name: 0.0}, contact_noise_xy=0.004)
        _, out2 = perturb(target, deltas, stds2, jnp.int32(1), key, 3)
        assert not np.allclose(np.atleast_1d(out2[1])[:1], np.atleast_1d(out[i])[:1])


@pytest.fixture(scope="module")
def pair():
    task = sim.make("wipe")
    keys = keys_from_seeds([2, 5])
    clean = collect_expert_episodes(task, keys, collector=make_collector(task, render=False, steps=STEPS))
    noisy = collect_expert_episodes(task, keys, collector=make_collector(task, render=False, steps=STEPS,
                                                                         contact_noise=0.004))
    sideways = collect_expert_episodes(task, keys, collector=make_collector(task, render=False, steps=STEPS,
                                                                            contact_noise_xy=0.004))
    approach = collect_expert_episodes(task, keys, collector=make_collector(task, render=False, steps=20,
                                                                            approach_noise_xy=0.004))
    return clean, noisy, sideways, approach


@pytest.mark.slow  # four compilations of the wipe collector (~4 min on a 2-core CPU)
def test_only_contact_work_is_perturbed(pair):
    clean, noisy, sideways, _ = pair
    for e in range(2):
        phase = clean["phase"][e]
        assert (phase == 1).any(), "the episode should reach contact work within STEPS"
        first = int(np.argmax(phase == 1))
        # up to and including the first contact-work step, everything recorded is identical
        for name in ("action", "ee_pos", "state", "phase"):
            np.testing.assert_array_equal(noisy[name][e, :first + 1], clean[name][e, :first + 1])
        # afterwards the TCP no longer follows the clean run: the executed target moved along world z
        z_gap = np.abs(noisy["ee_pos"][e, first + 2:, 2] - clean["ee_pos"][e, first + 2:, 2])
        assert z_gap.max() > 5e-4
        # ... and sideways it follows the same path (the perturbation is vertical)
        xy_gap = np.abs(noisy["ee_pos"][e, first + 2:, :2] - clean["ee_pos"][e, first + 2:, :2])
        assert xy_gap.max() < 0.5 * z_gap.max() + 1e-4
        # the sideways perturbation: the same up to contact work, then the TCP leaves the path in x and y
        for name in ("action", "ee_pos", "state", "phase"):
            np.testing.assert_array_equal(sideways[name][e, :first + 1], clean[name][e, :first + 1])
        side_gap = np.abs(sideways["ee_pos"][e, first + 2:, :2] - clean["ee_pos"][e, first + 2:, :2])
        assert side_gap[:, 0].max() > 5e-4 and side_gap[:, 1].max() > 5e-4
        # what is recorded is the expert's own path, not the perturbed target: the default expert's wiping
        # targets run along its path in time, so while both runs do contact work they are the clean run's
        both = np.array((clean["phase"][e] == 1) & (sideways["phase"][e] == 1))
        both[:first + 1] = False
        assert both.sum() >= 5
        np.testing.assert_allclose(sideways["action"][e, both], clean["action"][e, both], atol=1e-5)


def test_bad_contact_noise_gets_one_line():
    with pytest.raises(ValueError, match="contact_noise must be >= 0"):
        make_collector(sim.make("wipe"), render=False, steps=2, contact_noise=-1.0)
    with pytest.raises(ValueError, match="between 0 and 20 mm"):
        DemoRequest(contact_noise=0.05).checked()
    with pytest.raises(ValueError, match="contact_noise_xy must be >= 0"):
        make_collector(sim.make("wipe"), render=False, steps=2, contact_noise_xy=-1.0)
    with pytest.raises(ValueError, match="--contact-noise-xy-mm must be between 0 and 20 mm"):
        DemoRequest(contact_noise_xy=0.05).checked()
    with pytest.raises(ValueError, match="approach_noise_xy must be >= 0"):
        make_collector(sim.make("wipe"), render=False, steps=2, approach_noise_xy=-1.0)
    with pytest.raises(ValueError, match="--approach-noise-xy-mm must be between 0 and 20 mm"):
        DemoRequest(approach_noise_xy=0.05).checked()


@pytest.mark.slow  # shares the four compilations above
def test_the_approach_is_perturbed_sideways_and_the_plan_recorded(pair):
    """With approach_noise_xy the TCP leaves the clean run's way to the handle in x and y from the first step,
    while the recorded targets stay the expert's plan (the clean run's, over the approach's first steps)."""
    clean, _, _, approach = pair
    for e in range(2):
        assert (clean["phase"][e, :20] == 0).all()
        np.testing.assert_array_equal(approach["state"][e, 0], clean["state"][e, 0])
        gap = np.abs(approach["ee_pos"][e, 2:20, :2] - clean["ee_pos"][e, 2:20, :2])
        assert gap[:, 0].max() > 5e-4 and gap[:, 1].max() > 5e-4
        assert np.abs(approach["ee_pos"][e, 2:20, 2] - clean["ee_pos"][e, 2:20, 2]).max() < 0.5 * gap.max()
        np.testing.assert_allclose(approach["action"][e, :10], clean["action"][e, :10], atol=1e-5)
