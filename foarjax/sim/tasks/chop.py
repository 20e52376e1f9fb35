"""``chop``: take the knife from its rack, chop the pepper into pieces along its length, hang the knife back.

Scene (world frame, m): table plane at z = 0; a mocap cutting board; the pepper is a mocap capsule lying
on the board with its axis near world y, visual only (the blade passes through it); the knife is a free
body (a vertical handle over a blade whose edge is horizontal) hanging in a mocap rack, held there by the
``rack_weld`` until grasped and again when hung back within ``place_tolerance``. Contacts (explicit pairs
only): fingers with the handle, blade with the board and the table, handle with the table.

Progress model (pure, separately tested): the pepper's length is split into ``num_bins`` bins. A cut
registers in the bins the blade occupies when the blade edge reaches the board (within
``board_reach_tol``) through the pepper with a board normal force of at least ``cut_force_min``; a
blade that stops above the board, or touches it too lightly, leaves the pieces joined. Segments are the
maximal runs of uncut bins; their normalized length is run length / pepper length (the kerf is lost).
While the edge is inside the pepper a cutting resistance pushes the blade back (``cutting_resistance``,
applied at control rate as an external force on the knife). Pressing the board harder than
``protective_stop_force`` triggers the arm's protective stop, as on a real collaborative arm: the robot
holds still where it is for the rest of the episode. With the wrist servo's 3000 N/m that is about 15 mm
of commanded depth, so a blade-height error of a couple of centimetres (an unknown grasp offset) either
never reaches the board or stops the robot.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from foarjax.common.geometry import matrix_to_rotation_6d, yaw_quat
from foarjax.common.sampling import uniform
from foarjax.sim.camera import CameraConfig
from foarjax.sim.ft_sensor import FTSensorConfig
from foarjax.sim.robot import TCP_IN_GRIPPER, RobotConfig
from foarjax.sim.scene import CONTROL_DT, SceneParts
from foarjax.sim.tasks.base import (State, Task, hold_if_stopped, latch_protective_stop, pair_normal_force,
                                    pool_cells, protective_stop_fields)
from foarjax.sim.tasks.peel import axial_coordinates
from foarjax.sim.tasks.registry import replace_config

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class ChopProgressConfig:
    """Cut-bin model. Lengths in m, forces in N."""

    num_bins: int = 120
    pepper_half_length: float = 0.06
    pepper_radius: float = 0.018
    blade_half_thickness: float = 0.001
    blade_half_length: float = 0.05
    board_reach_tol: float = 0.002
    cut_force_min: float = 8.0
    resistance_force: float = 10.0
    resistance_damping: float = 40.0


def bin_centres(cfg: ChopProgressConfig) -> jnp.ndarray:
    """(num_bins,) float32 axial coordinate of each bin centre, m, from the pepper centre."""
    length = 2.0 * cfg.pepper_half_length
    return -cfg.pepper_half_length + (jnp.arange(cfg.num_bins, dtype=jnp.float32) + 0.5) * (length / cfg.num_bins)


def register_cut(cut: jnp.ndarray, blade_along: jnp.ndarray, blade_lateral: jnp.ndarray,
                 edge_height: jnp.ndarray, board_force: jnp.ndarray, cfg: ChopProgressConfig) -> jnp.ndarray:
    """Mark the bins under the blade as cut if the blade went through the pepper onto the board.

    cut: (num_bins,) bool. blade_along: blade plane's axial coordinate on the pepper, m. blade_lateral:
    horizontal distance of the blade centre from the pepper axis, m (the blade must span the pepper).
    edge_height: blade edge height above the board's top surface, m (negative = pressed in).
    board_force: blade-board normal force, N.
    """
    spans = blade_lateral + cfg.pepper_radius <= cfg.blade_half_length
    through = (edge_height <= cfg.board_reach_tol) & (board_force >= cfg.cut_force_min) & spans
    under_blade = jnp.abs(bin_centres(cfg) - blade_along) <= cfg.blade_half_thickness
    return cut | (under_blade & through)


def segments(cut: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Pieces of the pepper from its cut bins.

    cut: (N,) bool. Returns (count int32, normalized lengths (N,) float32 padded with 0, mask (N,) bool,
    True for the ``count`` real segments in order along the pepper).
    """
    num_bins = cut.shape[-1]
    uncut = ~cut
    previous_uncut = jnp.concatenate([jnp.zeros((1,), bool), uncut[:-1]])
    starts = uncut & ~previous_uncut
    segment_id = jnp.where(uncut, jnp.cumsum(starts) - 1, num_bins)
    bins_per_segment = jax.ops.segment_sum(uncut.astype(jnp.float32), segment_id, num_segments=num_bins + 1)
    count = jnp.sum(starts).astype(jnp.int32)
    mask = jnp.arange(num_bins) < count
    return count, jnp.where(mask, bins_per_segment[:num_bins] / num_bins, 0.0), mask


def segment_stats(cut: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """Paper metrics: number of segments, mean and std (population) of the normalized segment lengths."""
    count, lengths, mask = segments(cut)
    n = jnp.maximum(count, 1).astype(jnp.float32)
    mean = jnp.sum(lengths) / n
    var = jnp.sum(jnp.where(mask, (lengths - mean) ** 2, 0.0)) / n
    return {"num_segments": count, "norm_length_mean": mean, "norm_length_std": jnp.sqrt(var)}


def cutting_resistance(edge_height: jnp.ndarray, edge_speed_down: jnp.ndarray, blade_along: jnp.ndarray,
                       blade_lateral: jnp.ndarray, cfg: ChopProgressConfig) -> jnp.ndarray:
    """Upward resistance on the blade while its edge is inside the pepper, N (scalar >= 0).

    edge_height: above the board top, m; edge_speed_down: downward edge speed, m/s. The pepper is a
    horizontal capsule lying on the board, so it occupies heights [0, 2 * pepper_radius].
    """
    inside = ((edge_height > 0.0) & (edge_height < 2.0 * cfg.pepper_radius)
              & (jnp.abs(blade_along) <= cfg.pepper_half_length) & (blade_lateral <= cfg.blade_half_length))
    force = cfg.resistance_force + cfg.resistance_damping * jnp.maximum(edge_speed_down, 0.0)
    return jnp.where(inside, force, 0.0)


@dataclasses.dataclass(frozen=True)
class ChopConfig:
    """Static chop task parameters. Ranges are (low, high), uniform; lengths m, angles deg, forces N.

    The knife's frame has its origin at the handle centre, z up the handle, x along the blade; the blade
    (half length ``progress.blade_half_length``, half thickness ``progress.blade_half_thickness``) hangs
    below the handle with its edge ``handle_half_size[2] + 2 * blade_half_height`` below the origin.
    """

    robot: RobotConfig = RobotConfig(base_pos=(0.45, 0.0, 0.35))
    ft: FTSensorConfig = FTSensorConfig()
    camera: CameraConfig = CameraConfig()
    progress: ChopProgressConfig = ChopProgressConfig()
    episode_steps: int = 340  # T_max, control steps of 0.1 s
    planned_cuts: int = 4  # score = cuts made / planned_cuts (the paper's oracle: 5 segments)
    board_half_size: Vec3 = (0.15, 0.11, 0.01)
    board_x: Vec2 = (0.50, 0.58)
    board_y: Vec2 = (-0.06, 0.0)
    board_yaw_deg: Vec2 = (-10.0, 10.0)
    pepper_offset: Vec2 = (-0.02, 0.02)  # pepper centre along the board's x from the board centre
    pepper_yaw_deg: Vec2 = (-15.0, 15.0)  # about the nominal axis along world y
    rack_x: Vec2 = (0.40, 0.48)
    rack_y: Vec2 = (0.17, 0.23)
    rack_yaw_deg: Vec2 = (-20.0, 20.0)
    hang_height: float = 0.16
    handle_half_size: Vec3 = (0.010, 0.012, 0.040)
    blade_half_height: float = 0.025
    handle_mass: float = 0.06
    blade_mass: float = 0.08
    protective_stop_force: float = 45.0
    place_tolerance: float = 0.015
    lift_height: float = 0.03
    colour_jitter: float = 0.08  # per-episode +- change of pepper, knife, board and table colours
    cut_mark_bins: int = 2  # painted cut marks extend this many bins either side of a cut


def blade_edge_in_tool(cfg: ChopConfig) -> jnp.ndarray:
    """(3,) centre of the blade's edge in the knife frame, m."""
    return jnp.array([0.0, 0.0, -cfg.handle_half_size[2] - 2 * cfg.blade_half_height])


class ChopTask(Task):
    name = "chop"
    tool_body_name = "knife"
    tool_handle_geom_name = "knife_handle"

    def __init__(self, cfg: ChopConfig):
        if cfg.planned_cuts < 1:
            raise ValueError(f"planned_cuts must be >= 1, got {cfg.planned_cuts}")
        self.handle_width = 2 * cfg.handle_half_size[1]
        super().__init__(cfg)
        import mujoco
        obj = mujoco.mjtObj
        self.board_body = self._id(obj.mjOBJ_BODY, "board")
        self.board_mocap = int(self.mj_model.body_mocapid[self.board_body])
        self.pepper_body = self._id(obj.mjOBJ_BODY, "pepper")
        self.pepper_mocap = int(self.mj_model.body_mocapid[self.pepper_body])
        self.rack_body = self._id(obj.mjOBJ_BODY, "knife_rack")
        self.rack_mocap = int(self.mj_model.body_mocapid[self.rack_body])
        self.board_geom = self._id(obj.mjOBJ_GEOM, "board")
        self.pepper_geom = self._id(obj.mjOBJ_GEOM, "pepper")
        self.blade_geom = self._id(obj.mjOBJ_GEOM, "knife_blade")
        self.table_geom = self._id(obj.mjOBJ_GEOM, "table")
        self.knife_geoms = (self.handle_geom, self.blade_geom)
        self.rack_weld = self._id(obj.mjOBJ_EQUALITY, "rack_weld")

    @classmethod
    def default_config(cls) -> ChopConfig:
        return ChopConfig()

    def scene_parts(self) -> SceneParts:
        c, p = self.cfg, self.cfg.progress
        hx, hy, hz = c.handle_half_size
        bx, by, bz = c.board_half_size
        h = c.hang_height
        worldbody = f"""
    <geom name="table" type="plane" size="1.5 1.5 0.05" rgba="0.55 0.45 0.35 1" material="default_material"/>
    <body name="board" mocap="true" pos="0.54 -0.03 {bz}" quat="0.7071 0 0 0.7071">
      <geom name="board" type="box" size="{bx} {by} {bz}" rgba="0.8 0.65 0.45 1"/>
    </body>
    <body name="pepper" mocap="true" pos="0.54 -0.03 {2 * bz + p.pepper_radius}" quat="0.7071 0 0 0.7071">
      <geom name="pepper" type="capsule" size="{p.pepper_radius} {p.pepper_half_length}" zaxis="1 0 0"
            rgba="0.8 0.12 0.08 1"/>
    </body>
    <body name="knife_rack" mocap="true" pos="0.44 0.2 0">
      <geom name="rack_base" type="box" size="0.04 0.06 0.005" pos="0 0 0.005" rgba="0.35 0.3 0.3 1"/>
      <geom name="rack_post" type="box" size="0.006 0.006 {h / 2 + 0.03}" pos="-0.06 0 {h / 2 + 0.03}"
            rgba="0.35 0.3 0.3 1"/>
    </body>
    <body name="knife" pos="0.44 0.2 {h}">
      <freejoint name="knife"/>
      <geom name="knife_handle" type="box" size="{hx} {hy} {hz}" mass="{c.handle_mass}" rgba="0.1 0.1 0.1 1"
            friction="1.5 0.01 0.001"/>
      <geom name="knife_blade" type="box" size="{p.blade_half_length} {p.blade_half_thickness} {c.blade_half_height}"
            pos="0 0 {-hz - c.blade_half_height}" mass="{c.blade_mass}" rgba="0.8 0.8 0.85 1"/>
    </body>"""
        contact = """
    <pair geom1="finger_left" geom2="knife_handle"/>
    <pair geom1="finger_right" geom2="knife_handle"/>
    <pair geom1="knife_blade" geom2="board"/>
    <pair geom1="knife_blade" geom2="table"/>
    <pair geom1="knife_handle" geom2="table"/>"""
        equality = f"""
    <weld name="grasp_weld" body1="gripper" body2="knife" active="false" solref="0.004 1"/>
    <weld name="rack_weld" body1="knife_rack" body2="knife" relpose="0 0 {h} 1 0 0 0" solref="0.004 1"/>"""
        return SceneParts(name=self.name, worldbody=worldbody, contact=contact, equality=equality)

    # ---- reset ------------------------------------------------------------------------------------
    def reset_task(self, key, data):
        c = self.cfg
        keys = jax.random.split(key, 10)
        board_yaw = jnp.pi / 2 + jnp.deg2rad(uniform(keys[0], c.board_yaw_deg))
        board_pos = jnp.array([uniform(keys[1], c.board_x), uniform(keys[2], c.board_y), c.board_half_size[2]])
        pepper_yaw = board_yaw + jnp.deg2rad(uniform(keys[3], c.pepper_yaw_deg))
        board_x_axis = jnp.array([jnp.cos(board_yaw), jnp.sin(board_yaw), 0.0])
        pepper_pos = (board_pos + board_x_axis * uniform(keys[4], c.pepper_offset)
                      + jnp.array([0.0, 0.0, c.board_half_size[2] + c.progress.pepper_radius]))
        rack_yaw = jnp.deg2rad(uniform(keys[5], c.rack_yaw_deg))
        rack_pos = jnp.array([uniform(keys[6], c.rack_x), uniform(keys[7], c.rack_y), 0.0])
        tool_pose = jnp.concatenate([rack_pos + jnp.array([0.0, 0.0, c.hang_height]), yaw_quat(rack_yaw)])
        qpos = data.qpos.at[self.tool_qpos_adr:self.tool_qpos_adr + 7].set(tool_pose)
        mocap_pos = (data.mocap_pos.at[self.board_mocap].set(board_pos).at[self.pepper_mocap].set(pepper_pos)
                     .at[self.rack_mocap].set(rack_pos))
        mocap_quat = (data.mocap_quat.at[self.board_mocap].set(yaw_quat(board_yaw))
                      .at[self.pepper_mocap].set(yaw_quat(pepper_yaw)).at[self.rack_mocap].set(yaw_quat(rack_yaw)))
        data = data.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        task_state = {
            "cut": jnp.zeros((c.progress.num_bins,), bool),
            "edge_height": jnp.ones(()),  # at the last control step, for the resistance's damping term
            "in_rack": jnp.ones((), bool), "grasped_once": jnp.zeros((), bool), "placed": jnp.zeros((), bool),
            **protective_stop_fields(), "max_board_force": jnp.zeros(()),
            "colour_scale": 1.0 + c.colour_jitter * jax.random.uniform(keys[8], (4, 3), minval=-1.0, maxval=1.0),
        }
        target = jnp.concatenate([jnp.array([0.45, 0.0, 0.28]), matrix_to_rotation_6d(jnp.asarray(TCP_IN_GRIPPER,
                                                                                                   jnp.float32)),
                                  jnp.array([c.robot.max_width])])
        return data, task_state, target

    # ---- dynamics ---------------------------------------------------------------------------------
    def rack_pose(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Where the hung knife's origin (3,) and orientation quaternion (4,) are, world frame."""
        rack_pos, rack_quat = data.mocap_pos[self.rack_mocap], data.mocap_quat[self.rack_mocap]
        return rack_pos + jnp.array([0.0, 0.0, self.cfg.hang_height]), rack_quat

    def board_top(self, data) -> jnp.ndarray:
        """() height of the board's top face, m (the board lies flat)."""
        return data.xpos[self.board_body][2] + self.cfg.board_half_size[2]

    def blade_on_pepper(self, data) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Blade's axial coordinate on the pepper (m), horizontal distance of the blade centre from the
        pepper axis (m) and edge height above the board (m)."""
        pos, axis = data.xpos[self.pepper_body], data.xmat[self.pepper_body][:, 0]
        centre = data.geom_xpos[self.blade_geom]
        along, _ = axial_coordinates(centre, pos, axis)
        rel = centre - pos - along * axis
        edge = centre[2] - self.cfg.blade_half_height - self.board_top(data)
        return along, jnp.linalg.norm(rel[:2]), edge

    def before_physics(self, state: State) -> State:
        c = self.cfg
        data, task_state = state.data, state.task
        held = state.info["grasp_active"]
        hang_pos, _ = self.rack_pose(data)
        near = jnp.linalg.norm(data.xpos[self.tool_body] - hang_pos) <= c.place_tolerance
        in_rack = ~held & (task_state["in_rack"] | near)
        placed = task_state["placed"] | (task_state["grasped_once"] & ~held & near)
        along, lateral, edge = self.blade_on_pepper(data)
        speed_down = (task_state["edge_height"] - edge) / CONTROL_DT
        resistance = cutting_resistance(edge, speed_down, along, lateral, c.progress)
        # applied at the edge centre, opposing the blade's way down through the pepper
        point = data.geom_xpos[self.blade_geom] - jnp.array([0.0, 0.0, c.blade_half_height])
        force = jnp.array([0.0, 0.0, 1.0]) * resistance
        torque = jnp.cross(point - data.xipos[self.tool_body], force)
        xfrc = data.xfrc_applied.at[self.tool_body].set(jnp.concatenate([force, torque]))
        data = data.replace(eq_active=data.eq_active.at[self.rack_weld].set(in_rack), xfrc_applied=xfrc)
        return state.replace(data=data, task=dict(task_state, in_rack=in_rack, placed=placed, edge_height=edge))

    def update_progress(self, task_state, data):
        c = self.cfg
        along, lateral, edge = self.blade_on_pepper(data)
        force = pair_normal_force(data, self.blade_geom, self.board_geom)
        cut = register_cut(task_state["cut"], along, lateral, edge, force, c.progress)
        task_state = latch_protective_stop(task_state, force, c.protective_stop_force, data, self.robot.tcp_site)
        return dict(task_state, cut=cut, max_board_force=jnp.maximum(task_state["max_board_force"], force))

    def step(self, state: State, action: jnp.ndarray) -> State:
        """As ``Task.step``; after a protective stop the arm holds the pose where it stopped."""
        state = super().step(state, hold_if_stopped(state.task, action))
        hang_pos, _ = self.rack_pose(state.data)
        lifted = state.data.xpos[self.tool_body][2] > hang_pos[2] + self.cfg.lift_height
        grasped = state.task["grasped_once"] | (lifted & state.info["grasp_active"])
        state = state.replace(task=dict(state.task, grasped_once=grasped))
        return state.replace(metrics=self.task_metrics(state))

    # ---- metrics and paint ------------------------------------------------------------------------
    def coarse_progress(self, state: State) -> jnp.ndarray:
        """(12,) the cut fraction of each twelfth of the pepper's length (``num_bins`` bins, axial order)."""
        return pool_cells(state.task["cut"], (12,))

    def task_metrics(self, state: State) -> dict:
        c = self.cfg
        task_state = state.task
        stats = segment_stats(task_state["cut"])
        cuts = jnp.maximum(stats["num_segments"] - 1, 0)
        progress = jnp.minimum(cuts / c.planned_cuts, 1.0).astype(jnp.float32)
        grasped, placed, stopped = task_state["grasped_once"], task_state["placed"], task_state["stopped"]
        return {"progress": progress, "score": progress,
                "num_segments": stats["num_segments"].astype(jnp.float32),
                "norm_length_mean": stats["norm_length_mean"].astype(jnp.float32),
                "norm_length_std": stats["norm_length_std"].astype(jnp.float32),
                "asr_grasp": grasped.astype(jnp.float32), "asr_place": placed.astype(jnp.float32),
                "protective_stop": stopped.astype(jnp.float32),
                "success": (grasped & placed & ~stopped & (cuts >= c.planned_cuts)).astype(jnp.float32),
                "max_board_force": task_state["max_board_force"].astype(jnp.float32)}

    def paint(self, state, hit_points_world, geom_ids, base_rgb):
        p = self.cfg.progress
        data, task_state = state.data, state.task
        scale = task_state["colour_scale"]
        rgb = base_rgb
        groups = ((self.pepper_geom,), self.knife_geoms, (self.board_geom,), (self.table_geom,))
        for row, geoms in enumerate(groups):
            hit = jnp.isin(geom_ids, jnp.asarray(geoms))
            rgb = jnp.where(hit[:, None], jnp.clip(rgb * scale[row], 0.0, 1.0), rgb)
        local = (hit_points_world - data.xpos[self.pepper_body]) @ data.xmat[self.pepper_body]
        half = p.pepper_half_length
        index = jnp.clip(jnp.floor((local[:, 0] + half) / (2 * half) * p.num_bins).astype(jnp.int32), 0, p.num_bins - 1)
        # a kerf is ~2 mm, under a pixel at the default resolution: mark cut_mark_bins either side
        width = 2 * self.cfg.cut_mark_bins + 1
        marked = jnp.convolve(task_state["cut"].astype(jnp.float32), jnp.ones(width), mode="same") > 0.5
        on_cut = (geom_ids == self.pepper_geom) & (jnp.abs(local[:, 0]) <= half) & marked[index]
        return jnp.where(on_cut[:, None], jnp.array([0.95, 0.9, 0.75], rgb.dtype), rgb)


def make_chop(**overrides) -> ChopTask:
    return ChopTask(replace_config(ChopTask.default_config(), overrides))
