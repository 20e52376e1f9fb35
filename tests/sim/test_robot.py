"""Robot: target -> servo setpoints against MuJoCo C kinematics, tracking, F/T load at rest."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from foarjax.common.geometry import euler_to_matrix, matrix_to_rotation_6d
from foarjax.sim import robot
from foarjax.sim.scene import SceneParts, assemble_scene

CFG = robot.RobotConfig(base_pos=(0.4, 0.0, 0.35))


@pytest.fixture(scope="module")
def model():
    xml = assemble_scene(SceneParts(name="robot_only", worldbody='<geom name="floor" type="plane" size="1 1 0.1"/>'),
                         CFG)
    return mujoco.MjModel.from_xml_string(xml)


def _random_targets(rng, n):
    pos = rng.uniform([0.2, -0.3, 0.05], [0.6, 0.3, 0.4], (n, 3))
    angles = rng.uniform([-0.6, -0.6, -1.5], [0.6, 0.6, 1.5], (n, 3))
    rot = np.asarray(euler_to_matrix(jnp.asarray(angles, jnp.float32)), np.float64) @ robot.TCP_IN_GRIPPER
    width = rng.uniform(0.0, CFG.max_width, (n, 1))
    target = np.concatenate([pos, np.asarray(matrix_to_rotation_6d(jnp.asarray(rot))), width], 1)
    return target.astype(np.float32), rot


def test_setpoints_place_the_tcp_exactly_at_the_target(model):
    index = robot.robot_index(model)
    targets, rots = _random_targets(np.random.default_rng(0), 8)
    ctrl = np.asarray(robot.ctrl_from_target(CFG, jnp.asarray(targets)))
    assert ctrl.shape == (8, 8)
    data = mujoco.MjData(model)
    for target, rot, c in zip(targets, rots, ctrl):
        data.qpos[list(index.qpos_adr)] = c
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.site_xpos[index.tcp_site], target[:3], atol=2e-5)
        np.testing.assert_allclose(data.site_xmat[index.tcp_site].reshape(3, 3), rot, atol=2e-5)
        np.testing.assert_allclose(data.qpos[index.qpos_adr[6]] + data.qpos[index.qpos_adr[7]], target[9], atol=1e-6)


def test_servos_track_targets_after_settling(model):
    index = robot.robot_index(model)
    targets, rots = _random_targets(np.random.default_rng(1), 3)
    data = mujoco.MjData(model)
    for target, rot in zip(targets, rots):
        data.ctrl[list(index.actuator_ids)] = np.asarray(robot.ctrl_from_target(CFG, jnp.asarray(target)))
        for _ in range(750):  # 1.5 s
            mujoco.mj_step(model, data)
        assert np.linalg.norm(data.site_xpos[index.tcp_site] - target[:3]) < 1e-3
        rot_err = data.site_xmat[index.tcp_site].reshape(3, 3).T @ rot
        assert np.arccos(np.clip((np.trace(rot_err) - 1) / 2, -1, 1)) < 0.01


def test_ft_at_rest_is_the_gripper_weight_in_the_sensor_frame(model):
    index = robot.robot_index(model)
    target, _ = _random_targets(np.random.default_rng(2), 1)
    data = mujoco.MjData(model)
    data.qpos[list(index.qpos_adr)] = np.asarray(robot.ctrl_from_target(CFG, jnp.asarray(target[0])))
    data.ctrl[list(index.actuator_ids)] = data.qpos[list(index.qpos_adr)]
    for _ in range(500):
        mujoco.mj_step(model, data)
    # everything beyond the flange: the gripper body's subtree
    bodies = [b for b in range(model.nbody) if _is_in_subtree(model, b, index.gripper_body)]
    mass = model.body_mass[bodies].sum()
    com = (model.body_mass[bodies, None] * data.xipos[bodies]).sum(0) / mass
    g = -model.opt.gravity[2]
    force_world = np.array([0.0, 0.0, mass * g])  # the flange holds the gripper up
    torque_world = np.cross(com - data.site_xpos[index.ft_site], force_world)
    rot = data.site_xmat[index.ft_site].reshape(3, 3)
    reading = np.asarray(robot.ft_raw(index, data))
    np.testing.assert_allclose(reading[:3], rot.T @ force_world, atol=2e-3)
    np.testing.assert_allclose(reading[3:], rot.T @ torque_world, atol=2e-4)
    assert abs(np.linalg.norm(reading[:3]) - mass * g) < 2e-3


def _is_in_subtree(model, body, root):
    while body > 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def test_gripper_width_and_tcp_pose_read_mjx_style_data(model):
    index = robot.robot_index(model)
    data = mujoco.MjData(model)
    data.qpos[index.qpos_adr[6]], data.qpos[index.qpos_adr[7]] = 0.012, 0.02
    mujoco.mj_kinematics(model, data)
    assert float(robot.gripper_width(index, data)) == pytest.approx(0.032)
    pos, rot = robot.tcp_pose(index, data)
    np.testing.assert_allclose(pos, data.site_xpos[index.tcp_site])


def test_width_is_clipped_to_the_finger_range():
    target = np.zeros(10, np.float32)
    target[3], target[7] = 1.0, 1.0
    target[9] = 0.5
    ctrl = np.asarray(robot.ctrl_from_target(CFG, jnp.asarray(target)))
    np.testing.assert_allclose(ctrl[6:], CFG.max_width / 2)


def test_robot_index_names_a_missing_sensor():
    xml = assemble_scene(SceneParts(name="x", worldbody=""), CFG).replace('<torque name="ft_torque" site="ft_site"/>', "")
    with pytest.raises(ValueError, match="ft_torque"):
        robot.robot_index(mujoco.MjModel.from_xml_string(xml))
