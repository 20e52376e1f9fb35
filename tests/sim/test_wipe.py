"""Wipe task: ink-grid progress model against a numpy footprint reference, metrics, paint, protective stop.

wipe_general's disturbances and the expert's answers to them are in test_wipe_general.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import foarjax.sim as sim
from foarjax.sim.camera import CameraConfig
from foarjax.sim.robot import ctrl_from_target
from foarjax.common.geometry import euler_to_matrix, matrix_to_rotation_6d, quat_to_matrix
from foarjax.sim.tasks.base import State, hold_if_stopped, latch_protective_stop, protective_stop_fields
from expert_episode import expert_episode_fn
from numpy_reference import quat_to_matrix as quat_to_matrix_f64

TINY_CAMERA = CameraConfig(width=8, height=6)


@pytest.fixture(scope="module")
def task():
    return sim.make("wipe", camera=TINY_CAMERA)


def _state_with_eraser(task, key, rel):
    """State after reset's randomization with the eraser placed over the board (forward kinematics and
    constraint forces computed). rel = (x, y, yaw, height of the pad bottom above the board top)."""
    c = task.cfg
    data = mjx.make_data(task.mjx_model)
    data, task_state, target = task.reset_task(key, data)
    board_pos = data.mocap_pos[task.board_mocap]
    board_rot = quat_to_matrix(data.mocap_quat[task.board_mocap])
    yaw = rel[2]
    pad_rot = board_rot @ euler_to_matrix(jnp.stack([0.0, 0.0, yaw]))
    pad_bottom = board_pos + board_rot @ jnp.stack([rel[0], rel[1], c.board_half_size[2] + rel[3]])
    centre = pad_bottom + pad_rot[:, 2] * c.pad_half_size[2]
    board_yaw = jnp.arctan2(board_rot[1, 0], board_rot[0, 0]) + yaw
    quat = jnp.stack([jnp.cos(board_yaw / 2), 0.0, 0.0, jnp.sin(board_yaw / 2)])
    a = task.tool_qpos_adr
    robot_qpos = ctrl_from_target(task.robot_cfg, target)
    qpos = data.qpos.at[a:a + 7].set(jnp.concatenate([centre, quat])).at[jnp.array(task.robot.qpos_adr)].set(robot_qpos)
    data = mjx.forward(task.mjx_model, data.replace(qpos=qpos))
    state = State(data=data, task=task_state, ft_window=jnp.zeros((10, 6)), ft_quat=jnp.zeros((10, 4)),
                  ft_bias=jnp.zeros(6), key=key, step=jnp.zeros((), jnp.int32), prev_target=target, metrics={},
                  info={"grasp_active": jnp.zeros((), bool)})
    progress = task.update_progress(dict(task_state, ink=jnp.ones_like(task_state["ink"])), data)
    return state, progress, centre, pad_rot


@pytest.fixture(scope="module")
def placed(task):
    """fn(seed, x, y, yaw, height) -> (state, progress after one update with all cells inked, centre, pad_rot)."""
    fn = jax.jit(lambda key, rel: _state_with_eraser(task, key, rel))

    def run(seed, x, y, yaw, height):
        out = fn(jax.random.PRNGKey(seed), jnp.array([x, y, yaw, height], jnp.float32))
        return out[0], out[1], np.asarray(out[2], np.float64), np.asarray(out[3], np.float64)
    return run


def _under_pad_reference(task, state, centre, pad_rot):
    """numpy float64: which cell centres lie inside the pad footprint, and their distance to its edge."""
    c = task.cfg
    gx, gy = c.ink_grid
    hx, hy = c.ink_half_extent
    xs = (np.arange(gx) + 0.5) / gx * 2 * hx - hx
    ys = (np.arange(gy) + 0.5) / gy * 2 * hy - hy
    board_pos = np.asarray(state.data.xpos[task.board_body], np.float64)
    board_rot = np.asarray(state.data.xmat[task.board_body], np.float64)
    cells = np.stack(list(np.meshgrid(xs, ys, indexing="ij")) + [np.full((gx, gy), c.board_half_size[2])], -1)
    local = (cells @ board_rot.T + board_pos - centre) @ pad_rot
    margin = np.minimum(c.pad_half_size[0] - np.abs(local[..., 0]), c.pad_half_size[1] - np.abs(local[..., 1]))
    return margin >= 0, np.abs(margin)


def test_pressed_pad_erases_exactly_the_cells_under_it(task, placed):
    rng = np.random.default_rng(10)
    for seed in range(2):
        x, y, yaw = rng.uniform(-0.08, 0.08), rng.uniform(-0.04, 0.04), rng.uniform(-0.5, 0.5)
        state, progress, centre, pad_rot = placed(seed, x, y, yaw, -0.002)
        under, margin = _under_pad_reference(task, state, centre, pad_rot)
        assert under.sum() >= 8  # the pad covers several cells
        erased = ~np.asarray(progress["ink"])
        clear = margin > 1e-4  # cells exactly on the footprint's edge may go either way in float32
        np.testing.assert_array_equal(erased[clear], under[clear])
        assert float(progress["max_pad_force"]) > task.cfg.erase_force_threshold


def test_hovering_pad_erases_nothing(task, placed):
    state, progress, centre, pad_rot = placed(0, 0.01, -0.02, 0.3, 0.01)
    assert bool(np.all(np.asarray(progress["ink"])))
    assert float(progress["max_pad_force"]) == 0.0
    # under the footprint but too far from the face: no erasing even with force
    assert not bool(jnp.any(task.erase_mask(state.data, jnp.float32(50.0))))


def test_erasing_needs_force_above_the_threshold(task, placed):
    state, progress, centre, pad_rot = placed(1, -0.03, 0.02, -0.2, -0.002)
    under, margin = _under_pad_reference(task, state, centre, pad_rot)
    threshold = task.cfg.erase_force_threshold
    assert not bool(jnp.any(task.erase_mask(state.data, jnp.float32(threshold - 0.1))))
    mask = np.asarray(task.erase_mask(state.data, jnp.float32(threshold + 0.1)))
    np.testing.assert_array_equal(mask[margin > 1e-4], under[margin > 1e-4])


def test_reset_randomizes_board_eraser_and_ink(task):
    reset_task = jax.jit(lambda key: task.reset_task(key, mjx.make_data(task.mjx_model)))
    outs = [reset_task(jax.random.PRNGKey(i)) for i in range(3)]
    boards = {tuple(np.round(np.asarray(d.mocap_pos[task.board_mocap]), 6)) for d, _, _ in outs}
    assert len(boards) == 3
    a = task.tool_qpos_adr
    for data, task_state, _ in outs:
        assert float(data.qpos[a + 2]) == pytest.approx(task.cfg.pad_half_size[2])  # resting on the table
        assert int(np.asarray(task_state["ink"]).sum()) > 0
    again = reset_task(jax.random.PRNGKey(0))
    for x, y in zip(jax.tree_util.tree_leaves(outs[0]), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("erased, score", [(0.97, 1.0), (0.5, 0.5), (0.04, 0.0)])
def test_score_thresholds(task, placed, erased, score):
    state = placed(0, 0.0, 0.0, 0.0, 0.05)[0]
    ink_ever = jnp.ones(task.cfg.ink_grid, bool)
    n = int(round((1 - erased) * ink_ever.size))
    ink = jnp.arange(ink_ever.size).reshape(ink_ever.shape) < n
    metrics = task.task_metrics(state.replace(task=dict(state.task, ink=ink, ink_ever=ink_ever)))
    assert float(metrics["erased_fraction"]) == pytest.approx(1 - n / ink_ever.size)
    assert float(metrics["score"]) == score


def test_paint_marks_inked_cells_only(task, placed):
    state = placed(2, 0.0, 0.0, 0.0, 0.05)[0]
    board_pos, board_rot = state.data.xpos[task.board_body], state.data.xmat[task.board_body]
    points = task.cell_centres.reshape(-1, 3) @ board_rot.T + board_pos
    ink = np.asarray(state.task["ink"]).reshape(-1)
    base = jnp.full(points.shape, 0.9)
    ids = jnp.full(points.shape[:1], task.board_geom)
    painted = np.asarray(task.paint(state, points, ids, base))
    np.testing.assert_allclose(painted[ink], np.tile([0.05, 0.1, 0.45], (ink.sum(), 1)), atol=1e-6)
    expected_plain = np.clip(0.9 * np.asarray(state.task["colour_scale"][0]), 0, 1)
    np.testing.assert_allclose(painted[~ink], np.tile(expected_plain, ((~ink).sum(), 1)), atol=1e-6)


def test_protective_stop_latches_once_and_holds_the_pose_of_that_moment(task, placed):
    state, progress, _, _ = placed(3, 0.02, 0.0, 0.1, -0.002)
    assert not bool(progress["stopped"])  # a normal press (a few N) does not stop the arm
    assert 0.0 < float(progress["max_pad_force"]) < task.cfg.protective_stop_force
    limit, site = task.cfg.protective_stop_force, task.robot.tcp_site
    data = state.data
    fields = protective_stop_fields()
    below = latch_protective_stop(fields, jnp.float32(limit - 1.0), limit, data, site)
    assert not bool(below["stopped"])
    tripped = latch_protective_stop(fields, jnp.float32(limit + 1.0), limit, data, site)
    pose = np.concatenate([np.asarray(data.site_xpos[site]),
                           np.asarray(matrix_to_rotation_6d(data.site_xmat[site])), [0.0]])
    assert bool(tripped["stopped"])
    np.testing.assert_allclose(np.asarray(tripped["stop_target"]), pose, atol=1e-6)
    # later over-limit samples at another pose do not move the latched target
    moved = data.replace(site_xpos=data.site_xpos + 0.1)
    again = latch_protective_stop(tripped, jnp.float32(limit + 9.0), limit, moved, site)
    np.testing.assert_array_equal(np.asarray(again["stop_target"]), np.asarray(tripped["stop_target"]))
    action = jnp.arange(10.0)
    np.testing.assert_array_equal(np.asarray(hold_if_stopped(below, action)), np.asarray(action))
    np.testing.assert_array_equal(np.asarray(hold_if_stopped(tripped, action)), np.asarray(tripped["stop_target"]))


@pytest.fixture(scope="module")
def reset_state(task):
    return jax.jit(task.reset)(jax.random.PRNGKey(5))


def test_a_protective_stop_costs_success_not_the_ink_already_wiped(task, reset_state):
    state = reset_state  # the eraser rests on the table, not held: with grasped_once it counts as put down
    erased_all = dict(state.task, ink=jnp.zeros(task.cfg.ink_grid, bool), ink_ever=jnp.ones(task.cfg.ink_grid, bool),
                      grasped_once=jnp.ones((), bool))
    placed_ok = task.task_metrics(state.replace(task=erased_all))
    stopped = task.task_metrics(state.replace(task=dict(erased_all, stopped=jnp.ones((), bool))))
    assert float(placed_ok["score"]) == float(stopped["score"]) == 1.0
    assert float(placed_ok["protective_stop"]) == 0.0 and float(placed_ok["success"]) == 1.0
    assert float(stopped["protective_stop"]) == 1.0 and float(stopped["success"]) == 0.0


def test_after_a_protective_stop_the_arm_ignores_its_commands(task, reset_state):
    state = reset_state
    here = task.tcp_target_of(state)
    stopped = state.replace(task=dict(state.task, stopped=jnp.ones((), bool), stop_target=here))
    away = here.at[:3].add(jnp.array([0.1, -0.1, 0.05]))
    after = jax.jit(task.step)(stopped, away)
    moved = np.linalg.norm(np.asarray(task.tcp_target_of(after)[:3] - here[:3]))
    assert moved < 5e-3, moved


def test_bad_names_and_options_raise():
    with pytest.raises(ValueError, match="unknown task"):
        sim.make("sweep")
    with pytest.raises(ValueError, match="episode_step"):
        sim.make("wipe", episode_step=3)
    with pytest.raises(ValueError, match="wipe_general"):
        sim.make("wipe", disturbance="move")
    assert dataclasses.replace(sim.make("wipe_general").cfg).general


def test_reach_error_moves_the_grasp_point_by_the_drawn_error_in_the_eraser_frame(task, reset_state):
    from foarjax.sim.experts import wipe as wipe_expert

    half = (0.02, 0.01, 0.005)
    exact = wipe_expert.init_expert(jax.random.PRNGKey(3), task, reset_state, wipe_expert.ExpertConfig())
    errors, points = [], []
    for seed in range(6):
        es = wipe_expert.init_expert(jax.random.PRNGKey(seed), task, reset_state,
                                     wipe_expert.ExpertConfig(reach_error=half))
        errors.append(np.asarray(es["grasp_error"]))
        points.append(np.asarray(es["grasp_point"]))
        base = wipe_expert.init_expert(jax.random.PRNGKey(seed), task, reset_state, wipe_expert.ExpertConfig())
        rot = np.asarray(reset_state.data.xmat[task.tool_body], np.float64)
        want = np.asarray(base["grasp_point"], np.float64) + rot @ errors[-1].astype(np.float64)
        np.testing.assert_allclose(points[-1], want, atol=1e-6)
        # the rest of the episode's variation is the same draw
        assert int(es["grasp_kind"]) == int(base["grasp_kind"])
        assert float(es["free_speed"]) == float(base["free_speed"])
    errors = np.stack(errors)
    assert np.all(np.abs(errors) <= np.asarray(half) + 1e-7)
    assert np.all(errors.std(axis=0) > 0)  # drawn per episode on every axis
    np.testing.assert_array_equal(np.asarray(exact["grasp_error"]), np.zeros(3))  # demonstrations: no error


def test_grasp_height_diagnostic_is_the_fingertip_height_above_the_pad_bottom(task, reset_state):
    assert np.isnan(float(task.episode_diagnostics(reset_state)["grasp_height"]))  # nothing grasped yet
    pz, depth = task.cfg.pad_half_size[2], task.robot_cfg.tcp_depth
    for height in (0.068, 0.054, 0.040):  # the experts' top, middle and bottom grasps, held straight
        info = dict(reset_state.info, grasp_pos=jnp.array([0.0, 0.0, -depth - (height - pz)]),
                    grasp_quat=jnp.array([1.0, 0.0, 0.0, 0.0]))
        got = float(task.episode_diagnostics(reset_state.replace(info=info))["grasp_height"])
        np.testing.assert_allclose(got, height, atol=1e-6)
    rng = np.random.default_rng(11)  # a tilted, shifted grasp against a float64 reference
    pos, quat = rng.normal(0.0, 0.03, 3) + [0.0, 0.0, -0.15], rng.normal(size=4) * [1.0, 0.2, 0.2, 1.0]
    quat /= np.linalg.norm(quat)
    info = dict(reset_state.info, grasp_pos=jnp.asarray(pos, jnp.float32), grasp_quat=jnp.asarray(quat, jnp.float32))
    pad_bottom = pos + quat_to_matrix_f64(quat) @ [0.0, 0.0, -pz]
    got = float(task.episode_diagnostics(reset_state.replace(info=info))["grasp_height"])
    np.testing.assert_allclose(got, -depth - pad_bottom[2], atol=1e-6)


@pytest.mark.slow  # 100 control steps of the wipe expert for 3 episodes (~30-50 s on 2 CPU cores)
def test_grasp_height_diagnostic_reads_back_the_experts_planned_grasp_in_simulation(task):
    from foarjax.sim.experts import wipe as wipe_expert

    episode = expert_episode_fn(task, wipe_expert, wipe_expert.ExpertConfig(), 100)

    def reach_and_grasp(key):
        state, expert_state, _ = episode(key)
        return (task.episode_diagnostics(state)["grasp_height"], expert_state["grasp_height"],
                expert_state["grasp_kind"], state.task["grasped_once"])

    keys = jax.vmap(jax.random.PRNGKey)(jnp.array([0, 1, 4]))  # a middle, a bottom and a top grasp
    measured, planned, kind, grasped = (np.asarray(x) for x in jax.jit(jax.vmap(reach_and_grasp))(keys))
    assert sorted(kind.tolist()) == [0, 1, 2] and grasped.all()
    np.testing.assert_allclose(measured, planned, atol=1e-3)  # the closed grasp is where the expert aimed
