"""F/T sensor tests: MJX's raw flange force/torque vs MuJoCo C and the hand-derived static load; bias
and noise statistics vs the config; low-pass vs the continuous-time step response; frame changes."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from foarjax.common.geometry import quat_to_matrix
from foarjax.common import geometry
from foarjax.sim import ft_sensor as fts


def random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def fmt(v):
    return " ".join(f"{x:.6f}" for x in v)


def static_scene(rng):
    """A fixed wrist (random orientation) carrying a gripper (flange site) with a finger beyond it; the
    unrelated spare body only exists because MJX needs at least one degree of freedom."""
    return f"""<mujoco><asset><material name="m"/></asset><worldbody>
      <body name="wrist" pos="0 0 1" quat="{fmt(random_quat(rng))}"><geom type="box" size=".05 .05 .05" mass="3"/>
        <body name="gripper" pos="{fmt(rng.uniform(-0.1, 0.1, 3))}" quat="{fmt(random_quat(rng))}">
          <site name="flange"/>
          <geom type="box" size=".04 .02 .03" pos="{fmt(rng.uniform(-0.05, 0.05, 3))}" mass="{rng.uniform(0.3, 1.0):.4f}"/>
          <body name="finger" pos="{fmt(rng.uniform(-0.1, 0.1, 3))}">
            <geom type="capsule" size=".01 .02" mass="{rng.uniform(0.05, 0.3):.4f}"/></body>
        </body></body>
      <body name="spare" pos="2 0 0"><joint type="slide"/><geom type="sphere" size=".05"/></body>
      </worldbody>
      <sensor><force name="ft_force" site="flange"/><torque name="ft_torque" site="flange"/></sensor></mujoco>"""


PRESS_SCENE = """<mujoco>
  <option timestep="0.002" iterations="50" ls_iterations="20" tolerance="1e-10"/>
  <asset><material name="m"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.01" material="m" contype="1" conaffinity="1"/>
    <body name="wrist" pos="0 0 0.3">
      <joint name="z" type="slide" axis="0 0 1"/>
      <joint name="rx" type="hinge" axis="1 0 0" armature="0.01"/>
      <geom type="box" size=".03 .03 .03" mass="1" contype="0" conaffinity="0"/>
      <body name="gripper" pos="0 0 -0.05">
        <site name="flange"/>
        <geom name="pad" type="capsule" pos="0.01 0 -0.03" euler="0 90 0" size=".015 .03" mass="0.6" contype="2" conaffinity="2"/>
      </body>
    </body>
    <body name="block" pos="0 0 0.05"><freejoint/>
      <geom name="block" type="box" size=".05 .05 .05" mass="0.4" contype="1" conaffinity="3"/></body>
  </worldbody>
  <actuator>
    <position joint="z" kp="3000" kv="200"/>
    <position joint="rx" kp="30" kv="2"/>
  </actuator>
  <sensor><force name="ft_force" site="flange"/><torque name="ft_torque" site="flange"/></sensor>
</mujoco>"""


def raw_force_torque(m, sensordata):
    """(..., 6) raw (force, torque) of the scene's ``ft_force`` and ``ft_torque`` sensors, sensor frame."""
    f_adr, t_adr = (int(m.sensor(name).adr[0]) for name in ("ft_force", "ft_torque"))
    return np.concatenate([np.asarray(sensordata)[..., f_adr:f_adr + 3], np.asarray(sensordata)[..., t_adr:t_adr + 3]],
                          axis=-1)


def raw_c_and_mjx(m, d):
    """Raw (force, torque) of the same state by MuJoCo C (float64) and by MJX."""
    mujoco.mj_forward(m, d)
    c = raw_force_torque(m, d.sensordata)
    mx = mjx.put_model(m)
    dx = jax.jit(mjx.forward)(mx, mjx.put_data(m, d))
    return np.asarray(c, np.float64), raw_force_torque(m, dx.sensordata)


def test_static_reading_is_the_hand_derived_load_in_c_and_mjx():
    rng = np.random.default_rng()
    m = mujoco.MjModel.from_xml_string(static_scene(rng))
    d = mujoco.MjData(m)
    c, x = raw_c_and_mjx(m, d)
    # Hand derivation: the flange holds the load of mass M with centre of mass c against gravity,
    # so it applies F = +M g (world up) and the torque that cancels gravity's, (c - p) x F; both are
    # reported in the site frame.
    bodies = [m.body("gripper").id, m.body("finger").id]
    mass = m.body_mass[bodies].sum()
    com = (m.body_mass[bodies, None] * d.xipos[bodies]).sum(0) / mass
    site_rot = d.site_xmat[0].reshape(3, 3)
    support = np.array([0.0, 0.0, mass * 9.81])
    want = np.concatenate([site_rot.T @ support, site_rot.T @ np.cross(com - d.site_xpos[0], support)])
    np.testing.assert_allclose(c, want, atol=1e-9)
    np.testing.assert_allclose(x, want, atol=2e-4, rtol=1e-4)


def test_contact_and_inertial_reading_matches_c():
    m = mujoco.MjModel.from_xml_string(PRESS_SCENE)
    d = mujoco.MjData(m)
    rng = np.random.default_rng()
    # The pad touches the free block's top at z = -0.105: servo 6-10 mm below it, tilted a little.
    d.ctrl[:] = [-0.105 - rng.uniform(0.006, 0.01), rng.uniform(-0.05, 0.05)]
    for _ in range(400):
        mujoco.mj_step(m, d)
    d.qvel[:2] += rng.normal(0, 0.05, 2)  # moving wrist: inertial terms enter the reading too
    c, x = raw_c_and_mjx(m, d)
    pairs = {(m.geom(c.geom1).name, m.geom(c.geom2).name) for c in d.contact[:d.ncon]}
    assert ("pad", "block") in pairs
    # Pressing: the flange pushes the pad down far harder than it carries the pad's 5.9 N weight.
    assert c[2] < -10.0
    np.testing.assert_allclose(x, c, atol=2e-3, rtol=1e-4)


def test_bias_and_noise_statistics():
    cfg = fts.FTSensorConfig()
    keys = jax.random.split(jax.random.PRNGKey(np.random.default_rng().integers(1 << 30)), 20000)
    biases = np.asarray(jax.vmap(lambda k: fts.sample_ft_bias(k, cfg))(keys), np.float64)
    std = np.asarray(cfg.bias_std)
    assert np.all(np.abs(biases.mean(0)) < 4 * std / np.sqrt(len(biases)))
    np.testing.assert_allclose(biases.std(0), std, rtol=0.03)

    # Raw loads a tenth of full scale per channel: 10 sigma below the clip, so no sample is saturated
    # (a clipped sample's error is the overload, not noise).
    scale = 0.1 * np.asarray(cfg.full_scale)
    raw = jnp.asarray(np.random.default_rng().normal(0, 1, (50000, 6)) * scale, jnp.float32)
    bias = jnp.asarray(biases[0], jnp.float32)
    reading = np.asarray(fts.read_ft(cfg, raw, bias, jax.random.PRNGKey(1)), np.float64)
    err = reading - np.asarray(raw, np.float64) - biases[0]
    noise = np.asarray(cfg.noise_std)
    assert np.all(np.abs(err.mean(0)) < 4 * noise / np.sqrt(len(err)) + 1e-6)
    np.testing.assert_allclose(err.std(0), noise, rtol=0.02)
    assert abs(np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1]) < 0.02  # white: no correlation in time


def test_full_scale_clipping_and_shapes():
    cfg = dataclasses.replace(fts.FTSensorConfig(), noise_std=(0.0,) * 6)
    raw = jnp.array([[500.0, -500.0, 10.0, 40.0, -40.0, 1.0]])
    out = fts.read_ft(cfg, raw, jnp.zeros(6), jax.random.PRNGKey(0))
    np.testing.assert_allclose(out, [[200.0, -200.0, 10.0, 15.0, -15.0, 1.0]])
    window = fts.read_ft(cfg, jnp.zeros((3, 10, 6)), jnp.zeros(6), jax.random.PRNGKey(0))
    assert window.shape == (3, 10, 6) and window.dtype == jnp.float32
    with pytest.raises(ValueError, match="raw_force_torque"):
        fts.read_ft(cfg, jnp.zeros((10, 5)), jnp.zeros(6), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="bias"):
        fts.read_ft(cfg, jnp.zeros((10, 6)), jnp.zeros(3), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="noise_std"):
        fts.FTSensorConfig(noise_std=(0.1, 0.1, -0.2, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="low_pass"):
        fts.FTSensorConfig(low_pass_cutoff_hz=60.0)


def test_low_pass_step_response_and_carry():
    cutoff = float(np.random.default_rng().uniform(5.0, 30.0))
    cfg = fts.FTSensorConfig(low_pass_cutoff_hz=cutoff)
    step = jnp.ones((20, 6))
    first, carry = fts.low_pass_ft(cfg, step[:10], jnp.zeros(6))
    second, _ = fts.low_pass_ft(cfg, step[10:], carry)
    filtered = np.concatenate([np.asarray(first), np.asarray(second)])
    t = np.arange(1, 21) / cfg.rate_hz
    # Continuous first-order response to a unit step, sampled: 1 - exp(-2 pi fc t).
    want = 1.0 - np.exp(-2.0 * np.pi * cutoff * t)
    np.testing.assert_allclose(filtered, np.broadcast_to(want[:, None], (20, 6)), atol=1e-5)
    identity, last = fts.low_pass_ft(fts.FTSensorConfig(), step * 3.0, jnp.zeros(6))
    np.testing.assert_array_equal(identity, step * 3.0)
    np.testing.assert_array_equal(last, step[-1] * 3.0)


def test_frame_changes_against_numpy():
    rng = np.random.default_rng()
    ft = rng.normal(size=(7, 6))
    quat = np.stack([random_quat(rng) for _ in range(7)])
    rot = np.asarray(quat_to_matrix(jnp.asarray(quat)), np.float64)
    world = np.asarray(geometry.ft_sensor_to_world(jnp.asarray(ft), jnp.asarray(quat)))
    want = np.concatenate([np.einsum("nij,nj->ni", rot, ft[:, :3]), np.einsum("nij,nj->ni", rot, ft[:, 3:])], 1)
    np.testing.assert_allclose(world, want, atol=1e-5)
    cam = np.eye(4)
    cam[:3, :3] = np.asarray(quat_to_matrix(jnp.asarray(random_quat(rng))))
    in_cam = np.asarray(geometry.ft_sensor_to_camera(jnp.asarray(ft), jnp.asarray(quat), jnp.asarray(cam)))
    np.testing.assert_allclose(in_cam[:, :3], want[:, :3] @ cam[:3, :3], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(in_cam[:, 3:], axis=1), np.linalg.norm(ft[:, 3:], axis=1), rtol=1e-5)


def test_robot_flange_reading_at_rest_is_the_gripper_load():
    """On the product's robot (random wrist pose and finger opening, servos holding it): MJX equals
    MuJoCo C and both equal the hand-derived weight of the gripper subtree in the sensor frame."""
    from foarjax.sim.robot import RobotConfig, robot_index
    from foarjax.sim.scene import SceneParts, assemble_scene

    m = mujoco.MjModel.from_xml_string(assemble_scene(SceneParts(name="robot_only", worldbody=""), RobotConfig()))
    index = robot_index(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng()
    q = np.concatenate([rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.6, 0.6, 3), rng.uniform(0.0, 0.04, 2)])
    d.qpos[list(index.qpos_adr)] = q
    d.ctrl[list(index.actuator_ids)] = q  # position servos at their targets: no servo force
    c, x = raw_c_and_mjx(m, d)
    assert np.abs(d.qacc).max() < 1e-6  # gravity compensation at the joints: the robot is static
    gripper = m.body("gripper").id
    beyond = [b for b in range(m.nbody) if b == gripper or m.body_parentid[b] == gripper]
    mass = m.body_mass[beyond].sum()
    com = (m.body_mass[beyond, None] * d.xipos[beyond]).sum(0) / mass
    site_rot = d.site_xmat[index.ft_site].reshape(3, 3)
    support = np.array([0.0, 0.0, mass * 9.81])
    want = np.concatenate([site_rot.T @ support,
                           site_rot.T @ np.cross(com - d.site_xpos[index.ft_site], support)])
    np.testing.assert_allclose(c, want, atol=1e-8)
    np.testing.assert_allclose(x, want, atol=2e-4, rtol=1e-4)
