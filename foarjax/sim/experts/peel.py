"""Scripted peeling expert: take the peeler from its rack, one stroke along the cucumber, hang it back.

The expert is a waypoint machine over ``Stage``s. It commands a TCP pointing straight down with a yaw
angle, moving the command towards each stage's goal at a per-episode speed (human-like variation:
grasp height top / middle / bottom / off-centre, grasp yaw error, speeds, stroke direction and margins,
pressing depth). Where the blade is relative to the TCP depends on the grasp; ``grasp_knowledge`` says
what the expert knows about it:

- ``"true"``: the actual peeler pose in the gripper (privileged, from the grasp weld);
- ``"nominal"``: assumes the nominal middle grasp, as vision alone would;
- ``"ft"``: assumes the nominal grasp, then finds the skin with the noisy, biased wrist F/T (tared while
  hovering) by descending slowly until the vertical force rises, and regulates that force while peeling.

Putting the peeler back needs no tool model: the expert returns the TCP to where it grasped.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.geometry import ft_sensor_to_world, matrix_to_rotation_6d, move_towards, quat_to_matrix
from foarjax.common.sampling import uniform
from foarjax.sim.ft_sensor import read_ft
from foarjax.sim.robot import TCP_IN_GRIPPER
from foarjax.sim.scene import CONTROL_DT
from foarjax.sim.tasks.peel import blade_bottom_in_tool

Vec2 = tuple[float, float]
GraspKnowledge = Literal["true", "nominal", "ft"]

# Stages of the waypoint machine and the interface phase each belongs to.
PRE_GRASP, DESCEND, CLOSE, LIFT, TRANSIT, TOUCH, PEEL, LIFT_OFF, RETURN, LOWER, RELEASE, RETREAT, DONE = range(13)
STAGE_PHASE = (0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3)
GRASP_HEIGHTS = (0.025, 0.0, -0.025, 0.0)  # top, middle, bottom, off-centre: TCP above the handle centre, m


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Expert knobs. Ranges (low, high) are sampled uniformly per episode; m, m/s, N, deg."""

    grasp_knowledge: GraspKnowledge = "true"
    grasp_height_jitter: float = 0.004
    off_centre_shift: Vec2 = (0.006, 0.010)  # along the handle's x, either side
    grasp_yaw_error_deg: float = 4.0
    press_depth: Vec2 = (0.0020, 0.0035)  # commanded blade depth below the skin
    peel_speed: Vec2 = (0.02, 0.035)
    transit_speed: Vec2 = (0.15, 0.25)
    approach_speed: float = 0.08
    stroke_margin: Vec2 = (0.0, 0.025)  # unpeeled length left at each end
    hover: float = 0.05  # blade height above the skin before touching down
    lift: float = 0.12
    # F/T variant
    probe_start: float = 0.035  # start of the slow descent above the nominal skin height
    probe_depth: float = 0.045  # how far below the nominal skin height the probe may go
    probe_speed: float = 0.015
    touch_force: float = 3.0
    peel_force: float = 7.0
    admittance_gain: float = 0.5
    max_correction_per_step: float = 0.0015

    def __post_init__(self):
        if self.grasp_knowledge not in ("true", "nominal", "ft"):
            raise ValueError(f"grasp_knowledge must be 'true', 'nominal' or 'ft', got {self.grasp_knowledge!r}")


def default_expert_config() -> ExpertConfig:
    return ExpertConfig()


def yaw_matrix(yaw: jnp.ndarray) -> jnp.ndarray:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def down_action(pos: jnp.ndarray, yaw: jnp.ndarray, width: jnp.ndarray) -> jnp.ndarray:
    """(10,) TCP target pointing down with gripper yaw ``yaw`` (rad): world xyz, 6-D rotation, width."""
    rot = yaw_matrix(yaw) @ jnp.asarray(TCP_IN_GRIPPER, jnp.float32)
    return jnp.concatenate([pos, matrix_to_rotation_6d(rot), width[None]])


def sensed_force_world(task, state, key) -> jnp.ndarray:
    """(3,) mean force over the last control step's 10 noisy, biased F/T samples, world axes, N."""
    readings = read_ft(task.cfg.ft, state.ft_window, state.ft_bias, key)
    return jnp.mean(ft_sensor_to_world(readings, state.ft_quat)[:, :3], axis=0)


def sample_grasp(key, cfg: ExpertConfig) -> dict:
    """Per-episode grasp on the handle: height above its centre (m), shift along its x (m), yaw error (rad)."""
    k_cat, k_h, k_side, k_shift, k_yaw = jax.random.split(key, 5)
    category = jax.random.randint(k_cat, (), 0, 4)
    height = jnp.asarray(GRASP_HEIGHTS)[category] + jax.random.uniform(
        k_h, (), minval=-cfg.grasp_height_jitter, maxval=cfg.grasp_height_jitter)
    side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
    shift = jnp.where(category == 3, side * uniform(k_shift, cfg.off_centre_shift), 0.0)
    yaw_error = jnp.deg2rad(cfg.grasp_yaw_error_deg) * jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0)
    return {"grasp_kind": category, "grasp_height": height, "grasp_shift": shift, "grasp_yaw_error": yaw_error}


def nominal_tool_pose(task) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Tool origin (3,) and quaternion (4,) in the gripper frame for a centred middle grasp."""
    return jnp.array([0.0, 0.0, -task.robot_cfg.tcp_depth]), jnp.array([1.0, 0.0, 0.0, 0.0])


def tcp_for_tool_point(task, point_world, point_in_tool, yaw, tool_pos, tool_quat) -> jnp.ndarray:
    """TCP position (3,) that puts ``point_in_tool`` (3,) at ``point_world`` (3,) with gripper yaw ``yaw``,
    the tool held at ``tool_pos`` / ``tool_quat`` in the gripper frame."""
    tcp_in_gripper = jnp.array([0.0, 0.0, -task.robot_cfg.tcp_depth])
    offset = tool_pos + quat_to_matrix(tool_quat) @ point_in_tool - tcp_in_gripper
    return point_world - yaw_matrix(yaw) @ offset


def tool_yaw_in_gripper(tool_quat: jnp.ndarray) -> jnp.ndarray:
    rot = quat_to_matrix(tool_quat)
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def init_expert(key, task, state, cfg: ExpertConfig) -> dict:
    """Per-episode expert state (a dict pytree) for ``state`` right after ``task.reset``."""
    keys = jax.random.split(key, 8)
    tool_pos, tool_quat = nominal_tool_pose(task)
    hang_pos, hang_quat = task.rack_pose(state.data)
    rack_yaw = 2.0 * jnp.arctan2(hang_quat[3], hang_quat[0])
    grasp = sample_grasp(keys[0], cfg)
    grasp_yaw = rack_yaw + grasp["grasp_yaw_error"]
    grasp_pos = hang_pos + jnp.array([0.0, 0.0, 1.0]) * grasp["grasp_height"] + yaw_matrix(rack_yaw)[:, 0] * grasp["grasp_shift"]
    margins = jax.random.uniform(keys[1], (2,), minval=cfg.stroke_margin[0], maxval=cfg.stroke_margin[1])
    return dict(
        grasp,
        stage=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32),
        pos=state.prev_target[:3], yaw=jnp.zeros(()), width=state.prev_target[9],
        grasp_tcp=grasp_pos, grasp_yaw=grasp_yaw,
        tool_pos=tool_pos, tool_quat=tool_quat,
        tare=jnp.zeros(3), key=keys[2],
        press_depth=uniform(keys[3], cfg.press_depth), peel_speed=uniform(keys[4], cfg.peel_speed),
        transit_speed=uniform(keys[5], cfg.transit_speed),
        direction=jnp.where(jax.random.bernoulli(keys[6]), 1.0, -1.0), margins=margins,
    )


def _stroke(task, state):
    """Cucumber top line: origin (3,) at the axis centre lifted to the skin top, unit axis (3,), yaw of the axis."""
    data = state.data
    centre = data.xpos[task.cucumber_body]
    axis = data.xmat[task.cucumber_body][:, 0]
    return centre + jnp.array([0.0, 0.0, task.cfg.cucumber_radius]), axis, jnp.arctan2(axis[1], axis[0])


def expert_action(task, expert_state: dict, state, cfg: ExpertConfig):
    """-> (action (10,) world TCP target, new expert state, phase () int32)."""
    e = expert_state
    c = task.cfg
    key, k_ft = jax.random.split(e["key"])
    up = jnp.array([0.0, 0.0, 1.0])
    top, axis, axis_yaw = _stroke(task, state)
    half = c.progress.cucumber_half_length
    s_start = -e["direction"] * (half - e["margins"][0])
    s_end = e["direction"] * (half - e["margins"][1])
    peel_yaw = axis_yaw - jnp.pi / 2 - tool_yaw_in_gripper(e["tool_quat"])
    blade = blade_bottom_in_tool(c)

    def tcp_blade_at(s, height):
        return tcp_for_tool_point(task, top + axis * s + up * height, blade, peel_yaw, e["tool_pos"], e["tool_quat"])

    force = sensed_force_world(task, state, k_ft)
    contact_force = jnp.abs(force[2] - e["tare"][2])
    is_ft = cfg.grasp_knowledge == "ft"
    press = -e["press_depth"]
    touch_goal = tcp_blade_at(s_start, -cfg.probe_depth) if is_ft else tcp_blade_at(s_start, press)
    peel_goal = tcp_blade_at(s_end, press)
    if is_ft:
        # admittance on the sensed force: go deeper while it is below the target force
        dz = cfg.admittance_gain * (contact_force - cfg.peel_force) / task.robot_cfg.kp_pos
        dz = jnp.clip(dz, -cfg.max_correction_per_step, cfg.max_correction_per_step)
        peel_goal = peel_goal.at[2].set(e["pos"][2] + dz)
    grasp_tcp, lifted_grasp = e["grasp_tcp"], e["grasp_tcp"] + up * cfg.lift
    goals = jnp.stack([
        e["grasp_tcp"] + up * 0.09, grasp_tcp, grasp_tcp, lifted_grasp,
        tcp_blade_at(s_start, cfg.probe_start if is_ft else cfg.hover), touch_goal, peel_goal,
        tcp_blade_at(s_end, cfg.hover), lifted_grasp, grasp_tcp, grasp_tcp, lifted_grasp, e["pos"]])
    yaws = jnp.array([e["grasp_yaw"]] * 4 + [peel_yaw] * 4 + [e["grasp_yaw"]] * 5)
    open_w, closed_w = c.robot.max_width, 0.0
    widths = jnp.array([open_w, open_w, closed_w, closed_w, closed_w, closed_w, closed_w, closed_w, closed_w,
                        closed_w, open_w, open_w, open_w])
    touch_speed = cfg.probe_speed if is_ft else cfg.approach_speed
    speeds = jnp.stack([e["transit_speed"], cfg.approach_speed, cfg.approach_speed, cfg.approach_speed,
                        e["transit_speed"], touch_speed, e["peel_speed"], cfg.approach_speed,
                        e["transit_speed"], cfg.approach_speed, cfg.approach_speed, cfg.approach_speed, 0.0])
    dwell = jnp.array([0, 0, 4, 0, 3, 0, 0, 0, 0, 0, 3, 0, 0])

    stage = e["stage"]
    pos, reached = move_towards(e["pos"], goals[stage], speeds[stage] * CONTROL_DT)
    yaw, yaw_reached = move_towards(e["yaw"][None], yaws[stage][None], jnp.asarray(0.08))
    width = widths[stage]
    touched = contact_force > cfg.touch_force
    done = reached & yaw_reached & (e["timer"] >= dwell[stage])
    if is_ft:
        done = jnp.where(stage == TOUCH, touched | reached, done)
    done = done & (stage < DONE)
    action = down_action(pos, yaw[0], width)

    # bookkeeping at stage changes: the tool model after closing, the F/T tare while hovering still
    tool_pos, tool_quat = e["tool_pos"], e["tool_quat"]
    if cfg.grasp_knowledge == "true":
        learn = (stage == CLOSE) & done
        tool_pos = jnp.where(learn, state.info["grasp_pos"], tool_pos)
        tool_quat = jnp.where(learn, state.info["grasp_quat"], tool_quat)
    tare = jnp.where(stage == TRANSIT, force, e["tare"])
    new_state = dict(e, stage=stage + done.astype(jnp.int32), timer=jnp.where(done, 0, e["timer"] + 1),
                     pos=pos, yaw=yaw[0], width=width, tool_pos=tool_pos, tool_quat=tool_quat, tare=tare, key=key)
    return action, new_state, jnp.asarray(STAGE_PHASE, jnp.int32)[stage]
