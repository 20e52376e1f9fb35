"""The tasks' privileged state observation: layout, values against the MJX state, no grasp-offset leak."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax import sim
from foarjax.sim.tasks.base import pool_cells
from numpy_reference import quat_to_matrix as quat_to_matrix_np


@pytest.fixture(scope="module", params=["wipe", "peel", "chop"])
def task_and_state(request):
    task = sim.make(request.param)
    return task, jax.jit(task.reset)(jax.random.PRNGKey(7))


def _parts(task, vector):
    out, start = {}, 0
    for name, size in task.state_layout():
        out[name] = np.asarray(vector[start:start + size])
        start += size
    assert start == vector.shape[0] == task.state_dim
    return out


def test_layout_matches_the_mjx_state(task_and_state):
    task, state = task_and_state
    parts = _parts(task, np.asarray(task.observe_state(state)))
    data = state.data
    np.testing.assert_allclose(parts["tcp_pos"], np.asarray(data.site_xpos[task.robot.tcp_site]), atol=1e-6)
    tcp_rot = np.asarray(data.site_xmat[task.robot.tcp_site]).reshape(3, 3)
    np.testing.assert_allclose(parts["tcp_rot6d"], tcp_rot[:2].reshape(-1), atol=1e-6)  # the rotation's first two rows
    qpos = np.asarray(data.qpos)
    width = qpos[task.robot.qpos_adr[6]] + qpos[task.robot.qpos_adr[7]]
    np.testing.assert_allclose(parts["gripper_width"], [width], atol=1e-6)
    tool = qpos[task.tool_qpos_adr:task.tool_qpos_adr + 7]
    np.testing.assert_allclose(parts["tool_pos_at_reset"], tool[:3], atol=1e-6)
    np.testing.assert_allclose(parts["tool_rot6d_at_reset"], quat_to_matrix_np(tool[3:])[:2].reshape(-1), atol=1e-6)
    np.testing.assert_allclose(parts["object_pos"], np.asarray(data.mocap_pos).reshape(-1), atol=1e-6)
    objects = [quat_to_matrix_np(q)[:2].reshape(-1) for q in np.asarray(data.mocap_quat)]
    np.testing.assert_allclose(parts["object_rot6d"], np.concatenate(objects), atol=1e-6)
    tcp = np.asarray(data.site_xpos[task.robot.tcp_site], np.float64)
    np.testing.assert_allclose(parts["tcp_in_tool_at_reset"], quat_to_matrix_np(tool[3:]).T @ (tcp - tool[:3]), atol=1e-5)
    in_objects = [quat_to_matrix_np(q).T @ (tcp - p) for p, q in zip(np.asarray(data.mocap_pos), np.asarray(data.mocap_quat))]
    np.testing.assert_allclose(parts["tcp_in_objects"], np.concatenate(in_objects), atol=1e-5)
    assert parts["object_pos"].size == 3 * task.mj_model.nmocap > 0
    np.testing.assert_allclose(parts["coarse_progress"], np.asarray(task.coarse_progress(state)), atol=0)


def test_state_hides_where_the_tool_sits_in_the_hand(task_and_state):
    """Moving the tool and changing the grasp weld's offset (what a grasp at another height does) leaves the
    state unchanged: only the tool's pose at reset is in it."""
    task, state = task_and_state
    before = np.asarray(task.observe_state(state))
    data = state.data
    adr = task.tool_qpos_adr
    qpos = data.qpos.at[adr:adr + 3].add(jnp.array([0.03, -0.02, 0.05]))
    qpos = qpos.at[adr + 3:adr + 7].set(jnp.array([0.9, 0.1, 0.3, 0.2]) / jnp.linalg.norm(jnp.array([0.9, 0.1, 0.3, 0.2])))
    xpos = data.xpos.at[task.tool_body].add(0.04)
    info = dict(state.info, grasp_active=jnp.ones((), bool), grasp_pos=jnp.array([0.0, 0.01, 0.07]),
                grasp_quat=jnp.array([0.0, 1.0, 0.0, 0.0]))
    moved = state.replace(data=data.replace(qpos=qpos, xpos=xpos), info=info)
    np.testing.assert_array_equal(np.asarray(task.observe_state(moved)), before)
    # the TCP's own pose is in it: moving the TCP site changes the state
    tcp = data.site_xpos.at[task.robot.tcp_site].add(0.01)
    assert not np.array_equal(np.asarray(task.observe_state(state.replace(data=data.replace(site_xpos=tcp)))), before)


def test_pool_cells_against_numpy():
    rng = np.random.default_rng(3)
    grid = rng.random((16, 10)) < 0.4
    want = grid.reshape(4, 4, 2, 5).mean(axis=(1, 3)).reshape(-1)
    np.testing.assert_allclose(np.asarray(pool_cells(jnp.asarray(grid), (4, 2))), want, atol=1e-7)
    strip = rng.random(40) < 0.5
    np.testing.assert_allclose(np.asarray(pool_cells(jnp.asarray(strip), (8,))), strip.reshape(8, 5).mean(1), atol=1e-7)
    with pytest.raises(ValueError, match="equal blocks"):
        pool_cells(jnp.asarray(strip), (7,))


def test_wipe_coarse_progress_follows_the_ink():
    task = sim.make("wipe")
    state = jax.jit(task.reset)(jax.random.PRNGKey(1))
    ink = np.asarray(state.task["ink"])
    np.testing.assert_allclose(np.asarray(task.coarse_progress(state)),
                               ink.reshape(4, 4, 2, 5).mean(axis=(1, 3)).reshape(-1), atol=1e-7)
    cleared = state.replace(task=dict(state.task, ink=jnp.zeros_like(state.task["ink"])))
    np.testing.assert_array_equal(np.asarray(task.coarse_progress(cleared)), np.zeros(8))


def test_wipe_progress_blocks_and_any_pool_against_numpy():
    """progress_blocks (4, 5) with progress_pool "any": one entry per 4 x 2 cells, 1.0 where any cell is inked,
    on a fresh random ink grid and on a grid with a single inked cell; the state grows to match."""
    task = sim.make("wipe", progress_blocks=(4, 5), progress_pool="any")
    state = jax.jit(task.reset)(jax.random.PRNGKey(2))
    grid = np.random.default_rng(11).random((16, 10)) < 0.15
    one = np.zeros((16, 10), bool)
    one[13, 9] = True  # the far corner: block (3, 4), the last entry
    for ink in (grid, one):
        inked = state.replace(task=dict(state.task, ink=jnp.asarray(ink)))
        want = ink.reshape(4, 4, 5, 2).any(axis=(1, 3)).reshape(-1).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(task.coarse_progress(inked)), want)
    assert np.asarray(task.coarse_progress(inked))[-1] == 1.0 and np.asarray(task.coarse_progress(inked))[:-1].sum() == 0
    assert dict(task.state_layout())["coarse_progress"] == 20
    assert task.state_dim == sim.make("wipe").state_dim + 12
    mean = sim.make("wipe", progress_blocks=(4, 5))  # the default pool: the inked fraction of each block
    np.testing.assert_allclose(np.asarray(mean.coarse_progress(state.replace(task=dict(state.task, ink=jnp.asarray(grid))))),
                               grid.reshape(4, 4, 5, 2).mean(axis=(1, 3)).reshape(-1), atol=1e-7)


@pytest.mark.parametrize("overrides, message", [({"progress_blocks": (4, 3)}, "must split the ink grid"),
                                                ({"progress_blocks": (0, 5)}, "must split the ink grid"),
                                                ({"progress_pool": "max"}, "must be 'mean' or 'any'")])
def test_wipe_bad_progress_config_is_one_clear_error(overrides, message):
    with pytest.raises(ValueError, match=message):
        sim.make("wipe", **overrides)
