"""``wipe`` and ``wipe_general``: grasp the eraser, wipe the inked whiteboard, put the eraser down.

Scene (world frame, m): table plane at z = 0; the whiteboard is a mocap box (so it can be posed per env
and moved mid-episode); the eraser is a free body, a felt pad with a handle box on top. Contacts: the
two fingers with the handle, the pad with the board and the table (explicit pairs only).

Progress model: a per-env boolean ink grid of ``ink_grid`` cells over the board's ink area. At every
100 Hz F/T sample a cell is erased when its centre lies under the pad's bottom face (inside the pad's
footprint, within ``erase_depth_tolerance`` of the face) while the pad–board normal force exceeds
``erase_force_threshold``. Metrics: erased fraction of all ink ever written, score 1 / 0.5 / 0 for
erased >= ``full_threshold`` / >= ``partial_threshold`` / less (paper's fully / partially / not wiped).
Pressing the eraser on the board or table harder than ``protective_stop_force`` trips the arm's
protective stop (as in ``chop``): the arm holds still for the rest of the episode, ``success`` is lost
and the ink left stays. A tool grasped 14 mm higher than assumed (the top grasp under the nominal-offset
belief) presses 36-38 N and stops the robot; the experts that know the offset, or feel it with the F/T,
press 12-21 N.

``wipe_general`` tilts and turns the board at random; its disturbances (``disturbance``) fire once, after
the robot has wiped the board (the erased fraction has reached ``disturb_erased_fraction``), or at
``disturb_time_s`` if that never happens: ``rewrite`` writes new random strokes, ``move`` slides and turns
the board in its own plane over ``move_duration_s``, ``rewrite+move`` does both. The trigger reads the task
state only, so an expert and a learned policy are disturbed by the same rule.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.geometry import (euler_to_matrix, matrix_to_rotation_6d, quat_from_euler, quat_mul,
                                     quat_to_matrix, yaw_quat)
from foarjax.common.sampling import uniform
from foarjax.sim.camera import CameraConfig
from foarjax.sim.ft_sensor import FTSensorConfig
from foarjax.sim.robot import TCP_IN_GRIPPER, RobotConfig
from foarjax.sim.scene import CONTROL_DT, SceneParts
from foarjax.sim.tasks.base import (State, Task, hold_if_stopped, latch_protective_stop, pair_normal_force,
                                    pool_cells, protective_stop_fields, splits_evenly)
from foarjax.sim.tasks.registry import replace_config
from foarjax.common.disturbances import DISTURBANCE_ALIASES, DISTURBANCES, disturbance_name  # noqa: F401

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class WipeConfig:
    """Static wipe task parameters. Ranges are (low, high), uniform; lengths m, angles deg, forces N."""

    robot: RobotConfig = RobotConfig(base_pos=(0.45, 0.0, 0.35))
    ft: FTSensorConfig = FTSensorConfig()
    camera: CameraConfig = CameraConfig()
    general: bool = False  # wipe_general: random board tilt and height
    disturbance: Literal[DISTURBANCES] = "none"
    # the disturbance fires at the first control step that starts with at least this fraction of the ink
    # erased (the paper's "after robot wiping"; 0.95 = the board counts as fully wiped); set above 1 to
    # disturb at ``disturb_time_s`` only
    disturb_erased_fraction: float = 0.95
    # fallback: the disturbance fires at this time (s) at the latest, wiped or not
    disturb_time_s: float = 17.0
    move_duration_s: float = 1.0
    move_distance: Vec2 = (0.02, 0.05)
    move_yaw_deg: float = 15.0
    episode_steps: int = 300  # T_max, control steps of 0.1 s
    board_half_size: Vec3 = (0.16, 0.11, 0.008)
    ink_half_extent: Vec2 = (0.12, 0.075)
    ink_grid: tuple[int, int] = (16, 10)
    # the state observation's coarse progress (``coarse_progress``): the ink grid pooled into this many equal
    # blocks (along the board's x, y), each block's inked fraction ("mean") or 1 where any cell of it is
    # inked ("any"). (4, 5) "any" gives each band of the expert's rows its own blocks and shows a single
    # inked cell as clearly as a full block (docs/reference/state_observations.md)
    progress_blocks: tuple[int, int] = (4, 2)
    progress_pool: Literal["mean", "any"] = "mean"
    ink_strokes: int = 3
    ink_stroke_radius: float = 0.022
    board_x: Vec2 = (0.50, 0.58)
    board_y: Vec2 = (0.02, 0.10)
    board_yaw_deg: Vec2 = (-20.0, 20.0)
    general_height: Vec2 = (0.08, 0.12)  # board centre height for wipe_general
    general_tilt_deg: float = 25.0  # max roll and pitch for wipe_general
    eraser_x: Vec2 = (0.42, 0.55)
    eraser_y: Vec2 = (-0.24, -0.17)
    eraser_yaw_deg: Vec2 = (-30.0, 30.0)
    pad_half_size: Vec3 = (0.05, 0.03, 0.012)
    handle_half_size: Vec3 = (0.04, 0.015, 0.03)
    pad_mass: float = 0.08
    handle_mass: float = 0.04
    pad_friction: float = 0.5
    # the pad touches the board through a grid of small spheres on its bottom face: MJX's box-box
    # collision drops face-to-face contacts of parallel boxes intermittently, sphere-box does not
    felt_nubs: tuple[int, int] = (5, 3)
    felt_nub_radius: float = 0.004
    # contact time constant (s) of felt on the board: stiffer (< 0.02) makes the sliding pad chatter
    # (the contact opens on a third of the 100 Hz samples at 0.004 s, same in MuJoCo C)
    felt_timeconst: float = 0.02
    erase_force_threshold: float = 2.0
    # pressing the eraser on the board or the table harder than this trips the arm's protective stop (a
    # collaborative arm's contact-force limit): the arm holds where it is for the rest of the episode
    protective_stop_force: float = 30.0
    erase_depth_tolerance: float = 0.006
    full_threshold: float = 0.95
    partial_threshold: float = 0.10
    colour_jitter: float = 0.08  # per-episode +- change of board, eraser and table colours
    lift_height: float = 0.03  # tool this far above its start counts as grasped (ASR grasp)


def erased_fraction(task_state: dict) -> jnp.ndarray:
    """() float: the fraction of all ink ever written (rewrites included) that is erased now."""
    return 1.0 - jnp.sum(task_state["ink"]) / jnp.maximum(jnp.sum(task_state["ink_ever"]), 1)


class WipeTask(Task):
    name = "wipe"
    tool_body_name = "eraser"
    tool_handle_geom_name = "handle"

    def __init__(self, cfg: WipeConfig):
        if cfg.disturbance not in DISTURBANCES:
            raise ValueError(f"WipeConfig.disturbance: unknown {cfg.disturbance!r}; known: {list(DISTURBANCES)}")
        if cfg.disturbance != "none" and not cfg.general:
            raise ValueError("disturbances are defined for wipe_general only (set general=True)")
        if cfg.progress_pool not in ("mean", "any"):
            raise ValueError(f"WipeConfig.progress_pool must be 'mean' or 'any', got {cfg.progress_pool!r}")
        if not splits_evenly(tuple(cfg.ink_grid), tuple(cfg.progress_blocks)):
            raise ValueError(f"WipeConfig.progress_blocks {tuple(cfg.progress_blocks)} must split the ink grid "
                             f"{tuple(cfg.ink_grid)} into equal blocks (each a divisor of its grid axis), e.g. (4, 5)")
        self.handle_width = 2 * cfg.handle_half_size[1]
        super().__init__(cfg)
        import mujoco
        self.board_body = self._id(mujoco.mjtObj.mjOBJ_BODY, "board")
        self.board_mocap = int(self.mj_model.body_mocapid[self.board_body])
        self.board_geom = self._id(mujoco.mjtObj.mjOBJ_GEOM, "board")
        self.pad_geom = self._id(mujoco.mjtObj.mjOBJ_GEOM, "eraser_pad")
        self.felt_geoms = tuple(self._id(mujoco.mjtObj.mjOBJ_GEOM, f"felt_{i}")
                                for i in range(cfg.felt_nubs[0] * cfg.felt_nubs[1]))
        self.table_geom = self._id(mujoco.mjtObj.mjOBJ_GEOM, "table")
        gx, gy = cfg.ink_grid
        hx, hy = cfg.ink_half_extent
        xs = (jnp.arange(gx) + 0.5) / gx * 2 * hx - hx
        ys = (jnp.arange(gy) + 0.5) / gy * 2 * hy - hy
        # cell centres on the board's top face, board frame: (gx, gy, 3)
        self.cell_centres = jnp.stack(jnp.broadcast_arrays(xs[:, None], ys[None, :],
                                                           jnp.full((1, 1), cfg.board_half_size[2])), -1)
        self.disturb_step = int(round(cfg.disturb_time_s / CONTROL_DT))
        self.move_steps = max(1, int(round(cfg.move_duration_s / CONTROL_DT)))

    @classmethod
    def default_config(cls) -> WipeConfig:
        return WipeConfig()

    def scene_parts(self) -> SceneParts:
        c = self.cfg
        bx, by, bz = c.board_half_size
        px, py, pz = c.pad_half_size
        hx, hy, hz = c.handle_half_size
        nub_r = c.felt_nub_radius
        nub_xy = [(x, y) for x in np.linspace(-px + nub_r, px - nub_r, c.felt_nubs[0])
                  for y in np.linspace(-py + nub_r, py - nub_r, c.felt_nubs[1])]
        nubs = "\n".join(f'      <geom name="felt_{i}" type="sphere" size="{nub_r}" pos="{x:.5f} {y:.5f} {-pz + nub_r}" '
                          f'mass="0.001" friction="{c.pad_friction} 0.005 0.0001" group="3"/>'
                          for i, (x, y) in enumerate(nub_xy))
        worldbody = f"""
    <geom name="table" type="plane" size="1.5 1.5 0.05" rgba="0.55 0.45 0.35 1" material="default_material"/>
    <body name="board" mocap="true" pos="0.55 0.05 {bz}">
      <geom name="board" type="box" size="{bx} {by} {bz}" rgba="0.95 0.95 0.95 1"/>
    </body>
    <body name="eraser" pos="0.5 -0.2 {pz}">
      <freejoint name="eraser"/>
      <geom name="eraser_pad" type="box" size="{px} {py} {pz}" mass="{c.pad_mass}" rgba="0.2 0.35 0.8 1"
            friction="{c.pad_friction} 0.005 0.0001"/>
{nubs}
      <geom name="handle" type="box" size="{hx} {hy} {hz}" pos="0 0 {pz + hz}" mass="{c.handle_mass}"
            rgba="0.15 0.15 0.2 1" friction="1.5 0.01 0.001"/>
    </body>"""
        felt_pairs = "\n".join(f'    <pair geom1="felt_{i}" geom2="board" solref="{c.felt_timeconst} 1"/>' for i in range(len(nub_xy)))
        contact = f"""
    <pair geom1="finger_left" geom2="handle"/>
    <pair geom1="finger_right" geom2="handle"/>
{felt_pairs}
    <pair geom1="eraser_pad" geom2="table" solref="0.004 1"/>"""
        equality = '    <weld name="grasp_weld" body1="gripper" body2="eraser" active="false" solref="0.004 1"/>'
        return SceneParts(name=self.name, worldbody=worldbody, contact=contact, equality=equality)

    # ---- reset ------------------------------------------------------------------------------------
    def _ink_strokes(self, key: jnp.ndarray) -> jnp.ndarray:
        """(gx, gy) bool: cells within ``ink_stroke_radius`` of random segments over the ink area."""
        c = self.cfg
        extent = jnp.asarray(c.ink_half_extent) * 0.8
        ends = jax.random.uniform(key, (c.ink_strokes, 2, 2), minval=-1.0, maxval=1.0) * extent
        p = self.cell_centres[..., :2][:, :, None, :]
        a, b = ends[:, 0], ends[:, 1]
        ab = b - a
        t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
        dist = jnp.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
        return jnp.any(dist < c.ink_stroke_radius, axis=-1)

    def reset_task(self, key, data):
        c = self.cfg
        keys = jax.random.split(key, 12)
        yaw = jnp.deg2rad(uniform(keys[0], c.board_yaw_deg))
        if c.general:
            tilt = jnp.deg2rad(uniform(keys[1], (-c.general_tilt_deg, c.general_tilt_deg), (2,)))
            height = uniform(keys[2], c.general_height)
        else:
            tilt = jnp.zeros(2)
            height = jnp.asarray(c.board_half_size[2])
        board_euler = jnp.array([tilt[0], tilt[1], yaw])
        board_pos = jnp.array([uniform(keys[3], c.board_x), uniform(keys[4], c.board_y), height])
        board_quat = quat_from_euler(board_euler)
        eraser_yaw = jnp.deg2rad(uniform(keys[5], c.eraser_yaw_deg))
        eraser_pos = jnp.array([uniform(keys[6], c.eraser_x), uniform(keys[7], c.eraser_y), c.pad_half_size[2]])
        eraser_quat = jnp.array([jnp.cos(eraser_yaw / 2), 0.0, 0.0, jnp.sin(eraser_yaw / 2)])
        qpos = data.qpos.at[self.tool_qpos_adr:self.tool_qpos_adr + 7].set(jnp.concatenate([eraser_pos, eraser_quat]))
        data = data.replace(qpos=qpos, mocap_pos=data.mocap_pos.at[self.board_mocap].set(board_pos),
                            mocap_quat=data.mocap_quat.at[self.board_mocap].set(board_quat))
        ink = self._ink_strokes(keys[8])
        move_dir = jax.random.uniform(keys[9], (), minval=0.0, maxval=2 * math.pi)
        move_len = uniform(keys[10], c.move_distance)
        k_yaw, k_rewrite, k_colour = jax.random.split(keys[11], 3)
        task_state = {
            "ink": ink, "ink_ever": ink,
            "board_pos0": board_pos, "board_quat0": board_quat,
            # in-plane move (board frame x, y) and turn about the board normal, used by "move"
            "move_offset": move_len * jnp.array([jnp.cos(move_dir), jnp.sin(move_dir)]),
            "move_yaw": jnp.deg2rad(c.move_yaw_deg) * jax.random.uniform(k_yaw, (), minval=-1.0, maxval=1.0),
            "rewrite_key": k_rewrite,
            "disturbed_at": jnp.full((), -1, jnp.int32),  # control step at which the disturbance fired, -1 before
            "colour_scale": 1.0 + c.colour_jitter * jax.random.uniform(k_colour, (3, 3), minval=-1.0, maxval=1.0),
            "eraser_z0": eraser_pos[2],
            "grasped_once": jnp.zeros((), bool), "max_pad_force": jnp.zeros(()), **protective_stop_fields(),
        }
        home_rot = euler_to_matrix(jnp.array([0.0, 0.0, 0.0])) @ jnp.asarray(TCP_IN_GRIPPER, jnp.float32)
        target = jnp.concatenate([jnp.array([0.45, -0.05, 0.25]), matrix_to_rotation_6d(home_rot),
                                  jnp.array([c.robot.max_width])])
        return data, task_state, target

    # ---- dynamics ---------------------------------------------------------------------------------
    def board_pose(self, task_state: dict, step: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Board centre (3,) and quaternion (4,) at control step ``step`` (the move disturbance applied)."""
        frac = jnp.zeros(())
        if "move" in self.cfg.disturbance:
            since = step - task_state["disturbed_at"] + 1
            frac = jnp.where(task_state["disturbed_at"] >= 0, jnp.clip(since / self.move_steps, 0.0, 1.0), 0.0)
        rot0 = quat_to_matrix(task_state["board_quat0"])
        offset = rot0[:, :2] @ (frac * task_state["move_offset"])
        turn = yaw_quat(frac * task_state["move_yaw"])
        return task_state["board_pos0"] + offset, quat_mul(task_state["board_quat0"], turn)

    def disturbance_fires(self, task_state: dict, step: jnp.ndarray) -> jnp.ndarray:
        """() bool: the disturbance fires at control step ``step`` (not yet fired, and the erased fraction of
        the ink ever written has reached ``disturb_erased_fraction`` or ``step`` is ``disturb_time_s``)."""
        due = (erased_fraction(task_state) >= self.cfg.disturb_erased_fraction) | (step >= self.disturb_step)
        return (task_state["disturbed_at"] < 0) & due

    def before_physics(self, state: State) -> State:
        task_state, data = state.task, state.data
        if self.cfg.disturbance == "none":
            return state
        fire = self.disturbance_fires(task_state, state.step)
        task_state = dict(task_state, disturbed_at=jnp.where(fire, state.step, task_state["disturbed_at"]))
        if "rewrite" in self.cfg.disturbance:
            new_ink = self._ink_strokes(task_state["rewrite_key"]) & fire
            task_state = dict(task_state, ink=task_state["ink"] | new_ink, ink_ever=task_state["ink_ever"] | new_ink)
        if "move" in self.cfg.disturbance:
            pos, quat = self.board_pose(task_state, state.step)
            data = data.replace(mocap_pos=data.mocap_pos.at[self.board_mocap].set(pos),
                                mocap_quat=data.mocap_quat.at[self.board_mocap].set(quat))
        return state.replace(task=task_state, data=data)

    def erase_mask(self, data, force: jnp.ndarray) -> jnp.ndarray:
        """(gx, gy) bool: cells under the pad's bottom face while the pad presses with ``force`` (N)."""
        c = self.cfg
        board_pos, board_rot = data.xpos[self.board_body], data.xmat[self.board_body]
        cells_world = self.cell_centres @ board_rot.T + board_pos
        pad_pos, pad_rot = data.geom_xpos[self.pad_geom], data.geom_xmat[self.pad_geom]
        local = (cells_world - pad_pos) @ pad_rot
        px, py, pz = c.pad_half_size
        under = (jnp.abs(local[..., 0]) <= px) & (jnp.abs(local[..., 1]) <= py)
        near_face = jnp.abs(local[..., 2] + pz) <= c.erase_depth_tolerance
        return under & near_face & (force > c.erase_force_threshold)

    def update_progress(self, task_state, data):
        force = pair_normal_force(data, self.felt_geoms, self.board_geom)
        erased = self.erase_mask(data, force)
        pressing = force + pair_normal_force(data, self.pad_geom, self.table_geom)
        task_state = latch_protective_stop(task_state, pressing, self.cfg.protective_stop_force, data,
                                           self.robot.tcp_site)
        return dict(task_state, ink=task_state["ink"] & ~erased,
                    max_pad_force=jnp.maximum(task_state["max_pad_force"], pressing))

    def step(self, state: State, action: jnp.ndarray) -> State:
        """As ``Task.step``; after a protective stop the arm holds the pose where it stopped."""
        state = super().step(state, hold_if_stopped(state.task, action))
        lifted = state.data.xpos[self.tool_body][2] > state.task["eraser_z0"] + self.cfg.lift_height
        grasped = state.task["grasped_once"] | (lifted & state.info["grasp_active"])
        state = state.replace(task=dict(state.task, grasped_once=grasped))
        return state.replace(metrics=self.task_metrics(state))

    # ---- metrics and paint ------------------------------------------------------------------------
    def task_metrics(self, state: State) -> dict:
        c = self.cfg
        erased = erased_fraction(state.task)
        score = jnp.where(erased >= c.full_threshold, 1.0, jnp.where(erased >= c.partial_threshold, 0.5, 0.0))
        on_table = state.data.xpos[self.tool_body][2] < state.task["eraser_z0"] + 0.01
        placed = state.task["grasped_once"] & ~state.info["grasp_active"] & on_table
        return {"progress": erased.astype(jnp.float32), "erased_fraction": erased.astype(jnp.float32),
                "score": score.astype(jnp.float32), "asr_grasp": state.task["grasped_once"].astype(jnp.float32),
                "asr_wipe": (erased >= c.partial_threshold).astype(jnp.float32),
                "placed": placed.astype(jnp.float32),
                "protective_stop": state.task["stopped"].astype(jnp.float32),
                "success": ((score >= 1.0) & placed & ~state.task["stopped"]).astype(jnp.float32),
                "max_pad_force": state.task["max_pad_force"].astype(jnp.float32)}

    def tcp_height_above_pad(self, grasp_pos: jnp.ndarray, grasp_rot: jnp.ndarray) -> jnp.ndarray:
        """() m: the TCP (fingertip centre) above the pad's bottom face along the gripper's z axis, for the
        gripper->eraser pose ``grasp_pos`` (3,) m, ``grasp_rot`` (3, 3) in the gripper frame."""
        return self.tcp_height_above(jnp.array([0.0, 0.0, -self.cfg.pad_half_size[2]]), grasp_pos, grasp_rot)

    def coarse_progress(self, state: State) -> jnp.ndarray:
        """(bx * by,) for ``progress_blocks`` (bx, by) (default 4 x 2 of the 16 x 10 ink cells): each block's
        fraction still inked, or with ``progress_pool="any"`` 1.0 where any of its cells is inked; row-major."""
        pooled = pool_cells(state.task["ink"], tuple(self.cfg.progress_blocks))
        return (pooled > 0).astype(jnp.float32) if self.cfg.progress_pool == "any" else pooled

    def episode_diagnostics(self, state: State) -> dict:
        """``grasp_height`` (m): ``tcp_height_above_pad`` of the last grasp that closed (the experts grasp
        at 0.068 top, 0.054 middle, 0.040 bottom); NaN if none closed. It sets how deep a target must go
        to press the board, which the camera sees only coarsely."""
        height = self.tcp_height_above_pad(state.info["grasp_pos"], quat_to_matrix(state.info["grasp_quat"]))
        closed = jnp.any(state.info["grasp_pos"] != 0.0)
        return {"grasp_height": jnp.where(closed, height, jnp.nan).astype(jnp.float32)}

    def paint(self, state, hit_points_world, geom_ids, base_rgb):
        c = self.cfg
        data, task_state = state.data, state.task
        scale = task_state["colour_scale"]
        rgb = base_rgb
        for row, geom in enumerate((self.board_geom, self.pad_geom, self.table_geom)):
            rgb = jnp.where((geom_ids == geom)[:, None], jnp.clip(rgb * scale[row], 0.0, 1.0), rgb)
        board_pos, board_rot = data.xpos[self.board_body], data.xmat[self.board_body]
        local = (hit_points_world - board_pos) @ board_rot
        gx, gy = c.ink_grid
        hx, hy = c.ink_half_extent
        ix = jnp.floor((local[:, 0] + hx) / (2 * hx) * gx).astype(jnp.int32)
        iy = jnp.floor((local[:, 1] + hy) / (2 * hy) * gy).astype(jnp.int32)
        inside = (ix >= 0) & (ix < gx) & (iy >= 0) & (iy < gy) & (local[:, 2] > c.board_half_size[2] - 1e-3)
        inked = task_state["ink"][jnp.clip(ix, 0, gx - 1), jnp.clip(iy, 0, gy - 1)] & inside
        ink_rgb = jnp.array([0.05, 0.1, 0.45], rgb.dtype)
        return jnp.where((inked & (geom_ids == self.board_geom))[:, None], ink_rgb, rgb)


class WipeGeneralTask(WipeTask):
    """``wipe`` with the board at a random tilt, height and yaw; disturbances selectable."""

    name = "wipe_general"

    @classmethod
    def default_config(cls) -> WipeConfig:
        return WipeConfig(general=True)


def make_wipe(**overrides) -> WipeTask:
    return WipeTask(replace_config(WipeTask.default_config(), overrides))


def make_wipe_general(**overrides) -> WipeGeneralTask:
    return WipeGeneralTask(replace_config(WipeGeneralTask.default_config(), overrides))
