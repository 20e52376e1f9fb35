"""The robot: a 6-DoF Cartesian wrist (3 slides + 3 hinges) carrying a parallel two-finger gripper.

Everything robot-specific lives here so that a 7-DoF arm with differential IK can replace it behind the
same interface: an MJCF fragment builder, ``ctrl_from_target``, ``tcp_pose``, ``gripper_width`` and the
F/T sensor addresses.

Kinematics. The wrist body carries slides along world x, y, z followed by hinges about z, y, x (MuJoCo
applies joints of one body in order, each in the frame left by the previous one), so the wrist rotation
is ``Rz(q_rz) @ Ry(q_ry) @ Rx(q_rx)`` — the ``foarjax.common.geometry.euler_to_matrix`` convention.
Beyond the flange (the ``ft_site`` where the F/T sensor sits) the ``gripper`` body holds the palm and two
fingers sliding along the gripper y axis. The TCP site sits between the fingertips' centres; its frame is
the gripper frame turned 180 deg about x, so TCP z points along the approach direction (down at home).

Servos. Position servos at physics rate, stiffness ``kp_pos`` N/m on the slides (3000 N/m: a target
3 mm inside a rigid surface presses with about 9 N) and ``kp_rot`` N·m/rad on the hinges, critically
damped for the carried mass. Robot bodies are gravity compensated (as a real arm controller does); the
F/T sensor still measures the gripper's and tool's weight because compensation acts at the joints.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from foarjax.common.geometry import rotation_6d_to_matrix

# TCP frame in the gripper frame: rotation by pi about x (z points out of the palm, between the fingers)
TCP_IN_GRIPPER = np.diag([1.0, -1.0, -1.0])

JOINT_NAMES = ("wrist_x", "wrist_y", "wrist_z", "wrist_rz", "wrist_ry", "wrist_rx", "finger_left", "finger_right")


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Static robot parameters. Lengths in m, masses in kg, gains in N/m, N·s/m, N·m/rad, N·m·s/rad."""

    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.35)  # wrist origin at zero joint positions, world
    kp_pos: float = 3000.0
    kv_pos: float = 150.0
    kp_rot: float = 150.0
    kv_rot: float = 6.0
    kp_finger: float = 800.0
    kv_finger: float = 10.0
    finger_force_limit: float = 20.0  # N, per finger
    max_width: float = 0.08  # m, finger opening
    tcp_depth: float = 0.12  # m, flange -> TCP along the approach axis
    palm_mass: float = 0.6
    finger_mass: float = 0.05
    finger_half_size: tuple[float, float, float] = (0.012, 0.005, 0.012)  # x, y (thickness), z
    finger_friction: float = 1.5


@dataclasses.dataclass(frozen=True)
class RobotXml:
    """MJCF pieces a scene inserts into its sections."""

    worldbody: str
    actuator: str
    sensor: str


def robot_mjcf(cfg: RobotConfig) -> RobotXml:
    """MJCF fragments of the wrist, gripper, servos and the flange F/T sensor (geoms don't collide by
    default: scenes add explicit ``<pair>``s with the finger geoms ``finger_left``/``finger_right``)."""
    bx, by, bz = cfg.base_pos
    fx, fy, fz = cfg.finger_half_size
    finger_z = -cfg.tcp_depth
    half_range = cfg.max_width / 2
    link_half = (cfg.tcp_depth - 0.05 - fz) / 2  # visual link from the palm down to the fingertip pad
    link_z = fz + link_half
    worldbody = f"""
    <body name="wrist" pos="{bx} {by} {bz}" gravcomp="1">
      <joint name="wrist_x" type="slide" axis="1 0 0" range="-1 1" armature="0.1"/>
      <joint name="wrist_y" type="slide" axis="0 1 0" range="-1 1" armature="0.1"/>
      <joint name="wrist_z" type="slide" axis="0 0 1" range="-1 1" armature="0.1"/>
      <joint name="wrist_rz" type="hinge" axis="0 0 1" armature="0.01"/>
      <joint name="wrist_ry" type="hinge" axis="0 1 0" armature="0.01"/>
      <joint name="wrist_rx" type="hinge" axis="1 0 0" armature="0.01"/>
      <geom name="flange" type="box" size="0.03 0.03 0.02" pos="0 0 0.02" mass="0.4" rgba="0.3 0.3 0.35 1"
            contype="0" conaffinity="0"/>
      <body name="gripper" gravcomp="1">
        <site name="ft_site" size="0.005"/>
        <geom name="palm" type="box" size="0.025 0.05 0.02" pos="0 0 -0.03" mass="{cfg.palm_mass}"
              rgba="0.2 0.2 0.25 1" contype="0" conaffinity="0"/>
        <site name="tcp" pos="0 0 {finger_z}" quat="0 1 0 0" size="0.004"/>
        <body name="finger_left" pos="0 0 {finger_z}" gravcomp="1">
          <joint name="finger_left" type="slide" axis="0 1 0" range="0 {half_range}" armature="0.01"/>
          <geom name="finger_left" type="box" size="{fx} {fy} {fz}" pos="0 {fy} 0" mass="{cfg.finger_mass}"
                friction="{cfg.finger_friction} 0.01 0.001" rgba="0.15 0.15 0.15 1" contype="0" conaffinity="0"/>
          <geom name="finger_left_link" type="box" size="0.008 0.004 {link_half}" pos="0 {fy} {link_z}" mass="0.01"
                rgba="0.2 0.2 0.25 1" contype="0" conaffinity="0"/>
        </body>
        <body name="finger_right" pos="0 0 {finger_z}" gravcomp="1">
          <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {half_range}" armature="0.01"/>
          <geom name="finger_right" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} 0" mass="{cfg.finger_mass}"
                friction="{cfg.finger_friction} 0.01 0.001" rgba="0.15 0.15 0.15 1" contype="0" conaffinity="0"/>
          <geom name="finger_right_link" type="box" size="0.008 0.004 {link_half}" pos="0 -{fy} {link_z}" mass="0.01"
                rgba="0.2 0.2 0.25 1" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>"""
    flim = cfg.finger_force_limit
    actuator = "\n".join(
        [f'    <position name="{j}" joint="{j}" kp="{cfg.kp_pos}" kv="{cfg.kv_pos}"/>' for j in JOINT_NAMES[:3]]
        + [f'    <position name="{j}" joint="{j}" kp="{cfg.kp_rot}" kv="{cfg.kv_rot}"/>' for j in JOINT_NAMES[3:6]]
        + [f'    <position name="{j}" joint="{j}" kp="{cfg.kp_finger}" kv="{cfg.kv_finger}" '
           f'forcerange="{-flim} {flim}" forcelimited="true"/>' for j in JOINT_NAMES[6:]])
    sensor = '    <force name="ft_force" site="ft_site"/>\n    <torque name="ft_torque" site="ft_site"/>'
    return RobotXml(worldbody=worldbody, actuator=actuator, sensor=sensor)


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Integer addresses into a compiled model (host ints, static under jit)."""

    qpos_adr: tuple[int, ...]  # the 8 robot joints, in JOINT_NAMES order
    qvel_adr: tuple[int, ...]
    actuator_ids: tuple[int, ...]
    ft_adr: int  # sensordata[ft_adr:ft_adr + 6] = force (3) then torque (3), sensor frame
    ft_site: int
    tcp_site: int
    gripper_body: int
    finger_geoms: tuple[int, int]


def robot_index(mj_model) -> RobotIndex:
    """Addresses of the robot's joints, actuators, sites and sensor in a compiled ``mujoco.MjModel``."""
    import mujoco

    def jid(name):
        return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def oid(kind, name):
        i = mujoco.mj_name2id(mj_model, kind, name)
        if i < 0:
            raise ValueError(f"model has no {kind.name} named {name!r}")
        return i

    force_id = oid(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
    torque_id = oid(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
    if mj_model.sensor_adr[torque_id] != mj_model.sensor_adr[force_id] + 3:
        raise ValueError("ft_torque must directly follow ft_force in the sensor list")
    return RobotIndex(
        qpos_adr=tuple(int(mj_model.jnt_qposadr[jid(n)]) for n in JOINT_NAMES),
        qvel_adr=tuple(int(mj_model.jnt_dofadr[jid(n)]) for n in JOINT_NAMES),
        actuator_ids=tuple(oid(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_NAMES),
        ft_adr=int(mj_model.sensor_adr[force_id]),
        ft_site=oid(mujoco.mjtObj.mjOBJ_SITE, "ft_site"),
        tcp_site=oid(mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        gripper_body=oid(mujoco.mjtObj.mjOBJ_BODY, "gripper"),
        finger_geoms=(oid(mujoco.mjtObj.mjOBJ_GEOM, "finger_left"), oid(mujoco.mjtObj.mjOBJ_GEOM, "finger_right")),
    )


def _matrix_to_zyx(rot: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) = Rz(c) Ry(b) Rx(a) -> (..., 3) angles (c, b, a) in radians, |b| < pi/2."""
    b = -jnp.arcsin(jnp.clip(rot[..., 2, 0], -1.0, 1.0))
    a = jnp.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    c = jnp.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return jnp.stack([c, b, a], axis=-1)


def ctrl_from_target(cfg: RobotConfig, target: jnp.ndarray) -> jnp.ndarray:
    """(..., 10) world TCP target (xyz m, 6-D rotation, width m) -> (..., 8) actuator setpoints.

    Yaw is returned in (-pi, pi]; targets whose yaw crosses pi make the wrist turn the long way round,
    so tasks keep tool yaws within (-pi/2, pi/2] (their tools are symmetric under a half turn).
    """
    pos, rot6, width = target[..., :3], target[..., 3:9], target[..., 9]
    rot_tcp = rotation_6d_to_matrix(rot6)
    rot_wrist = rot_tcp @ jnp.asarray(TCP_IN_GRIPPER.T, rot_tcp.dtype)
    tcp_local = jnp.array([0.0, 0.0, -cfg.tcp_depth], rot_tcp.dtype)
    wrist_pos = pos - jnp.einsum("...ij,j->...i", rot_wrist, tcp_local)
    slides = wrist_pos - jnp.asarray(cfg.base_pos, pos.dtype)
    half = jnp.clip(width, 0.0, cfg.max_width)[..., None] / 2
    return jnp.concatenate([slides, _matrix_to_zyx(rot_wrist), half, half], axis=-1)


def tcp_pose(index: RobotIndex, data) -> tuple[jnp.ndarray, jnp.ndarray]:
    """TCP position (3,) m and rotation (3, 3), world frame, from mjx data (after kinematics)."""
    return data.site_xpos[index.tcp_site], data.site_xmat[index.tcp_site]


def gripper_width(index: RobotIndex, data) -> jnp.ndarray:
    """Finger opening () m: distance between the fingers' inner faces."""
    return data.qpos[index.qpos_adr[6]] + data.qpos[index.qpos_adr[7]]


def ft_raw(index: RobotIndex, data) -> jnp.ndarray:
    """(6,) raw force (N) and torque (N·m) at the flange, sensor (= gripper body) frame, from the sensors."""
    return data.sensordata[index.ft_adr:index.ft_adr + 6]


def initial_qpos_for_target(cfg: RobotConfig, target: jnp.ndarray) -> jnp.ndarray:
    """(10,) TCP target -> (8,) robot joint positions that realize it exactly (for resets)."""
    return ctrl_from_target(cfg, target)
