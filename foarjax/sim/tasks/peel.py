"""``peel``: grasp the peeler from its rack, peel the skin along the fixed cucumber, hang the peeler back.

Scene (world frame, m): table plane at z = 0; the cucumber is a mocap capsule lying on the table with its
axis near world y (posed per env); the peeler is a free body (handle, shank, blade) that starts hanging in
a mocap rack, held there by the ``rack_weld`` until it is grasped; hung back within ``place_tolerance``
of its rack pose it is held again. Contacts (explicit pairs only): fingers with the handle, blade with the
cucumber, blade and handle with the table. The blade's long side lies across the cucumber; peeling moves
it along the cucumber axis (the gripper's finger axis) pressing down on the top line.

Progress model (pure, separately tested): the cucumber skin is a strip of ``num_cells`` cells along the
cucumber's axis. A cell is *peeled* when, during one update, the blade sweeps over it while moving along
the axis faster than ``min_speed`` with a blade-skin normal force inside ``[force_min, force_max]``.
Below ``force_min`` the blade slides over the skin and nothing happens; above ``force_max`` the blade
digs into the flesh and the cell is *gouged*: a gouged cell never counts as peeled (the strip tears).
With the wrist servo's 3000 N/m the band is about 0.7-6 mm of commanded depth below the skin, so a
blade-height error of a few millimetres (an unknown grasp offset) fails the stroke.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from foarjax.common.geometry import matrix_to_rotation_6d, quat_to_matrix, yaw_quat
from foarjax.common.sampling import uniform
from foarjax.sim.camera import CameraConfig
from foarjax.sim.ft_sensor import FTSensorConfig
from foarjax.sim.robot import TCP_IN_GRIPPER, RobotConfig
from foarjax.sim.scene import SceneParts
from foarjax.sim.tasks.base import State, Task, pair_normal_force, pool_cells
from foarjax.sim.tasks.registry import replace_config

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class PeelProgressConfig:
    """Skin-cell model. Lengths in m, forces in N, speeds in m/s."""

    num_cells: int = 40
    cucumber_half_length: float = 0.08
    force_min: float = 2.0
    force_max: float = 18.0
    min_speed: float = 0.01
    blade_half_thickness: float = 0.004
    max_lateral: float = 0.012


def cell_centres(cfg: PeelProgressConfig) -> jnp.ndarray:
    """(num_cells,) float32 axial coordinate of each skin cell centre, m, from the cucumber centre."""
    length = 2.0 * cfg.cucumber_half_length
    return -cfg.cucumber_half_length + (jnp.arange(cfg.num_cells, dtype=jnp.float32) + 0.5) * (length / cfg.num_cells)


def axial_coordinates(point: jnp.ndarray, origin: jnp.ndarray, axis: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Split ``point - origin`` (…, 3) into the signed distance along unit ``axis`` and the distance from it, m."""
    rel = point - origin
    along = jnp.sum(rel * axis, axis=-1)
    across = jnp.linalg.norm(rel - along[..., None] * axis, axis=-1)
    return along, across


def blade_moving(blade_along_prev: jnp.ndarray, blade_along: jnp.ndarray, dt: float,
                 cfg: PeelProgressConfig) -> jnp.ndarray:
    """() bool: the blade moved along the cucumber at ``min_speed`` or faster over the ``dt`` s interval."""
    return jnp.abs(blade_along - blade_along_prev) >= cfg.min_speed * dt


def peel_skin(peeled: jnp.ndarray, gouged: jnp.ndarray, blade_along_prev: jnp.ndarray, blade_along: jnp.ndarray,
              blade_lateral: jnp.ndarray, normal_force: jnp.ndarray, dt: float,
              cfg: PeelProgressConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """One progress update over an interval of ``dt`` seconds.

    peeled, gouged: (num_cells,) bool. blade_along_prev / blade_along: blade centre's axial coordinate
    (m) at the start / end of the interval. blade_lateral: blade centre's horizontal distance from the
    cucumber's top line, m. normal_force: blade-skin normal force over the interval, N (>= 0).
    Returns the updated (peeled, gouged).
    """
    centres = cell_centres(cfg)
    low = jnp.minimum(blade_along_prev, blade_along) - cfg.blade_half_thickness
    high = jnp.maximum(blade_along_prev, blade_along) + cfg.blade_half_thickness
    swept = (centres >= low) & (centres <= high) & (blade_lateral <= cfg.max_lateral)
    moving = blade_moving(blade_along_prev, blade_along, dt, cfg)
    in_band = (normal_force >= cfg.force_min) & (normal_force <= cfg.force_max)
    gouged = gouged | (swept & (normal_force > cfg.force_max))
    peeled = peeled | (swept & moving & in_band & ~gouged)
    return peeled, gouged


# what the blade does while it touches the skin over the strip, one class per progress update
# (``stroke_part``); the episode's seconds in each are its ``<name>_s`` diagnostics
STROKE_PARTS = ("peel", "light", "slow", "gouge", "off_line")


def stroke_part(blade_along_prev: jnp.ndarray, blade_along: jnp.ndarray, blade_lateral: jnp.ndarray,
                normal_force: jnp.ndarray, dt: float, cfg: PeelProgressConfig, touch: float = 0.1) -> jnp.ndarray:
    """(len(STROKE_PARTS),) float32 one-hot of what one progress update (arguments as ``peel_skin``) does while
    the blade presses the skin (normal force above ``touch`` N) with its centre over the strip (all zeros
    otherwise): ``off_line`` (farther than ``max_lateral`` from the top line), else ``gouge`` (above
    ``force_max``), ``light`` (below ``force_min``: sliding over), ``slow`` (in the band, slower than
    ``min_speed``) or ``peel`` (in the band and moving: the cells it sweeps peel unless gouged)."""
    touching = (normal_force > touch) & (jnp.abs(blade_along) <= cfg.cucumber_half_length)
    moving = blade_moving(blade_along_prev, blade_along, dt, cfg)
    off_line = blade_lateral > cfg.max_lateral
    gouge = ~off_line & (normal_force > cfg.force_max)
    light = ~off_line & (normal_force < cfg.force_min)
    in_band = ~off_line & ~gouge & ~light
    parts = jnp.stack([in_band & moving, light, in_band & ~moving, gouge, off_line])
    return (parts & touching).astype(jnp.float32)


def peeled_fraction(peeled: jnp.ndarray, gouged: jnp.ndarray) -> jnp.ndarray:
    """Fraction of the cucumber's length peeled cleanly, float32 in [0, 1]."""
    return jnp.mean((peeled & ~gouged).astype(jnp.float32))


@dataclasses.dataclass(frozen=True)
class PeelConfig:
    """Static peel task parameters. Ranges are (low, high), uniform; lengths m, angles deg, forces N.

    The peeler's frame has its origin at the handle centre, z up the handle, x along the blade's long
    side; the blade hangs ``handle_half_size[2] + shank_length`` below the handle centre.
    """

    robot: RobotConfig = RobotConfig(base_pos=(0.45, 0.0, 0.35))
    ft: FTSensorConfig = FTSensorConfig()
    camera: CameraConfig = CameraConfig()
    progress: PeelProgressConfig = PeelProgressConfig()
    episode_steps: int = 260  # T_max, control steps of 0.1 s
    cucumber_radius: float = 0.02
    cucumber_x: Vec2 = (0.50, 0.58)
    cucumber_y: Vec2 = (-0.07, 0.0)
    cucumber_yaw_deg: Vec2 = (-15.0, 15.0)  # about the nominal axis along world y
    rack_x: Vec2 = (0.40, 0.48)
    rack_y: Vec2 = (0.17, 0.23)
    rack_yaw_deg: Vec2 = (-20.0, 20.0)
    hang_height: float = 0.16  # handle centre above the rack base
    handle_half_size: Vec3 = (0.010, 0.012, 0.045)
    shank_length: float = 0.040
    blade_half_size: Vec2 = (0.025, 0.002)  # along the blade (x), height (z); thickness from progress
    handle_mass: float = 0.06
    blade_mass: float = 0.02
    blade_friction: float = 0.3
    place_tolerance: float = 0.015  # peeler origin this close to its rack pose is hung back
    lift_height: float = 0.03  # peeler this far above its rack pose while held counts as grasped
    peel_action_fraction: float = 0.1  # ASR peel: at least this fraction peeled
    success_fraction: float = 0.5  # success: grasped, this fraction peeled, hung back
    demo_mean_peeled_fraction: float = 0.86  # score normalizer: this expert's measured demo average
    colour_jitter: float = 0.08  # per-episode +- change of cucumber, peeler and table colours


def blade_bottom_in_tool(cfg: PeelConfig) -> jnp.ndarray:
    """(3,) centre of the blade's bottom face in the peeler frame, m."""
    return jnp.array([0.0, 0.0, -cfg.handle_half_size[2] - cfg.shank_length - 2 * cfg.blade_half_size[1]])


class PeelTask(Task):
    name = "peel"
    tool_body_name = "peeler"
    tool_handle_geom_name = "peeler_handle"

    def __init__(self, cfg: PeelConfig):
        self.handle_width = 2 * cfg.handle_half_size[1]
        super().__init__(cfg)
        import mujoco
        obj = mujoco.mjtObj
        self.cucumber_body = self._id(obj.mjOBJ_BODY, "cucumber")
        self.cucumber_mocap = int(self.mj_model.body_mocapid[self.cucumber_body])
        self.rack_body = self._id(obj.mjOBJ_BODY, "peeler_rack")
        self.rack_mocap = int(self.mj_model.body_mocapid[self.rack_body])
        self.cucumber_geom = self._id(obj.mjOBJ_GEOM, "cucumber")
        self.blade_geom = self._id(obj.mjOBJ_GEOM, "peeler_blade")
        self.table_geom = self._id(obj.mjOBJ_GEOM, "table")
        self.tool_geoms = tuple(self._id(obj.mjOBJ_GEOM, n) for n in ("peeler_handle", "peeler_shank", "peeler_blade"))
        self.rack_weld = self._id(obj.mjOBJ_EQUALITY, "rack_weld")

    @classmethod
    def default_config(cls) -> PeelConfig:
        return PeelConfig()

    def scene_parts(self) -> SceneParts:
        c = self.cfg
        hx, hy, hz = c.handle_half_size
        bx, bz = c.blade_half_size
        by = c.progress.blade_half_thickness
        shank_z = -hz - c.shank_length / 2
        blade_z = -hz - c.shank_length - bz
        r, half = c.cucumber_radius, c.progress.cucumber_half_length
        h = c.hang_height
        worldbody = f"""
    <geom name="table" type="plane" size="1.5 1.5 0.05" rgba="0.55 0.45 0.35 1" material="default_material"/>
    <body name="cucumber" mocap="true" pos="0.54 -0.03 {r}" quat="0.7071 0 0 0.7071">
      <geom name="cucumber" type="capsule" size="{r} {half}" zaxis="1 0 0" rgba="0.15 0.45 0.12 1"/>
    </body>
    <body name="peeler_rack" mocap="true" pos="0.44 0.2 0">
      <geom name="rack_base" type="box" size="0.04 0.04 0.005" pos="0 0 0.005" rgba="0.35 0.3 0.3 1"/>
      <geom name="rack_post" type="box" size="0.006 0.006 {h / 2 + 0.03}" pos="-0.03 0 {h / 2 + 0.03}"
            rgba="0.35 0.3 0.3 1"/>
      <geom name="rack_arm" type="box" size="0.018 0.006 0.004" pos="-0.015 0 {h + 0.05}" rgba="0.35 0.3 0.3 1"/>
    </body>
    <body name="peeler" pos="0.44 0.2 {h}">
      <freejoint name="peeler"/>
      <geom name="peeler_handle" type="box" size="{hx} {hy} {hz}" mass="{c.handle_mass}" rgba="0.85 0.3 0.1 1"
            friction="1.5 0.01 0.001"/>
      <geom name="peeler_shank" type="box" size="0.004 0.004 {c.shank_length / 2}" pos="0 0 {shank_z}" mass="0.005"
            rgba="0.7 0.7 0.72 1"/>
      <geom name="peeler_blade" type="box" size="{bx} {by} {bz}" pos="0 0 {blade_z}" mass="{c.blade_mass}"
            rgba="0.75 0.75 0.78 1" friction="{c.blade_friction} 0.005 0.0001"/>
    </body>"""
        contact = """
    <pair geom1="finger_left" geom2="peeler_handle"/>
    <pair geom1="finger_right" geom2="peeler_handle"/>
    <pair geom1="peeler_blade" geom2="cucumber"/>
    <pair geom1="peeler_blade" geom2="table"/>
    <pair geom1="peeler_handle" geom2="table"/>"""
        equality = f"""
    <weld name="grasp_weld" body1="gripper" body2="peeler" active="false" solref="0.004 1"/>
    <weld name="rack_weld" body1="peeler_rack" body2="peeler" relpose="0 0 {h} 1 0 0 0" solref="0.004 1"/>"""
        return SceneParts(name=self.name, worldbody=worldbody, contact=contact, equality=equality)

    # ---- reset ------------------------------------------------------------------------------------
    def reset_task(self, key, data):
        c = self.cfg
        keys = jax.random.split(key, 8)
        cucumber_yaw = jnp.pi / 2 + jnp.deg2rad(uniform(keys[0], c.cucumber_yaw_deg))
        cucumber_pos = jnp.array([uniform(keys[1], c.cucumber_x), uniform(keys[2], c.cucumber_y), c.cucumber_radius])
        rack_yaw = jnp.deg2rad(uniform(keys[3], c.rack_yaw_deg))
        rack_pos = jnp.array([uniform(keys[4], c.rack_x), uniform(keys[5], c.rack_y), 0.0])
        rack_quat = yaw_quat(rack_yaw)
        tool_pose = jnp.concatenate([rack_pos + jnp.array([0.0, 0.0, c.hang_height]), rack_quat])
        qpos = data.qpos.at[self.tool_qpos_adr:self.tool_qpos_adr + 7].set(tool_pose)
        mocap_pos = data.mocap_pos.at[self.cucumber_mocap].set(cucumber_pos).at[self.rack_mocap].set(rack_pos)
        mocap_quat = (data.mocap_quat.at[self.cucumber_mocap].set(yaw_quat(cucumber_yaw))
                      .at[self.rack_mocap].set(rack_quat))
        data = data.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
        n = c.progress.num_cells
        task_state = {
            "peeled": jnp.zeros((n,), bool), "gouged": jnp.zeros((n,), bool),
            "blade_along": jnp.zeros(()), "has_previous": jnp.zeros((), bool),
            "in_rack": jnp.ones((), bool), "grasped_once": jnp.zeros((), bool), "placed": jnp.zeros((), bool),
            "max_blade_force": jnp.zeros(()), "stroke_s": jnp.zeros((len(STROKE_PARTS),)),
            "colour_scale": 1.0 + c.colour_jitter * jax.random.uniform(keys[6], (3, 3), minval=-1.0, maxval=1.0),
        }
        home_rot = jnp.asarray(TCP_IN_GRIPPER, jnp.float32)
        target = jnp.concatenate([jnp.array([0.45, 0.0, 0.28]), matrix_to_rotation_6d(home_rot),
                                  jnp.array([c.robot.max_width])])
        return data, task_state, target

    # ---- dynamics ---------------------------------------------------------------------------------
    def rack_pose(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Where the hung peeler's origin (3,) and orientation quaternion (4,) are, world frame."""
        rack_pos, rack_quat = data.mocap_pos[self.rack_mocap], data.mocap_quat[self.rack_mocap]
        return rack_pos + jnp.array([0.0, 0.0, self.cfg.hang_height]), rack_quat

    def before_physics(self, state: State) -> State:
        data, task_state = state.data, state.task
        held = state.info["grasp_active"]
        hang_pos, _ = self.rack_pose(data)
        near = jnp.linalg.norm(data.xpos[self.tool_body] - hang_pos) <= self.cfg.place_tolerance
        in_rack = ~held & (task_state["in_rack"] | near)
        placed = task_state["placed"] | (task_state["grasped_once"] & ~held & near)
        data = data.replace(eq_active=data.eq_active.at[self.rack_weld].set(in_rack))
        return state.replace(data=data, task=dict(task_state, in_rack=in_rack, placed=placed))

    def blade_on_cucumber(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Blade centre's axial coordinate along the cucumber (m) and horizontal distance from its top line (m)."""
        pos = data.xpos[self.cucumber_body]
        axis = data.xmat[self.cucumber_body][:, 0]
        along, _ = axial_coordinates(data.geom_xpos[self.blade_geom], pos, axis)
        rel = data.geom_xpos[self.blade_geom] - pos - along * axis
        return along, jnp.linalg.norm(rel[:2])

    def update_progress(self, task_state, data):
        along, lateral = self.blade_on_cucumber(data)
        force = pair_normal_force(data, self.blade_geom, self.cucumber_geom)
        previous = jnp.where(task_state["has_previous"], task_state["blade_along"], along)
        peeled, gouged = peel_skin(task_state["peeled"], task_state["gouged"], previous, along, lateral, force,
                                   0.01, self.cfg.progress)
        stroke_s = task_state["stroke_s"] + 0.01 * stroke_part(previous, along, lateral, force, 0.01, self.cfg.progress)
        return dict(task_state, peeled=peeled, gouged=gouged, blade_along=along, has_previous=jnp.ones((), bool),
                    max_blade_force=jnp.maximum(task_state["max_blade_force"], force), stroke_s=stroke_s)

    def step(self, state: State, action: jnp.ndarray) -> State:
        state = super().step(state, action)
        hang_pos, _ = self.rack_pose(state.data)
        lifted = state.data.xpos[self.tool_body][2] > hang_pos[2] + self.cfg.lift_height
        grasped = state.task["grasped_once"] | (lifted & state.info["grasp_active"])
        state = state.replace(task=dict(state.task, grasped_once=grasped))
        return state.replace(metrics=self.task_metrics(state))

    # ---- metrics and paint ------------------------------------------------------------------------
    def coarse_progress(self, state: State) -> jnp.ndarray:
        """(8,) the peeled fraction of each eighth of the skin strip (``num_cells`` cells, axial order)."""
        return pool_cells(state.task["peeled"], (8,))

    def task_metrics(self, state: State) -> dict:
        c = self.cfg
        task_state = state.task
        fraction = peeled_fraction(task_state["peeled"], task_state["gouged"])
        grasped, placed = task_state["grasped_once"], task_state["placed"]
        return {"progress": fraction, "peeled_fraction": fraction,
                "gouged_fraction": jnp.mean(task_state["gouged"].astype(jnp.float32)),
                "score": (fraction / c.demo_mean_peeled_fraction).astype(jnp.float32),
                "asr_grasp": grasped.astype(jnp.float32),
                "asr_peel": (fraction >= c.peel_action_fraction).astype(jnp.float32),
                "placed": placed.astype(jnp.float32),
                "success": (grasped & placed & (fraction >= c.success_fraction)).astype(jnp.float32),
                "max_blade_force": task_state["max_blade_force"].astype(jnp.float32)}

    def episode_diagnostics(self, state: State) -> dict:
        """``grasp_height`` (m): the TCP above the blade's bottom face for the last grasp that closed (the experts
        grasp at about 0.114 top, 0.089 middle, 0.064 bottom; NaN if none closed), which sets how deep a target
        must go for the blade to press the skin; and ``<part>_s`` (s) for each of ``STROKE_PARTS``: the
        episode's time in it while the blade presses the skin over the strip (``stroke_part``)."""
        height = self.tcp_height_above(blade_bottom_in_tool(self.cfg), state.info["grasp_pos"],
                                       quat_to_matrix(state.info["grasp_quat"]))
        closed = jnp.any(state.info["grasp_pos"] != 0.0)
        out = {"grasp_height": jnp.where(closed, height, jnp.nan).astype(jnp.float32)}
        for i, name in enumerate(STROKE_PARTS):
            out[f"{name}_s"] = state.task["stroke_s"][i].astype(jnp.float32)
        return out

    def paint(self, state, hit_points_world, geom_ids, base_rgb):
        c = self.cfg
        data, task_state = state.data, state.task
        scale = task_state["colour_scale"]
        rgb = base_rgb
        for row, geoms in enumerate(((self.cucumber_geom,), self.tool_geoms, (self.table_geom,))):
            hit = jnp.isin(geom_ids, jnp.asarray(geoms))
            rgb = jnp.where(hit[:, None], jnp.clip(rgb * scale[row], 0.0, 1.0), rgb)
        rot = data.xmat[self.cucumber_body]
        local = (hit_points_world - data.xpos[self.cucumber_body]) @ rot
        n, half = c.progress.num_cells, c.progress.cucumber_half_length
        cell = jnp.clip(jnp.floor((local[:, 0] + half) / (2 * half) * n).astype(jnp.int32), 0, n - 1)
        # the peeled strip is the top of the skin, where the blade's width covers it
        on_strip = ((jnp.abs(local[:, 0]) <= half) & (local[:, 2] > 0.6 * c.cucumber_radius)
                    & (geom_ids == self.cucumber_geom))
        flesh = jnp.array([0.78, 0.86, 0.55], rgb.dtype)
        gouge = jnp.array([0.55, 0.45, 0.25], rgb.dtype)
        rgb = jnp.where((on_strip & task_state["peeled"][cell])[:, None], flesh, rgb)
        return jnp.where((on_strip & task_state["gouged"][cell])[:, None], gouge, rgb)


def make_peel(**overrides) -> PeelTask:
    return PeelTask(replace_config(PeelTask.default_config(), overrides))
