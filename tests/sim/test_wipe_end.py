"""When the wipe expert's wipe ends (``ExpertConfig.wipe_end``): "ink" leaves the board as soon as no ink is
left, wherever the pad is on its zigzag; "path" only at the end of a pass, so every pass covers the whole
zigzag."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import sim
from foarjax.sim.experts import wipe as wipe_expert
from foarjax.sim.experts import wipe_geometry


@pytest.fixture(scope="module")
def wiping():
    """A reset wipe scene and its F/T expert put mid-wipe: one expert step for given (path position, ink)."""
    task = sim.make("wipe")
    reset_key, expert_key = jax.random.split(jax.random.PRNGKey(3))
    state = jax.jit(task.reset)(reset_key)

    @jax.jit
    def step(path_fraction, ink):
        results = []
        for wipe_end in ("ink", "path"):
            cfg = wipe_expert.ExpertConfig(grasp_knowledge="ft", wipe_end=wipe_end)
            es = wipe_expert.init_expert(expert_key, task, state, cfg)
            length = wipe_geometry.zigzag_path(task, es, cfg)[1][-1]
            es = dict(es, subphase=jnp.asarray(wipe_expert.WIPE), path_s=path_fraction * length,
                      ink_count=jnp.sum(ink).astype(jnp.int32), pass_erased=jnp.asarray(True),
                      contact_found=jnp.asarray(True))
            moved = state.replace(task=dict(state.task, ink=ink))
            _, es, _ = wipe_expert.expert_action(task, es, moved, cfg)
            results.append((es["subphase"], es["path_s"] / length))
        return results

    return task, state, step


@pytest.mark.parametrize("path_fraction", [0.3, 0.7])
def test_with_no_ink_left_ink_ends_the_wipe_mid_pass_path_goes_on(wiping, path_fraction):
    task, state, step = wiping
    (ink_sub, _), (path_sub, path_pos) = step(path_fraction, jnp.zeros_like(state.task["ink"]))
    assert int(ink_sub) == wipe_expert.LIFT_BOARD
    assert int(path_sub) == wipe_expert.WIPE and float(path_pos) > path_fraction


def test_both_end_the_wipe_at_the_end_of_a_pass_with_no_ink_left(wiping):
    """Crossing the end of the zigzag with no ink left ends the wipe either way, at the pass's end."""
    task, state, step = wiping
    results = step(0.9999, jnp.zeros_like(state.task["ink"]))
    for sub, pos in results:
        assert int(sub) == wipe_expert.LIFT_BOARD
    np.testing.assert_allclose(float(results[1][1]), 1.0, atol=1e-5)


def test_ink_left_keeps_both_wiping(wiping):
    task, state, step = wiping
    for sub, pos in step(0.5, state.task["ink"]):
        assert int(sub) == wipe_expert.WIPE


def test_wipe_end_must_be_ink_or_path():
    with pytest.raises(ValueError, match="wipe_end must be 'ink' or 'path'"):
        wipe_expert.ExpertConfig(wipe_end="pass")
