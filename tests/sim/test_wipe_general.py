"""wipe_general: when the disturbances fire and what they do, and how the expert answers them (a wiped board
written on again, a moved board, the put-down spot, new ink while carrying the eraser away)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import foarjax.sim as sim
from foarjax.common.geometry import euler_to_matrix, quat_to_matrix
from foarjax.sim.camera import CameraConfig
from foarjax.sim.experts import wipe as expert
from foarjax.sim.experts import wipe_geometry
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds
from foarjax.sim.tasks.base import State

TINY_CAMERA = CameraConfig(width=8, height=6)


def _disturbed_state(task, seed, ink_left: int):
    """State after reset with ``ink_left`` of the ink cells still inked (the others wiped)."""
    data, task_state, target = task.reset_task(jax.random.PRNGKey(seed), mjx.make_data(task.mjx_model))
    ink = task_state["ink"] & (jnp.cumsum(task_state["ink"].reshape(-1)).reshape(task_state["ink"].shape) <= ink_left)
    return State(data=data, task=dict(task_state, ink=ink), ft_window=jnp.zeros((10, 6)), ft_quat=jnp.zeros((10, 4)),
                 ft_bias=jnp.zeros(6), key=jax.random.PRNGKey(0), step=jnp.zeros((), jnp.int32), prev_target=target,
                 metrics={}, info={})


def test_the_disturbance_fires_once_the_board_is_wiped():
    """The trigger is the wiping progress (the task state), whatever the time; it fires once."""
    task = sim.make("wipe_general", camera=TINY_CAMERA, disturbance="rewrite+move", move_duration_s=0.2)
    before = jax.jit(task.before_physics)
    total = int(np.asarray(task.reset_task(jax.random.PRNGKey(4), mjx.make_data(task.mjx_model))[1]["ink"]).sum())
    left = int(np.floor((1 - task.cfg.disturb_erased_fraction) * total))  # just wiped enough
    inked = before(_disturbed_state(task, 4, left + 1).replace(step=jnp.int32(40)))
    assert int(inked.task["disturbed_at"]) == -1  # not wiped enough yet: nothing happens
    state = _disturbed_state(task, 4, left)
    pos0 = np.asarray(state.task["board_pos0"])
    rot0 = np.asarray(quat_to_matrix(state.task["board_quat0"]))
    offset = rot0[:, :2] @ np.asarray(state.task["move_offset"])
    fired = before(state.replace(step=jnp.int32(40)))
    assert int(fired.task["disturbed_at"]) == 40
    new_ink = np.asarray(fired.task["ink"]) & ~np.asarray(state.task["ink"])
    assert new_ink.sum() > 0 and np.all(np.asarray(fired.task["ink_ever"])[new_ink])
    np.testing.assert_allclose(np.asarray(fired.data.mocap_pos[task.board_mocap]), pos0 + offset / 2, atol=1e-6)
    wiped = fired.replace(task=dict(fired.task, ink=jnp.zeros_like(fired.task["ink"])), step=jnp.int32(41))
    done = before(wiped)
    assert int(done.task["disturbed_at"]) == 40 and not bool(jnp.any(done.task["ink"]))  # rewriting happens once
    np.testing.assert_allclose(np.asarray(done.data.mocap_pos[task.board_mocap]), pos0 + offset, atol=1e-6)
    # the move slides the board in its own plane: the normal is unchanged
    quat = np.asarray(done.data.mocap_quat[task.board_mocap])
    w, x, y, z = quat
    normal = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(normal, rot0[:, 2], atol=1e-5)


def test_the_disturbance_fires_at_the_fallback_time_if_the_board_is_never_wiped():
    task = sim.make("wipe_general", camera=TINY_CAMERA, disturbance="move", disturb_time_s=0.3)
    state = _disturbed_state(task, 4, 10 ** 6)  # nothing wiped
    assert int(task.before_physics(state.replace(step=jnp.int32(2))).task["disturbed_at"]) == -1
    assert int(task.before_physics(state.replace(step=jnp.int32(3))).task["disturbed_at"]) == 3
    plain = sim.make("wipe_general", camera=TINY_CAMERA)
    calm = _disturbed_state(plain, 4, 0)
    assert int(plain.before_physics(calm.replace(step=jnp.int32(50))).task["disturbed_at"]) == -1


def test_the_put_down_spot_keeps_clear_of_the_board():
    """A board moved over the put-down spot pushes the spot away from it, by the fewest steps that clear it."""
    task = sim.make("wipe_general", camera=TINY_CAMERA)
    cfg = expert.ExpertConfig()
    board_rot = np.asarray(euler_to_matrix(jnp.array([0.4, -0.3, 0.2])))
    board_pos = jnp.array([0.5, -0.06, 0.1])
    es = {"place_pos": jnp.array([0.5, -0.18]), "place_yaw": jnp.float32(0.3)}
    gap = lambda xy: float(wipe_geometry.board_footprint_gap(task, board_pos, jnp.asarray(board_rot), jnp.asarray(xy)[None],
                                                       es["place_yaw"])[0])
    assert gap(es["place_pos"]) < 0  # the tilted board overhangs the chosen spot
    spot = np.asarray(wipe_geometry.place_spot(task, es, board_pos, jnp.asarray(board_rot), cfg))
    assert gap(spot) >= cfg.place_margin and gap(spot - np.array([0.0, -cfg.place_shift])) < cfg.place_margin
    assert spot[1] < -0.18 and abs(spot[0] - 0.5) < 1e-6  # straight away from the board's centre
    far = {"place_pos": jnp.array([0.5, -0.4]), "place_yaw": jnp.float32(0.3)}
    np.testing.assert_array_equal(np.asarray(wipe_geometry.place_spot(task, far, board_pos, jnp.asarray(board_rot), cfg)),
                                  np.asarray(far["place_pos"]))
    # a point of the board's footprint (a bottom corner projected on the table) lies inside any overlapping pad
    corner = np.asarray(board_pos) + board_rot @ np.array([0.16, -0.11, -0.008])
    assert gap(corner[:2]) < 0


@pytest.fixture(scope="module")
def rewritten_and_moved():
    """wipe_general with rewrite+move, expert episodes of seeds 0 (failed before the wiping-progress trigger: the
    new ink came after the expert had finished), 25 (the board's near edge is raised, see below) and 118 (it
    stopped on the moved board at put-down before)."""
    task = sim.make("wipe_general", camera=TINY_CAMERA, disturbance="rewrite+move")
    return task, collect_expert_episodes(task, keys_from_seeds([0, 25, 118]), render=False)


def test_rewrite_and_move_come_after_wiping_and_the_expert_wipes_the_new_ink(rewritten_and_moved):
    task, episodes = rewritten_and_moved
    progress = np.asarray(episodes["progress"])
    for row in progress:
        wiped = int(np.argmax(row >= task.cfg.disturb_erased_fraction))  # first step that ends wiped
        assert row[wiped] >= task.cfg.disturb_erased_fraction
        assert row[wiped + 1] < row[wiped] - 0.2  # the rewrite at the next step
        assert row[-1] >= task.cfg.full_threshold  # and the expert wiped it
    assert np.all(np.asarray(episodes["success"]))
    assert not np.any(np.asarray(episodes["metric_protective_stop"]))


def test_the_expert_carries_the_eraser_over_a_raised_board_edge(rewritten_and_moved):
    """Seed 25: the board's near edge is raised (normal (-0.34, 0.33, 0.88)); carried in at the old fixed lift
    height, the tilted pad struck that edge at 31 N and tripped the protective stop before wiping. The
    disturbances come after wiping, so they do not change the carry-in."""
    task, episodes = rewritten_and_moved
    assert float(episodes["metric_max_pad_force"][1]) < task.cfg.protective_stop_force
    assert bool(episodes["success"][1])


@pytest.fixture(scope="module")
def carrying_away():
    """wipe_general after reset, the expert's state, and its decision step jitted once for both subphases."""
    task = sim.make("wipe_general", camera=TINY_CAMERA)
    state = jax.jit(task.reset)(jax.random.PRNGKey(3))
    es = expert.init_expert(jax.random.PRNGKey(4), task, state)
    decide = jax.jit(lambda es, task_state: expert.expert_action(task, es, state.replace(task=task_state))[1])
    return state, es, decide


@pytest.mark.parametrize("subphase", ["LIFT_BOARD", "ABOVE_PLACE"])
def test_new_ink_while_carrying_the_eraser_away_sends_the_expert_back(carrying_away, subphase):
    """Just off the board the expert descends again where it left off; on the put-down side it lifts first.
    Without new ink it carries on."""
    state, es, decide = carrying_away
    sub = getattr(expert, subphase)
    wiped = dict(state.task, ink=jnp.zeros_like(state.task["ink"]))
    es = dict(es, subphase=jnp.int32(expert.DESCEND_BOARD), ink_count=jnp.int32(0), depth=-es["press"],
              path_s=jnp.float32(0.3))
    pressing = decide(es, wiped)["target"]  # the target on the board, 0.3 m along the path
    es = dict(es, subphase=jnp.int32(sub), target=pressing)
    calm = decide(es, wiped)
    assert int(calm["subphase"]) == sub and not bool(calm["rewritten"])
    back = decide(es, state.task)  # the reset's ink: new ink on a wiped board
    assert int(back["subphase"]) == (expert.DESCEND_BOARD if sub == expert.LIFT_BOARD else expert.LIFT)
    assert float(back["path_s"]) == pytest.approx(0.3)  # it goes on from where it left off
    assert bool(back["pass_erased"]) and not bool(back["rewritten"])


def test_disturbance_names_have_one_source():
    """``wipe.DISTURBANCES`` is the config's choice list; aliases resolve and unknown names are refused."""
    import typing

    from foarjax.sim.tasks import wipe

    hints = typing.get_type_hints(wipe.WipeConfig)
    assert typing.get_args(hints["disturbance"]) == wipe.DISTURBANCES
    assert wipe.disturbance_name("both") == "rewrite+move" == wipe.disturbance_name("rewrite+move")
    with pytest.raises(ValueError, match="unknown disturbance 'wind'; choose one of none, rewrite, move"):
        wipe.disturbance_name("wind")
    with pytest.raises(ValueError, match="WipeConfig.disturbance: unknown 'wind'"):
        sim.make("wipe_general", disturbance="wind")


def test_the_commands_and_the_evaluation_read_the_same_disturbance_names():
    import typing

    from foarjax import demos, rollout
    from foarjax.collect import DemoRequest
    from foarjax.common.disturbances import DISTURBANCE_CHOICES, DISTURBANCES
    from foarjax.evaluation.closed_loop import EvalConfig

    assert typing.get_args(typing.get_type_hints(EvalConfig)["disturbance"]) == DISTURBANCES
    assert rollout.parse_args(["--ckpt", "run", "--disturbance", "both"]).disturbance == "rewrite+move"
    for name in DISTURBANCE_CHOICES:
        assert demos.parse_args(["--task", "wipe_general", "--disturbance", name]).disturbance == name
        DemoRequest(task="wipe_general", disturbance=name).checked()  # accepted
    with pytest.raises(ValueError, match="unknown disturbance 'wind'; choose one of none, rewrite, move"):
        DemoRequest(task="wipe_general", disturbance="wind").checked()
