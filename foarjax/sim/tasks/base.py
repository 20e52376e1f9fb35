"""Task framework: the ``State`` pytree and the ``Task`` base class (Playground-style pure reset/step).

A task subclass supplies its scene, its randomized reset, its progress model and its metrics; the base
class runs the physics: one 10 Hz control step = 50 physics steps of 2 ms inside one ``lax.scan``, the
robot's servo setpoints interpolated linearly from the previous target to the new one, F/T samples at
100 Hz, and the grasp weld.

Grasp weld. Friction alone does not hold a tool reliably at MJX's few solver iterations, so each scene
declares ``<weld name="grasp_weld" body1="gripper" body2=TOOL active="false"/>``. After a control step in
which both fingers touch the tool's handle while the commanded width is below the handle width, the weld
switches on holding the *actual* relative pose at that moment (stored per env in ``info``; the model's
``eq_data`` row is rebuilt from it inside ``step``); commanding a width above the handle width plus
``release_margin`` switches it off.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from foarjax.common.checks import check_array
from foarjax.common.geometry import matrix_to_rotation_6d, quat_conj, quat_mul, quat_to_matrix
from foarjax.sim import robot as robot_lib
from foarjax.sim.scene import FT_PER_CONTROL, FT_STRIDE, SUBSTEPS, SceneParts, assemble_scene


# independent random streams drawn from the episode key
FT_NOISE_STREAM, LIGHTING_STREAM = 0, 1


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """One environment's state (vmap it for a batch).

    data: mjx.Data. task: the task's progress pytree. ft_window: (10, 6) raw F/T of the last control step
    at 100 Hz, sensor frame, N and N·m (load included, no bias/noise). ft_quat: (10, 4) sensor orientation
    (w, x, y, z) in the world at those samples. ft_bias: (6,) this episode's sensor bias. key: PRNG key.
    step: () int32 control steps taken. prev_target: (10,) last TCP target (world xyz, 6-D rot, width).
    metrics: dict of () float32. info: dict of per-env bookkeeping (grasp weld pose, flags).
    """

    data: Any
    task: Any
    ft_window: jnp.ndarray
    ft_quat: jnp.ndarray
    ft_bias: jnp.ndarray
    key: jnp.ndarray
    step: jnp.ndarray
    prev_target: jnp.ndarray
    metrics: dict
    info: dict

    def replace(self, **changes) -> "State":
        return dataclasses.replace(self, **changes)


def contact_normal_forces(data) -> jnp.ndarray:
    """(ncon,) normal force (N, >= 0) of every contact slot, decoded from the pyramidal efc forces."""
    contact = data._impl.contact
    adr, dim = np.asarray(contact.efc_address), np.asarray(contact.dim)
    if adr.size == 0:
        return jnp.zeros((0,), jnp.float32)
    rows = np.where(dim == 1, 1, 2 * (dim - 1))
    width = int(rows.max())
    index = adr[:, None] + np.arange(width)[None, :]
    valid = (np.arange(width)[None, :] < rows[:, None]) & (adr[:, None] >= 0)
    forces = data._impl.efc_force[np.where(valid, index, 0)]
    return jnp.sum(jnp.where(valid, forces, 0.0), axis=1)


def pair_normal_force(data, geom_a, geom_b) -> jnp.ndarray:
    """() total normal force (N) between two geoms (or two groups: tuples of ids) over all contact points."""
    contact = data._impl.contact
    group_a, group_b = jnp.atleast_1d(jnp.asarray(geom_a)), jnp.atleast_1d(jnp.asarray(geom_b))
    g1, g2 = contact.geom1[:, None], contact.geom2[:, None]
    in_a1, in_a2 = jnp.any(g1 == group_a, -1), jnp.any(g2 == group_a, -1)
    in_b1, in_b2 = jnp.any(g1 == group_b, -1), jnp.any(g2 == group_b, -1)
    match = (in_a1 & in_b2) | (in_b1 & in_a2)
    return jnp.sum(jnp.where(match & (contact.dist < 0), contact_normal_forces(data), 0.0))


def protective_stop_fields() -> dict:
    """Task-state fields of the arm's protective stop: ``stopped`` () bool, ``stop_target`` (10,) hold pose."""
    return {"stopped": jnp.zeros((), bool), "stop_target": jnp.zeros(10)}


def latch_protective_stop(task_state: dict, force: jnp.ndarray, limit: float, data, tcp_site: int) -> dict:
    """The protective stop of a collaborative arm: once the contact ``force`` (N) exceeds ``limit`` the
    task state records ``stopped`` and the TCP pose of that moment (gripper closed) as ``stop_target``."""
    trip = (force > limit) & ~task_state["stopped"]
    hold = jnp.concatenate([data.site_xpos[tcp_site], matrix_to_rotation_6d(data.site_xmat[tcp_site]), jnp.zeros(1)])
    return dict(task_state, stopped=task_state["stopped"] | trip,
                stop_target=jnp.where(trip, hold, task_state["stop_target"]))


def hold_if_stopped(task_state: dict, action: jnp.ndarray) -> jnp.ndarray:
    """(10,) the commanded target, or the stop pose once the protective stop has latched."""
    return jnp.where(task_state["stopped"], task_state["stop_target"], action)


def splits_evenly(shape: tuple[int, ...], blocks: tuple[int, ...]) -> bool:
    """Whether a grid of ``shape`` cells splits into ``blocks`` equal blocks (one positive divisor per axis)."""
    return len(blocks) == len(shape) and all(b >= 1 and n % b == 0 for n, b in zip(shape, blocks))


def pool_cells(cells: jnp.ndarray, blocks: tuple[int, ...]) -> jnp.ndarray:
    """(prod(blocks),) float32: the fraction of True cells in each of ``blocks`` equal blocks of a boolean
    cell grid (each grid axis must divide evenly by its block count), row-major."""
    if not splits_evenly(cells.shape, blocks):
        raise ValueError(f"pool_cells: grid {cells.shape} does not split into {blocks} equal blocks")
    split = [d for n, b in zip(cells.shape, blocks) for d in (b, n // b)]
    return jnp.mean(cells.reshape(split).astype(jnp.float32), axis=tuple(range(1, 2 * cells.ndim, 2))).reshape(-1)


def pair_touching(data, geom_a: int, geom_b: int) -> jnp.ndarray:
    """() bool: the two geoms have a contact with penetration (dist < 0)."""
    contact = data._impl.contact
    g1, g2 = contact.geom1, contact.geom2
    match = ((g1 == geom_a) & (g2 == geom_b)) | ((g1 == geom_b) & (g2 == geom_a))
    return jnp.any(match & (contact.dist < 0))


class Task:
    """Base class. Subclasses set ``name`` and implement the ``_hooks`` documented below.

    Scene requirements: a free tool body named by ``tool_body_name`` with a handle geom
    ``tool_handle_geom_name`` of width ``handle_width`` (m, across the fingers) and the grasp weld.
    """

    name = "base"
    tool_body_name = "tool"
    tool_handle_geom_name = "handle"
    handle_width = 0.03
    release_margin = 0.005

    def __init__(self, cfg):
        self.cfg = cfg
        self.robot_cfg = cfg.robot
        self.xml = assemble_scene(self.scene_parts(), self.robot_cfg)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.robot = robot_lib.robot_index(self.mj_model)
        self.tool_body = self._id(mujoco.mjtObj.mjOBJ_BODY, self.tool_body_name)
        self.handle_geom = self._id(mujoco.mjtObj.mjOBJ_GEOM, self.tool_handle_geom_name)
        self.weld_id = self._id(mujoco.mjtObj.mjOBJ_EQUALITY, "grasp_weld")
        self.tool_qpos_adr = int(self.mj_model.jnt_qposadr[self.mj_model.body_jntadr[self.tool_body]])
        self.tool_qvel_adr = int(self.mj_model.jnt_dofadr[self.mj_model.body_jntadr[self.tool_body]])

    def _id(self, kind, name: str) -> int:
        i = mujoco.mj_name2id(self.mj_model, kind, name)
        if i < 0:
            raise ValueError(f"{self.name} scene has no {kind.name[6:].lower()} named {name!r}")
        return i

    # ---- hooks for subclasses -------------------------------------------------------------------
    @classmethod
    def default_config(cls):
        raise NotImplementedError

    def scene_parts(self) -> SceneParts:
        raise NotImplementedError

    def reset_task(self, key: jnp.ndarray, data) -> tuple[Any, Any, jnp.ndarray]:
        """-> (data with randomized qpos/mocap, task state pytree, initial TCP target (10,))."""
        raise NotImplementedError

    def before_physics(self, state: State) -> State:
        """Control-rate events applied before the substeps (disturbances); default: none."""
        return state

    def update_progress(self, task_state: Any, data) -> Any:
        """Progress model, called at every 100 Hz F/T sample inside the physics scan."""
        return task_state

    def task_metrics(self, state: State) -> dict:
        raise NotImplementedError

    def paint(self, state: State, hit_points_world: jnp.ndarray, geom_ids: jnp.ndarray,
              base_rgb: jnp.ndarray) -> jnp.ndarray:
        """(P, 3) world hit points, (P,) geom ids (-1 none), (P, 3) geom colours in [0, 1] -> (P, 3)."""
        return base_rgb

    # ---- the environment --------------------------------------------------------------------------
    def reset(self, key: jnp.ndarray) -> State:
        """Randomized initial state for one environment (jit- and vmap-able)."""
        key, task_key, bias_key = jax.random.split(key, 3)
        data = mjx.make_data(self.mjx_model)
        data, task_state, target = self.reset_task(task_key, data)
        qpos = data.qpos.at[np.array(self.robot.qpos_adr)].set(robot_lib.initial_qpos_for_target(self.robot_cfg, target))
        ctrl = data.ctrl.at[np.array(self.robot.actuator_ids)].set(robot_lib.ctrl_from_target(self.robot_cfg, target))
        data = data.replace(qpos=qpos, ctrl=ctrl, eq_active=jnp.zeros_like(data.eq_active))
        data = mjx.forward(self.mjx_model, data)
        sensor_quat = data.xquat[self.robot.gripper_body]
        state = State(
            data=data, task=task_state,
            ft_window=jnp.tile(robot_lib.ft_raw(self.robot, data), (FT_PER_CONTROL, 1)),
            ft_quat=jnp.tile(sensor_quat, (FT_PER_CONTROL, 1)),
            ft_bias=self.sample_ft_bias(bias_key), key=key, step=jnp.zeros((), jnp.int32),
            prev_target=target,
            metrics={}, info={"grasp_active": jnp.zeros((), bool), "grasp_pos": jnp.zeros(3),
                              "grasp_quat": jnp.array([1.0, 0.0, 0.0, 0.0]),
                              # the tool's pose where the episode put it (seen before any grasp): the state
                              # observation's tool pose, which never follows the tool into the hand
                              "tool_pose0": data.qpos[self.tool_qpos_adr:self.tool_qpos_adr + 7]})
        return state.replace(metrics=self.task_metrics(state))

    def sample_ft_bias(self, key: jnp.ndarray) -> jnp.ndarray:
        """(6,) per-episode sensor bias (N, N·m) from the task's F/T sensor config."""
        from foarjax.sim.ft_sensor import sample_ft_bias
        return sample_ft_bias(key, self.cfg.ft)

    def weld_eq_row(self, grasp_pos: jnp.ndarray, grasp_quat: jnp.ndarray) -> jnp.ndarray:
        """(eq_data width,) the grasp weld's parameters: the tool's origin (3,) and orientation (4,) in the
        gripper frame, torque scale 1."""
        row = jnp.zeros(self.mj_model.eq_data.shape[1])
        return row.at[3:6].set(grasp_pos).at[6:10].set(grasp_quat).at[10].set(1.0)

    def _model_with_grasp(self, info: dict):
        """The mjx model with this env's weld pose (body2 origin and orientation in the gripper frame)."""
        row = self.weld_eq_row(info["grasp_pos"], info["grasp_quat"])
        return self.mjx_model.replace(eq_data=self.mjx_model.eq_data.at[self.weld_id].set(row))

    def step(self, state: State, action: jnp.ndarray) -> State:
        """Advance one 10 Hz control step towards ``action`` (10,): world TCP xyz (m), 6-D rotation, width (m)."""
        check_array("action", action, (10,))
        state = self.before_physics(state)
        model = self._model_with_grasp(state.info)
        act_ids = np.array(self.robot.actuator_ids)
        ctrl_from = robot_lib.ctrl_from_target(self.robot_cfg, state.prev_target)
        ctrl_to = robot_lib.ctrl_from_target(self.robot_cfg, action)

        def substep(carry, i):
            data, task_state = carry
            frac = (i + 1).astype(jnp.float32) / SUBSTEPS
            data = data.replace(ctrl=data.ctrl.at[act_ids].set(ctrl_from + frac * (ctrl_to - ctrl_from)))
            data = mjx.step(model, data)
            sample = (i + 1) % FT_STRIDE == 0
            task_state = jax.lax.cond(sample, self.update_progress, lambda t, d: t, task_state, data)
            return (data, task_state), (robot_lib.ft_raw(self.robot, data), data.xquat[self.robot.gripper_body])

        (data, task_state), (ft_all, quat_all) = jax.lax.scan(
            substep, (state.data, state.task), jnp.arange(SUBSTEPS))
        ft_window = ft_all[FT_STRIDE - 1::FT_STRIDE]
        ft_quat = quat_all[FT_STRIDE - 1::FT_STRIDE]
        data, info = self._update_grasp(data, state.info, action[9])
        state = state.replace(data=data, task=task_state, ft_window=ft_window, ft_quat=ft_quat,
                              step=state.step + 1, prev_target=action, info=info)
        return state.replace(metrics=self.task_metrics(state))

    def _update_grasp(self, data, info: dict, commanded_width: jnp.ndarray):
        left, right = self.robot.finger_geoms
        holding = pair_touching(data, left, self.handle_geom) & pair_touching(data, right, self.handle_geom)
        closing = commanded_width < self.handle_width
        release = commanded_width > self.handle_width + self.release_margin
        start = holding & closing & ~info["grasp_active"]
        gripper, tool = self.robot.gripper_body, self.tool_body
        rot_g = data.xmat[gripper]
        rel_pos = rot_g.T @ (data.xpos[tool] - data.xpos[gripper])
        rel_quat = quat_mul(quat_conj(data.xquat[gripper]), data.xquat[tool])
        active = (info["grasp_active"] | start) & ~release
        info = dict(info, grasp_active=active,
                    grasp_pos=jnp.where(start, rel_pos, info["grasp_pos"]),
                    grasp_quat=jnp.where(start, rel_quat, info["grasp_quat"]))
        eq_active = data.eq_active.at[self.weld_id].set(active)
        return data.replace(eq_active=eq_active), info

    # ---- observation helpers ----------------------------------------------------------------------
    def ft_reading(self, state: State) -> jnp.ndarray:
        """(10, 6) what the F/T sensor reported during the last control step: raw load + this episode's
        bias + white noise, sensor frame. The noise key is derived from (episode key, step), so the expert
        and the recorded episode see the same numbers."""
        from foarjax.sim.ft_sensor import read_ft
        key = jax.random.fold_in(jax.random.fold_in(state.key, FT_NOISE_STREAM), state.step)
        return read_ft(self.cfg.ft, state.ft_window, state.ft_bias, key)

    def tcp_target_of(self, state: State) -> jnp.ndarray:
        """(10,) the current TCP pose and width as a target (world frame)."""
        pos, rot = robot_lib.tcp_pose(self.robot, state.data)
        width = robot_lib.gripper_width(self.robot, state.data)
        return jnp.concatenate([pos, matrix_to_rotation_6d(rot), width[None]])

    def camera_config(self):
        """The task's camera (``foarjax.sim.camera.CameraConfig``)."""
        return self.cfg.camera

    def render(self, state: State, key: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """RGB uint8 (H, W, 3) and depth float32 (H, W) m (0 = no hit) from the task camera.

        Lighting is randomized per episode (drawn from the episode key, so it is constant within an
        episode); ``key`` draws this frame's sensor noise."""
        from foarjax.sim.camera import render_rgbd, sample_lighting

        def paint(hit_points, geom_ids, base_rgb):
            return self.paint(state, hit_points, geom_ids, base_rgb)

        lighting = sample_lighting(jax.random.fold_in(state.key, LIGHTING_STREAM), self.cfg.camera)
        return render_rgbd(self.mjx_model, state.data, self.cfg.camera, key, paint=paint, lighting=lighting)

    # ---- state observation ------------------------------------------------------------------------
    def coarse_progress(self, state: State) -> jnp.ndarray:
        """(K,) float32 the task's visible progress, coarsely (the camera sees it painted); default: the
        progress metric alone. Subclasses pool their cell grids (``pool_cells``)."""
        return jnp.atleast_1d(state.metrics["progress"]).astype(jnp.float32)

    def state_layout(self) -> tuple[tuple[str, int], ...]:
        """The state observation's parts in order, as (name, size); see ``observe_state``."""
        if getattr(self, "_state_layout", None) is None:
            num_mocap = int(self.mj_model.nmocap)
            shape = jax.eval_shape(lambda: self.coarse_progress(self.reset(jax.random.PRNGKey(0)))).shape
            self._state_layout = (("tcp_pos", 3), ("tcp_rot6d", 6), ("gripper_width", 1), ("tool_pos_at_reset", 3),
                                  ("tool_rot6d_at_reset", 6), ("object_pos", 3 * num_mocap),
                                  ("object_rot6d", 6 * num_mocap), ("tcp_in_tool_at_reset", 3),
                                  ("tcp_in_objects", 3 * num_mocap), ("coarse_progress", int(shape[0])))
        return self._state_layout

    @property
    def state_dim(self) -> int:
        """Length of ``observe_state``'s vector."""
        return sum(size for _, size in self.state_layout())

    def observe_state(self, state: State) -> jnp.ndarray:
        """(state_dim,) float32 privileged low-dimensional scene state, world frame, m (``state_layout``):
        the measured TCP pose and finger opening, the tool's pose *at reset*, the current pose of every
        posed object (the task's mocap bodies: board, cucumber, rack, pepper), the TCP position in the frame
        of the tool's reset pose and in each object's frame (functions of the entries before them, given
        because a grasp or a wipe needs exactly these differences to millimetres), and ``coarse_progress``.

        It never holds the tool's pose after a grasp (nor the grasp weld's offset), so where the tool sits
        in the hand (the grasp offset) stays hidden: finding it is what the F/T input is for.
        """
        pos, rot = robot_lib.tcp_pose(self.robot, state.data)
        width = robot_lib.gripper_width(self.robot, state.data)
        tool0 = state.info["tool_pose0"]
        tool0_rot = quat_to_matrix(tool0[3:])
        objects_rot = jax.vmap(quat_to_matrix)(state.data.mocap_quat)  # (K, 3, 3)
        tcp_in_objects = jnp.einsum("kji,kj->ki", objects_rot, pos[None] - state.data.mocap_pos)
        return jnp.concatenate([pos, matrix_to_rotation_6d(rot), width[None], tool0[:3],
                                matrix_to_rotation_6d(tool0_rot), state.data.mocap_pos.reshape(-1),
                                jax.vmap(matrix_to_rotation_6d)(objects_rot).reshape(-1),
                                tool0_rot.T @ (pos - tool0[:3]), tcp_in_objects.reshape(-1),
                                self.coarse_progress(state)]).astype(jnp.float32)

    def metrics(self, state: State) -> dict:
        """Task metrics of ``state`` (dict of () arrays): score, success flags, progress."""
        return self.task_metrics(state)

    def tcp_height_above(self, point_in_tool, grasp_pos: jnp.ndarray, grasp_rot: jnp.ndarray) -> jnp.ndarray:
        """() m: the TCP (fingertip centre) above ``point_in_tool`` (3,) (the tool's frame) along the gripper's
        z axis, for the gripper->tool pose ``grasp_pos`` (3,) m, ``grasp_rot`` (3, 3) in the gripper frame."""
        return -self.robot_cfg.tcp_depth - (grasp_pos + grasp_rot @ jnp.asarray(point_in_tool))[2]

    def episode_diagnostics(self, state: State) -> dict:
        """Per-episode quantities that explain the metrics but are not scores (dict of () float32 arrays,
        NaN where undefined); none by default. Evaluation reports them per episode, not aggregated."""
        return {}
