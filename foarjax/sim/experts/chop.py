"""Scripted chopping expert: take the knife from its rack, chop the pepper ``planned_cuts`` times, hang it back.

The same waypoint machine as the peeling expert (``foarjax.sim.experts.peel``) with a loop over the cuts:
above each cut position the blade slices down through the pepper onto the board, holds, and lifts.
Human-like variation: grasp height top / middle / bottom / off-centre, grasp yaw error, speeds, cut
spacing jitter, pressing depth. ``grasp_knowledge``:

- ``"true"``: knows the actual knife pose in the gripper and presses ``press_depth`` below the board;
- ``"nominal"``: assumes the nominal middle grasp (as vision would): with the knife grasped high the
  blade stops above the board, grasped low it drives into the board until the protective stop;
- ``"ft"``: assumes the nominal grasp, slices down until the tared, noisy wrist force rises above the
  cutting resistance (the board), then holds and lifts.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.geometry import move_towards
from foarjax.common.sampling import uniform
from foarjax.sim.experts.peel import (down_action, nominal_tool_pose, sample_grasp, sensed_force_world,
                                      tcp_for_tool_point, tool_yaw_in_gripper, yaw_matrix)
from foarjax.sim.scene import CONTROL_DT
from foarjax.sim.tasks.chop import blade_edge_in_tool

Vec2 = tuple[float, float]

PRE_GRASP, DESCEND, CLOSE, LIFT, TRANSIT, CUT_DOWN, HOLD, CUT_UP, NEXT, RETURN, LOWER, RELEASE, RETREAT, DONE = range(14)
STAGE_PHASE = (0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 3)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Expert knobs. Ranges (low, high) are sampled uniformly per episode; m, m/s, N, deg."""

    grasp_knowledge: Literal["true", "nominal", "ft"] = "true"
    grasp_height_jitter: float = 0.004
    off_centre_shift: Vec2 = (0.006, 0.010)
    grasp_yaw_error_deg: float = 4.0
    press_depth: Vec2 = (0.004, 0.007)  # commanded edge depth below the board top
    slice_speed: Vec2 = (0.02, 0.035)
    transit_speed: Vec2 = (0.15, 0.25)
    approach_speed: float = 0.08
    cut_jitter: float = 0.004  # +- on the evenly spaced cut positions
    hover: float = 0.015  # edge height above the pepper's top between cuts
    lift: float = 0.12
    hold_steps: int = 2
    # F/T variant
    probe_depth: float = 0.04  # how far below the nominal board height the slice may go
    board_force: float = 18.0  # sensed force that means the blade is on the board (above the resistance)

    def __post_init__(self):
        if self.grasp_knowledge not in ("true", "nominal", "ft"):
            raise ValueError(f"grasp_knowledge must be 'true', 'nominal' or 'ft', got {self.grasp_knowledge!r}")


def default_expert_config() -> ExpertConfig:
    return ExpertConfig()


def init_expert(key, task, state, cfg: ExpertConfig) -> dict:
    """Per-episode expert state (a dict pytree) for ``state`` right after ``task.reset``."""
    c = task.cfg
    keys = jax.random.split(key, 8)
    tool_pos, tool_quat = nominal_tool_pose(task)
    hang_pos, hang_quat = task.rack_pose(state.data)
    rack_yaw = 2.0 * jnp.arctan2(hang_quat[3], hang_quat[0])
    grasp = sample_grasp(keys[0], cfg)
    grasp_pos = (hang_pos + jnp.array([0.0, 0.0, 1.0]) * grasp["grasp_height"]
                 + yaw_matrix(rack_yaw)[:, 0] * grasp["grasp_shift"])
    n, half = c.planned_cuts, c.progress.pepper_half_length
    even = -half + (jnp.arange(n) + 1.0) * (2 * half / (n + 1))
    direction = jnp.where(jax.random.bernoulli(keys[1]), 1.0, -1.0)
    cuts = direction * (even + cfg.cut_jitter * jax.random.uniform(keys[2], (n,), minval=-1.0, maxval=1.0))
    return dict(
        grasp,
        stage=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32), cut_index=jnp.zeros((), jnp.int32),
        pos=state.prev_target[:3], yaw=jnp.zeros(()), width=state.prev_target[9],
        grasp_tcp=grasp_pos, grasp_yaw=rack_yaw + grasp["grasp_yaw_error"],
        tool_pos=tool_pos, tool_quat=tool_quat, tare=jnp.zeros(3), key=keys[3], cuts=cuts,
        press_depth=uniform(keys[4], cfg.press_depth), slice_speed=uniform(keys[5], cfg.slice_speed),
        transit_speed=uniform(keys[6], cfg.transit_speed),
    )


def expert_action(task, expert_state: dict, state, cfg: ExpertConfig):
    """-> (action (10,) world TCP target, new expert state, phase () int32)."""
    e = expert_state
    c = task.cfg
    key, k_ft = jax.random.split(e["key"])
    up = jnp.array([0.0, 0.0, 1.0])
    data = state.data
    centre, axis = data.xpos[task.pepper_body], data.xmat[task.pepper_body][:, 0]
    board_top = task.board_top(data)
    chop_yaw = jnp.arctan2(axis[1], axis[0]) - jnp.pi / 2 - tool_yaw_in_gripper(e["tool_quat"])
    edge = blade_edge_in_tool(c)
    s = e["cuts"][e["cut_index"]]

    def tcp_edge_at(height):
        point = centre + axis * s
        point = point.at[2].set(board_top + height)
        return tcp_for_tool_point(task, point, edge, chop_yaw, e["tool_pos"], e["tool_quat"])

    force = sensed_force_world(task, state, k_ft)
    contact_force = jnp.abs(force[2] - e["tare"][2])
    is_ft = cfg.grasp_knowledge == "ft"
    hover = tcp_edge_at(2 * c.progress.pepper_radius + cfg.hover)
    down = tcp_edge_at(-cfg.probe_depth if is_ft else -e["press_depth"])
    grasp_tcp, lifted_grasp = e["grasp_tcp"], e["grasp_tcp"] + up * cfg.lift
    goals = jnp.stack([grasp_tcp + up * 0.09, grasp_tcp, grasp_tcp, lifted_grasp, hover, down, e["pos"], hover,
                       hover, lifted_grasp, grasp_tcp, grasp_tcp, lifted_grasp, e["pos"]])
    yaws = jnp.array([e["grasp_yaw"]] * 4 + [chop_yaw] * 5 + [e["grasp_yaw"]] * 5)
    open_w = c.robot.max_width
    widths = jnp.array([open_w, open_w] + [0.0] * 9 + [open_w] * 3)
    a, t = cfg.approach_speed, e["transit_speed"]
    speeds = jnp.stack([t, a, a, a, t, e["slice_speed"], a, a, a, t, a, a, a, 0.0])
    dwell = jnp.array([0, 0, 4, 0, 3, 0, cfg.hold_steps, 0, 3, 0, 0, 3, 0, 0])

    stage = e["stage"]
    pos, reached = move_towards(e["pos"], goals[stage], speeds[stage] * CONTROL_DT)
    yaw, yaw_reached = move_towards(e["yaw"][None], yaws[stage][None], jnp.asarray(0.08))
    done = reached & yaw_reached & (e["timer"] >= dwell[stage])
    if is_ft:
        done = jnp.where(stage == CUT_DOWN, (contact_force > cfg.board_force) | reached, done)
        # stop the slice where the board was felt
        pos = jnp.where((stage == CUT_DOWN) & done, e["pos"], pos)
    done = done & (stage < DONE)
    last_cut = e["cut_index"] >= c.planned_cuts - 1
    after = jnp.where(stage == CUT_UP, jnp.where(last_cut, RETURN, NEXT), jnp.where(stage == NEXT, CUT_DOWN, stage + 1))
    cut_index = e["cut_index"] + ((stage == CUT_UP) & done & ~last_cut).astype(jnp.int32)
    action = down_action(pos, yaw[0], widths[stage])

    tool_pos, tool_quat = e["tool_pos"], e["tool_quat"]
    if cfg.grasp_knowledge == "true":
        learn = (stage == CLOSE) & done
        tool_pos = jnp.where(learn, state.info["grasp_pos"], tool_pos)
        tool_quat = jnp.where(learn, state.info["grasp_quat"], tool_quat)
    if is_ft:
        # the first touch of the board tells where the edge really is: correct the tool model's height
        # so the following hovers are right (each slice still stops on the sensed force)
        felt = (stage == CUT_DOWN) & done & (contact_force > cfg.board_force)
        tcp_now = data.site_xpos[task.robot.tcp_site]
        believed_edge = tcp_for_tool_point(task, jnp.zeros(3), edge, chop_yaw, tool_pos, tool_quat)
        edge_height = tcp_now[2] - believed_edge[2] - board_top
        tool_pos = jnp.where(felt, tool_pos.at[2].add(-edge_height), tool_pos)
    tare = jnp.where((stage == TRANSIT) | (stage == NEXT), force, e["tare"])
    new_state = dict(e, stage=jnp.where(done, after, stage).astype(jnp.int32),
                     timer=jnp.where(done, 0, e["timer"] + 1), cut_index=cut_index, pos=pos, yaw=yaw[0],
                     width=widths[stage], tool_pos=tool_pos, tool_quat=tool_quat, tare=tare, key=key)
    return action, new_state, jnp.asarray(STAGE_PHASE, jnp.int32)[stage]
