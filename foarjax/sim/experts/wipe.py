"""Scripted wiping expert (privileged state) with human-like variation, for ``wipe`` and ``wipe_general``.

Sub-phases: above the eraser, descend, close, lift, above the board, hover (tare the F/T), descend into
contact, wipe a zigzag over the ink area (again while ink remains, up to ``max_passes``), lift, carry to the
put-down spot, lower, open, retreat, done. Each sub-phase has a goal; the commanded target moves towards
it at a speed limit (position) and turn-rate limit (orientation), so demonstrations are smooth.

The wipe ends as soon as no ink is left, or at the end of a pass that left at most ``redo_fraction`` of the
ink or erased nothing; with ``wipe_end="path"`` only at the end of a pass (the whole zigzag every pass).
If new ink appears (``wipe_general``'s rewrite) while the eraser, still in hand, is being carried away, the
expert goes back to the board (at its current pose) and wipes again: from above the board straight to the
hover pose, from the put-down side through a lift above the board's plane. The put-down spot is kept
clear of the board's current footprint (a moved board could overhang it).

Per-episode variation (``init_expert``): grasp height top / middle / bottom / off-centre with jitter,
gripper yaw jitter, free-space, approach and wiping speeds, press depth, row spacing, start side, waits and
the put-down spot.

``grasp_knowledge`` — what the expert knows about where the eraser sits in the hand:
  "true":    the actual gripper->eraser pose (the grasp weld's pose);
  "nominal": the nominal grasp (middle of the handle, centred, aligned), as vision alone would assume;
  "ft":      nominal, then finds the board with the noisy wrist F/T (tared while hovering) and regulates the
             pressing force along the board normal while wiping.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from foarjax.common.geometry import matrix_to_rotation_6d, move_pose_towards, quat_to_matrix, rotation_6d_to_matrix
from foarjax.common.sampling import uniform
from foarjax.sim.experts.wipe_geometry import (path_point, place_spot, rotz, tcp_for_pad, wrap_half_turn, yaw_of,
                                              zigzag_path)
from foarjax.sim.robot import TCP_IN_GRIPPER
from foarjax.sim.scene import CONTROL_DT

Vec2 = tuple[float, float]

(ABOVE_TOOL, DESCEND_TOOL, CLOSE, LIFT, ABOVE_BOARD, HOVER, DESCEND_BOARD, WIPE, LIFT_BOARD, ABOVE_PLACE,
 DESCEND_PLACE, OPEN, RETREAT, DONE) = range(14)
# interface phase ids: 0 approach/grasp, 1 contact work, 2 put down, 3 done
PHASE_OF_SUBPHASE = jnp.array([0, 0, 0, 0, 0, 0, 1, 1, 2, 2, 2, 2, 2, 3], jnp.int32)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Wiping expert. Speeds m/s, lengths m, angles deg, forces N; ranges (low, high) uniform per episode."""

    grasp_knowledge: Literal["true", "nominal", "ft"] = "true"
    free_speed: Vec2 = (0.16, 0.22)
    approach_speed: Vec2 = (0.08, 0.11)
    wipe_speed: Vec2 = (0.08, 0.11)
    turn_rate: float = 1.5  # rad/s
    press_depth: Vec2 = (0.0025, 0.0045)
    board_clearance: float = 0.04  # pad above the board's plane carrying the eraser in, above its highest corner away
    lift_rise: float = 0.12  # TCP rise after grasping (more where the board's plane is higher at the eraser)
    # the lifts (off the table, off the board) run at the approach speed for their first ``slow_lift``, then at
    # the free speed; lowering the eraser to the table runs at the free speed down to ``slow_lift`` above it
    slow_lift: float = 0.03
    grasp_heights: tuple[float, float, float] = (0.068, 0.054, 0.040)  # finger centre above pad bottom
    grasp_height_jitter: float = 0.003
    off_centre: Vec2 = (0.012, 0.02)  # |lateral| offset along the handle for the off-centre grasp
    yaw_jitter_deg: float = 3.0
    # half-widths (m) of a per-episode uniform error of the reach, in the eraser's frame (x along the handle,
    # y across it, z up), added to the grasp point the expert goes to; zero for demonstrations. It measures
    # how far a reach may miss and still grasp (experiments/grasp_tolerance.py)
    reach_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rows: int = 3
    row_spacing: Vec2 = (0.048, 0.052)
    row_end_margin: float = 0.01  # the pad overshoots the ink area's ends by this much
    max_passes: int = 3
    redo_fraction: float = 0.02  # another pass while more than this fraction of the ink remains
    # When the wipe may end. "ink": as soon as no ink is left, wherever the pad is on the zigzag, or at the end
    # of a pass by the rules above (the last rows are wiped only where ink is left there). "path": only at the
    # end of a pass: every pass covers the whole zigzag, so when to lift follows from where the pad is on the
    # board, not from how much ink is left in the rows ahead
    wipe_end: Literal["ink", "path"] = "ink"
    hover: float = 0.015
    close_wait: Vec2 = (3.0, 6.0)  # control steps
    place_jitter: float = 0.02
    # the put-down pad footprint keeps this far from the board's footprint on the table (both projected);
    # if it would not, the spot moves away from the board in ``place_shift`` steps, at most ``place_shifts``
    place_margin: float = 0.02
    place_shift: float = 0.01
    place_shifts: int = 12
    ft_search_speed: float = 0.015
    ft_contact_force: float = 4.0
    ft_target_force: float = 10.0
    ft_gain: float = 0.001  # m per (N·s) of force error
    ft_depth_window: Vec2 = (-0.01, 0.005)  # allowed depth around the found contact
    # How the F/T expert puts the eraser down. "memory": at the table height corrected by the grasp-height
    # error it measured on the board, many seconds earlier (beyond the 2 s F/T history a policy sees).
    # "feel": from the nominal grasp, as it found the board: at the free speed down to ``place_search_start``
    # above the believed put-down height, then at ``place_search_speed`` until the vertical force passes
    # ``ft_contact_force`` (or ``place_search_depth`` below the believed height), and it opens there: every
    # decision from the state and the F/T history. The other experts ignore it.
    put_down: Literal["memory", "feel"] = "memory"
    place_search_start: float = 0.03
    place_search_speed: float = 0.01
    place_search_depth: float = 0.03

    def __post_init__(self):
        if self.put_down not in ("memory", "feel"):
            raise ValueError(f"ExpertConfig.put_down must be 'memory' or 'feel', got {self.put_down!r}")
        if self.wipe_end not in ("ink", "path"):
            raise ValueError(f"ExpertConfig.wipe_end must be 'ink' or 'path', got {self.wipe_end!r}")


def default_expert_config() -> ExpertConfig:
    return ExpertConfig()


def init_expert(key, task, state, cfg: ExpertConfig = ExpertConfig()) -> dict:
    """Per-episode expert state: the grasp it will make, its speeds and path, and the tracked target."""
    c = task.cfg
    keys = jax.random.split(key, 12)
    kind = jax.random.randint(keys[0], (), 0, 4)  # 0 top, 1 middle, 2 bottom, 3 off-centre
    heights = jnp.asarray(cfg.grasp_heights)
    height = heights[jnp.where(kind == 3, 1, kind)] + cfg.grasp_height_jitter * jax.random.uniform(
        keys[1], (), minval=-1.0, maxval=1.0)
    side = jnp.where(jax.random.bernoulli(keys[2]), 1.0, -1.0)
    lateral = jnp.where(kind == 3, side * uniform(keys[3], cfg.off_centre), 0.0)
    eraser_pos, eraser_rot = state.data.xpos[task.tool_body], state.data.xmat[task.tool_body]
    eraser_yaw = wrap_half_turn(yaw_of(eraser_rot))
    # fingers' centre on the handle, from the eraser's pose at reset (it rests until grasped)
    grasp_error = jnp.asarray(cfg.reach_error, jnp.float32) * jax.random.uniform(
        jax.random.fold_in(key, 2), (3,), minval=-1.0, maxval=1.0)
    grasp_point = eraser_pos + eraser_rot @ (jnp.stack([lateral, 0.0, height - c.pad_half_size[2]]) + grasp_error)
    return {
        "subphase": jnp.zeros((), jnp.int32), "wait": jnp.zeros((), jnp.int32),
        "target": state.prev_target,
        "grasp_kind": kind, "grasp_error": grasp_error, "grasp_point": grasp_point, "grasp_height": height,
        "grasp_lateral": lateral,
        "grasp_yaw": eraser_yaw + jnp.deg2rad(cfg.yaw_jitter_deg) * jax.random.uniform(keys[4], (), minval=-1.0,
                                                                                          maxval=1.0),
        "free_speed": uniform(keys[5], cfg.free_speed), "approach_speed": uniform(keys[6], cfg.approach_speed),
        "wipe_speed": uniform(keys[7], cfg.wipe_speed), "press": uniform(keys[8], cfg.press_depth),
        "row_spacing": uniform(keys[9], cfg.row_spacing),
        "start_side": jnp.where(jax.random.bernoulli(keys[10]), 1.0, -1.0),
        "close_wait": jnp.round(uniform(keys[11], cfg.close_wait)).astype(jnp.int32),
        "place_pos": state.data.xpos[task.tool_body][:2] + cfg.place_jitter * jax.random.uniform(
            jax.random.fold_in(key, 1), (2,), minval=-1.0, maxval=1.0),
        "place_yaw": eraser_yaw,
        "depth": jnp.asarray(cfg.hover, jnp.float32), "depth_contact": jnp.zeros(()), "path_s": jnp.zeros(()),
        "tare": jnp.zeros(3), "contact_found": jnp.zeros((), bool),
        "place_hold": jnp.zeros(3),  # TCP target where the put-down ended (``put_down="feel"``)
        # the lift starts from ``lift_from`` (TCP, m) and rises at least ``lift_min``: the grasp, or where the
        # expert turned back to the board with the eraser in hand
        "lift_from": grasp_point, "lift_min": jnp.asarray(cfg.lift_rise, jnp.float32),
        "ink_count": jnp.sum(state.task["ink"]).astype(jnp.int32),  # ink cells at the last decision
        "pass_base": jnp.zeros(()),  # passes are counted from this one (the last new ink or coming back)
        "pass_erased": jnp.zeros((), bool),  # the current pass has erased a cell (or is a resumed one)
        "rewritten": jnp.zeros((), bool),  # new ink appeared after the wipe ended
    }


def _believed_grasp(task, state, es, cfg: ExpertConfig):
    """Gripper->eraser pose the expert believes: (position (3,), rotation (3, 3)) in the gripper frame."""
    pz = task.cfg.pad_half_size[2]
    nominal_height = cfg.grasp_heights[1]
    nominal_pos = jnp.array([0.0, 0.0, -task.robot_cfg.tcp_depth - (nominal_height - pz)])
    if cfg.grasp_knowledge == "true":
        return state.info["grasp_pos"], quat_to_matrix(state.info["grasp_quat"])
    return nominal_pos, jnp.eye(3)


def expert_action(task, es: dict, state, cfg: ExpertConfig = ExpertConfig()):
    """One 10 Hz decision: (action (10,) world TCP target, new expert state, phase id () int32)."""
    c = task.cfg
    dt = CONTROL_DT
    sub = es["subphase"]
    data = state.data
    board_pos, board_rot = data.xpos[task.board_body], data.xmat[task.board_body]
    normal = board_rot[:, 2]
    open_width = 2 * task.handle_width

    grasp_point = es["grasp_point"]
    grasp_rot = rotz(es["grasp_yaw"]) @ jnp.asarray(TCP_IN_GRIPPER, jnp.float32)
    up = jnp.array([0.0, 0.0, 1.0])

    # wiping: pad pose on the board
    believed_pos, believed_rot = _believed_grasp(task, state, es, cfg)
    points, cum = zigzag_path(task, es, cfg)
    wipe_rot = board_rot
    board_top = board_pos + normal * c.board_half_size[2]

    def pad_on_board(xy, depth):
        return board_top + board_rot[:, :2] @ xy + normal * depth

    # the pad comes down where the path stands: its start, or where the expert left off when it comes back
    path_xy = path_point(points, cum, es["path_s"])
    tcp_above_board, tcp_board_rot = tcp_for_pad(task, pad_on_board(path_xy, 0.06), wipe_rot, believed_pos,
                                                  believed_rot)
    tcp_hover, _ = tcp_for_pad(task, pad_on_board(path_xy, cfg.hover), wipe_rot, believed_pos, believed_rot)
    # Carrying the eraser in, the pad first rises above the board's top plane, extended beyond the board, by
    # ``board_clearance`` plus the most a level pad's corner reaches below its centre across that plane. The
    # carry then runs between two poses above that plane (the lift and ``tcp_above_board``), so it stays
    # above it and cannot strike the board; a board whose near edge is raised (wipe_general) was hit there.
    pad_reach = jnp.hypot(c.pad_half_size[0], c.pad_half_size[1]) * jnp.linalg.norm(normal[:2])
    lift_from = es["lift_from"]
    plane_z = board_top[2] - normal[:2] @ (lift_from[:2] - board_top[:2]) / normal[2]
    believed_pad_below_tcp = task.tcp_height_above_pad(believed_pos, believed_rot)
    carry_pad_z = plane_z + (cfg.board_clearance + pad_reach) / normal[2]
    lift = jnp.maximum(es["lift_min"], carry_pad_z + believed_pad_below_tcp - lift_from[2])
    tcp_press, _ = tcp_for_pad(task, pad_on_board(path_xy, es["depth"]), wipe_rot, believed_pos, believed_rot)
    # Leaving the board, the pad first rises clear of the board's highest corner: on a tilted board
    # (wipe_general) a straight move towards the table would otherwise drag the pad through the board.
    hx, hy, hz = c.board_half_size
    corners = jnp.array([[sx * hx, sy * hy, hz] for sx in (-1, 1) for sy in (-1, 1)])
    clear_z = jnp.max(board_pos[2] + corners @ board_rot[2]) + cfg.board_clearance
    lift_pad = pad_on_board(path_xy, 0.06)
    tcp_lift, _ = tcp_for_pad(task, lift_pad.at[2].set(jnp.maximum(lift_pad[2], clear_z)), wipe_rot, believed_pos,
                               believed_rot)
    place_rot = rotz(es["place_yaw"])
    # The F/T expert has measured its grasp-height error where the pad met the board (the believed depth at
    # first contact, along the eraser's axis); it corrects the put-down height by it. The others do not.
    feel = cfg.grasp_knowledge == "ft" and cfg.put_down == "feel"
    memory = cfg.grasp_knowledge == "ft" and not feel
    height_error = jnp.where(es["contact_found"], es["depth_contact"], 0.0) if memory else 0.0
    place_xyz = jnp.concatenate([place_spot(task, es, board_pos, board_rot, cfg), jnp.array([0.004]) + height_error])
    tcp_place, tcp_place_rot = tcp_for_pad(task, place_xyz, place_rot, believed_pos, believed_rot)
    tcp_above_place = tcp_place + up * jnp.maximum(0.08, clear_z - place_xyz[2])

    # feeling for the table: the search goes below the believed height; the gripper opens where it was felt
    place_goal = tcp_place - up * cfg.place_search_depth if feel else tcp_place
    released = es["place_hold"] if feel else tcp_place
    goal_pos = jnp.stack([grasp_point + up * 0.08, grasp_point, grasp_point, lift_from + up * lift,
                          tcp_above_board, tcp_hover, tcp_press, tcp_press, tcp_lift, tcp_above_place, place_goal,
                          released, released + up * 0.1, released + up * 0.1])
    goal_rot = jnp.stack([grasp_rot] * 4 + [tcp_board_rot] * 5 + [tcp_place_rot] * 5)
    goal_width = jnp.array([open_width, open_width, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, open_width,
                            open_width, open_width])
    # the lifts leave the table and the board slowly, then speed up (over a raised board edge the pad rises
    # up to ~34 cm); lowering the eraser to the table slows down for its last ``slow_lift``
    target = es["target"]
    fast, slow = es["free_speed"], es["approach_speed"]
    lift_speed = jnp.where(target[2] > lift_from[2] + cfg.slow_lift, fast, slow)
    lift_board_speed = jnp.where(jnp.dot(target[:3] - tcp_press, normal) > cfg.slow_lift, fast, slow)
    lower_speed = jnp.where(target[2] > tcp_place[2] + cfg.slow_lift, fast, slow)
    if feel:  # exactly down to the search's start at the free speed, then the search speed
        lower_speed = jnp.clip((target[2] - tcp_place[2] - cfg.place_search_start) / dt, cfg.place_search_speed, fast)
    speed = jnp.stack([es["free_speed"], es["approach_speed"], es["approach_speed"], lift_speed,
                       es["free_speed"], es["approach_speed"], jnp.inf, jnp.inf, lift_board_speed,
                       es["free_speed"], lower_speed, es["approach_speed"], es["approach_speed"],
                       es["approach_speed"]])
    waits = jnp.array([0, 0, 1, 0, 0, 3, 0, 0, 0, 0, 1, 1, 0, 0]).at[CLOSE].set(es["close_wait"]).at[OPEN].set(
        es["close_wait"])

    pos, rot = target[:3], rotation_6d_to_matrix(target[3:9])
    pos, rot, dist, angle = move_pose_towards(pos, rot, goal_pos[sub], goal_rot[sub], speed[sub] * dt,
                                              cfg.turn_rate * dt)
    reached = (dist < 1e-4) & (angle < 1e-3)
    waited = es["wait"] >= waits[sub]

    # F/T: mean world-frame force over the last control step, and the force along the board normal
    reading = task.ft_reading(state)
    force_world = jnp.mean(jnp.einsum("kij,kj->ki", quat_to_matrix(state.ft_quat), reading[:, :3]), axis=0)
    tare = jnp.where(sub == HOVER, force_world, es["tare"])
    normal_force = jnp.dot(tare - force_world, normal)

    # contact search / pressing depth (pad bottom along the board normal, as the expert believes)
    depth = es["depth"]
    found = es["contact_found"]
    depth_contact = es["depth_contact"]
    if cfg.grasp_knowledge == "ft":
        hit = (sub == DESCEND_BOARD) & (normal_force > cfg.ft_contact_force)
        found = found | hit
        depth_contact = jnp.where(hit, depth, depth_contact)
        descend_done = found | (depth < -0.04)
        regulated = jnp.clip(depth - cfg.ft_gain * (cfg.ft_target_force - normal_force) * dt,
                             depth_contact + cfg.ft_depth_window[0], depth_contact + cfg.ft_depth_window[1])
        new_depth = jnp.where(sub == DESCEND_BOARD, jnp.where(descend_done, depth, depth - cfg.ft_search_speed * dt),
                              jnp.where(sub == WIPE, regulated, depth))
    else:
        descend_done = depth <= -es["press"]
        new_depth = jnp.where(sub == DESCEND_BOARD, jnp.maximum(depth - cfg.ft_search_speed * dt, -es["press"]), depth)
    new_depth = jnp.where(sub == HOVER, cfg.hover, new_depth)

    # ink cells left (the task's ink grid) and the fraction of all ink ever written they are
    ink_count = jnp.sum(state.task["ink"]).astype(jnp.int32)
    ink_left = ink_count / jnp.maximum(jnp.sum(state.task["ink_ever"]), 1) > cfg.redo_fraction
    more_ink = ink_count > es["ink_count"]
    # new ink counts as erasing: the (part of a) pass it appears in does not end the wipe for erasing nothing
    pass_erased = es["pass_erased"] | ((sub == WIPE) & (ink_count < es["ink_count"])) | more_ink

    # wiping: advance along the path; the wipe ends when no ink is left, or at the end of a pass that left at
    # most ``redo_fraction``, erased nothing (what is left is out of the pad's reach) or was the last allowed
    path_length = cum[-1]
    path_s = jnp.where(sub == WIPE, es["path_s"] + es["wipe_speed"] * dt, es["path_s"])
    passes_done = jnp.floor(path_s / path_length)
    crossed = jnp.floor(es["path_s"] / path_length) < passes_done
    last_pass = passes_done - es["pass_base"] >= cfg.max_passes
    wipe_done = crossed & (~ink_left | ~pass_erased | last_pass)
    if cfg.wipe_end == "ink":
        wipe_done = wipe_done | (ink_count == 0)
    path_s = jnp.where(wipe_done & crossed, passes_done * path_length, path_s)
    pass_erased = pass_erased & ~crossed

    # new ink after the wipe ended, with the eraser still in hand: back to the board. Just off it (within the
    # hover height): down again from there; higher above it: to the hover pose; on the put-down side: lift
    # above the board's plane first, as when carrying it in.
    rewritten = (es["rewritten"] | more_ink) & (sub > WIPE)
    back = rewritten & ink_left & (sub >= LIFT_BOARD) & (sub <= DESCEND_PLACE)
    rise = jnp.dot(pos - tcp_press, normal)
    near = (sub == LIFT_BOARD) & (rise < cfg.hover)
    back_sub = jnp.where(near, DESCEND_BOARD, jnp.where(sub == LIFT_BOARD, HOVER, LIFT))
    new_depth = jnp.where(back & near, depth + rise, new_depth)

    # the put-down by feel ends where the table pushes back (the force along up, against the hover's tare)
    felt = feel & (sub == DESCEND_PLACE) & (jnp.dot(tare - force_world, up) > cfg.ft_contact_force)
    place_done = felt | reached if feel else reached & waited
    pos = jnp.where(felt, target[:3], pos)  # hold the target that met the table
    place_hold = jnp.where((sub == DESCEND_PLACE) & place_done, pos, es["place_hold"])
    advance = jnp.select([sub == DESCEND_BOARD, sub == WIPE, sub == DESCEND_PLACE, sub == DONE],
                         [descend_done, wipe_done, place_done, False], reached & waited)
    new_sub = jnp.minimum(sub + advance.astype(jnp.int32), DONE)
    new_sub = jnp.where(back, back_sub, new_sub)
    width = goal_width[sub]
    action = jnp.concatenate([pos, matrix_to_rotation_6d(rot), width[None]])
    es = dict(es, subphase=new_sub, wait=jnp.where(advance | back | ~reached, 0, es["wait"] + 1), target=action,
              depth=new_depth, depth_contact=depth_contact, contact_found=found & ~back, tare=tare, path_s=path_s,
              place_hold=place_hold,
              ink_count=ink_count, pass_erased=pass_erased | back, rewritten=rewritten & ~back,
              pass_base=jnp.where(back | more_ink, jnp.floor(path_s / path_length), es["pass_base"]),
              lift_from=jnp.where(back, pos, es["lift_from"]), lift_min=jnp.where(back, 0.0, es["lift_min"]))
    return action, es, PHASE_OF_SUBPHASE[sub]
