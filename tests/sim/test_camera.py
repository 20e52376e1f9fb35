"""Camera tests: ray-cast depth/colour against analytic geometry and MuJoCo C's mj_ray, pinhole
consistency, depth-noise statistics, jit + vmap over environments."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from foarjax.common import camera as pinhole
from foarjax.sim import camera as cam
from foarjax.sim.raycast import cast_rays

SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="red" rgba="0.9 0.1 0.1 1"/><material name="floor" rgba="0.3 0.6 0.3 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0.8 0.8 0.01" material="floor"/>
    <geom name="block" type="box" pos="0.45 0.05 0.06" euler="0 0 25" size="0.08 0.05 0.06" rgba="0.2 0.3 0.9 1"/>
    <geom name="helper" type="box" pos="0.5 -0.1 0.3" size="0.05 0.05 0.05" group="3" rgba="1 1 0 1"/>
    <body name="ball" pos="0.55 -0.15 0.05"><freejoint/><geom name="ball" type="sphere" size="0.05" material="red"/></body>
    <body name="rod" pos="0.4 0.2 0.04" euler="70 10 30"><freejoint/><geom name="rod" type="capsule" size="0.03 0.07" rgba="0.8 0.8 0.2 1"/></body>
    <body name="egg" pos="0.6 0.15 0.05" euler="20 30 0"><freejoint/><geom name="egg" type="ellipsoid" size="0.05 0.03 0.04" rgba="0.6 0.2 0.8 1"/></body>
  </worldbody>
</mujoco>
"""
HEIGHT, WIDTH = 24, 32
# Jitted once per (config, geom list / paint) so the tests do not pay op-by-op dispatch.
cast_camera_rays = jax.jit(cam.cast_camera_rays, static_argnums=(2, 3))
render_rgbd = jax.jit(cam.render_rgbd, static_argnums=(2, 4))


def clean(cfg):
    return dataclasses.replace(cfg, depth_noise_per_m2=0.0, depth_quantum=0.0, dropout_fraction=0.0,
                               grazing_dropout_deg=90.0, rgb_noise_std=0.0)


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx = mjx.put_model(m)
    dx = mjx.kinematics(mx, mjx.put_data(m, d))
    cfg = pinhole.CameraConfig(width=WIDTH, height=HEIGHT, fovy_deg=50.0, position=(1.0, -0.3, 0.55),
                           look_at=(0.5, 0.0, 0.05))
    return m, d, mx, dx, cfg


def reference_depth_c(m, d, cfg, groups=(1, 1, 1, 0, 0, 0)):
    """Per-pixel depth and geom id from MuJoCo C's mj_ray (float64), the independent oracle."""
    k = np.asarray(pinhole.camera_intrinsics(cfg), np.float64)
    pose = np.asarray(pinhole.camera_to_world(cfg), np.float64)
    depth = np.zeros((cfg.height, cfg.width))
    ids = -np.ones((cfg.height, cfg.width), np.int64)
    geomid = np.zeros(1, np.int32)
    for v in range(cfg.height):
        for u in range(cfg.width):
            ray_cam = np.array([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], 1.0])
            unit = pose[:3, :3] @ (ray_cam / np.linalg.norm(ray_cam))
            dist = mujoco.mj_ray(m, d, pose[:3, 3], unit, np.array(groups, np.uint8), 1, -1, geomid)
            if dist >= 0:
                depth[v, u] = dist / np.linalg.norm(ray_cam)
                ids[v, u] = geomid[0]
    return depth, ids


def test_intrinsics_and_pose_by_hand():
    cfg = pinhole.CameraConfig(width=32, height=24, fovy_deg=60.0, position=(1.0, 0.0, 0.0), look_at=(0.0, 0.0, 0.0))
    k = np.asarray(pinhole.camera_intrinsics(cfg))
    f = 12.0 / np.tan(np.radians(30.0))
    np.testing.assert_allclose(k, [[f, 0, 15.5], [0, f, 11.5], [0, 0, 1]], rtol=1e-6)
    pose = np.asarray(pinhole.camera_to_world(cfg))
    # Looking along -x with z up: right = +y, down = -z, forward = -x.
    np.testing.assert_allclose(pose[:3, :3], [[0, 0, -1], [1, 0, 0], [0, -1, 0]], atol=1e-6)
    np.testing.assert_allclose(pose[:3, 3], [1, 0, 0])
    explicit = pinhole.camera_intrinsics(dataclasses.replace(cfg, fx=100.0, fy=90.0, cx=10.0, cy=7.0))
    np.testing.assert_allclose(explicit, [[100, 0, 10], [0, 90, 7], [0, 0, 1]])


def test_bad_config_raises():
    with pytest.raises(ValueError, match="coincide"):
        pinhole.CameraConfig(position=(0.0, 0.0, 1.0), look_at=(0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="parallel"):
        pinhole.CameraConfig(position=(0.0, 0.0, 1.0), look_at=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="width"):
        pinhole.CameraConfig(width=0)


def test_depth_of_plane_and_box_is_analytic():
    """Camera looking straight down at a floor plane and a box: depth = height difference exactly."""
    xml = """<mujoco><asset><material name="m"/></asset><worldbody>
      <geom type="plane" size="0 0 0.01" material="m"/>
      <geom type="box" pos="0.03 -0.02 0.1" size="0.05 0.04 0.1"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx, dx = mjx.put_model(m), mjx.put_data(m, d)
    rng = np.random.default_rng(0)
    height = rng.uniform(0.5, 1.0)
    cfg = pinhole.CameraConfig(width=WIDTH, height=HEIGHT, fovy_deg=40.0, position=(0.0, 0.0, height),
                           look_at=(0.0, 0.0, 0.0), up=(1.0, 0.0, 0.0))
    hits = cast_camera_rays(mx, dx, cfg)
    depth, ids = np.asarray(hits.depth), np.asarray(hits.geom_id)
    pts = np.asarray(hits.points_world)
    on_box = (np.abs(pts[..., 0] - 0.03) <= 0.05) & (np.abs(pts[..., 1] + 0.02) <= 0.04)
    assert on_box.any() and (~on_box).any()
    np.testing.assert_array_equal(ids, np.where(on_box, 1, 0))
    np.testing.assert_allclose(depth, np.where(on_box, height - 0.2, height), atol=1e-4)


def test_depth_matches_mujoco_c_and_points_lie_on_surfaces(scene):
    m, d, mx, dx, cfg = scene
    hits = cast_camera_rays(mx, dx, cfg)
    ref_depth, ref_ids = reference_depth_c(m, d, cfg)
    ids = np.asarray(hits.geom_id)
    agree = ids == ref_ids
    assert agree.mean() > 0.99  # a pixel exactly on a silhouette may flip between two geoms
    assert set(np.unique(ids)) >= {0, 1, 3, 4, 5}  # all five primitive types are seen
    assert 2 not in ids  # the group-3 helper is excluded
    np.testing.assert_allclose(np.asarray(hits.depth)[agree], ref_depth[agree], atol=1e-4)
    # Back-projected points lie on the geom they hit: the analytic signed distance is ~0.
    points, valid = pinhole.depth_to_points(hits.depth, pinhole.camera_intrinsics(cfg))
    pose = np.asarray(pinhole.camera_to_world(cfg), np.float64)
    world = np.asarray(points, np.float64) @ pose[:3, :3].T + pose[:3, 3]
    flat_ids = ids.reshape(-1)
    for g in np.unique(flat_ids[np.asarray(valid)]):
        local = (world[flat_ids == g] - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        size = m.geom_size[g]
        kind = m.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_PLANE:
            gap = np.abs(local[:, 2])
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            gap = np.abs(np.linalg.norm(local, axis=1) - size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axis = np.clip(local[:, 2], -size[1], size[1])
            gap = np.abs(np.linalg.norm(local - np.stack([0 * axis, 0 * axis, axis], 1), axis=1) - size[0])
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            gap = np.abs(np.linalg.norm(local / size, axis=1) - 1.0) * size.min()
        else:
            gap = np.abs(np.max(np.abs(local) / size, axis=1) - 1.0) * size.min()
        assert gap.max() <= 1e-4, (g, gap.max())


def test_matches_mjx_ray(scene):
    """Same nearest geom and distance as mjx.ray vmapped over pixels (unit directions)."""
    m, d, mx, dx, cfg = scene
    pose = pinhole.camera_to_world(cfg)
    dirs = pinhole.pixel_directions(cfg) @ pose[:3, :3].T
    unit = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    ref_dist, ref_id = jax.vmap(lambda v: mjx.ray(mx, dx, pose[:3, 3], v, (1, 1, 1, 0, 0, 0)))(unit)
    hits = cast_rays(mx, dx, pose[:3, 3], unit, cam.renderable_geom_ids(mx, cfg))
    agree = np.asarray(hits.geom_id) == np.asarray(ref_id)
    assert agree.mean() > 0.99
    hit = agree & (np.asarray(ref_id) >= 0)
    np.testing.assert_allclose(np.asarray(hits.distance)[hit], np.asarray(ref_dist)[hit], atol=1e-4)


def project_points(points_world, intrinsics, cam_to_world):
    """float64 pinhole projection: world points (N, 3) -> (pixel (u, v) (N, 2), camera-frame depth (N,))."""
    cam = (points_world - cam_to_world[:3, 3]) @ cam_to_world[:3, :3]
    z = cam[:, 2]
    return (cam[:, :2] / z[:, None]) @ intrinsics[:2, :2].T + intrinsics[:2, 2], z


def test_projection_lands_on_the_pixel_whose_ray_hits(scene):
    m, d, mx, dx, cfg = scene
    hits = cast_camera_rays(mx, dx, cfg)
    valid = np.asarray(hits.depth) > 0
    uv, z = project_points(np.asarray(hits.points_world, np.float64).reshape(-1, 3),
                           np.asarray(pinhole.camera_intrinsics(cfg), np.float64),
                           np.asarray(pinhole.camera_to_world(cfg), np.float64))
    v, u = np.meshgrid(np.arange(HEIGHT), np.arange(WIDTH), indexing="ij")
    np.testing.assert_allclose(np.asarray(uv).reshape(HEIGHT, WIDTH, 2)[valid],
                               np.stack([u, v], -1)[valid], atol=2e-3)
    np.testing.assert_allclose(np.asarray(z).reshape(HEIGHT, WIDTH)[valid], np.asarray(hits.depth)[valid],
                               atol=1e-5)


def test_colours_follow_rgba_material_and_paint(scene):
    m, d, mx, dx, cfg = scene
    flat = dataclasses.replace(clean(cfg), ambient=1.0, diffuse=0.0)
    hits = cast_camera_rays(mx, dx, flat)
    ids = np.asarray(hits.geom_id)
    rgb, _ = render_rgbd(mx, dx, flat, jax.random.PRNGKey(0))
    expected = {0: (0.3, 0.6, 0.3), 1: (0.2, 0.3, 0.9), 3: (0.9, 0.1, 0.1), 4: (0.8, 0.8, 0.2)}
    for g, colour in expected.items():
        got = np.asarray(rgb)[ids == g]
        assert len(got) > 0
        np.testing.assert_array_equal(got, np.broadcast_to(np.round(np.array(colour, np.float32) * 255), got.shape))

    def paint(points, geom_ids, base):
        ink = (geom_ids == 0) & (points[:, 1] > 0.0)
        return jnp.where(ink[:, None], jnp.array([0.0, 0.0, 0.0]), base)

    painted, _ = render_rgbd(mx, dx, flat, jax.random.PRNGKey(0), paint)
    pts = np.asarray(hits.points_world)
    inked = (ids == 0) & (pts[..., 1] > 0.0)
    assert inked.any()
    np.testing.assert_array_equal(np.asarray(painted)[inked], 0)
    np.testing.assert_array_equal(np.asarray(painted)[~inked], np.asarray(rgb)[~inked])


def test_lambert_shading_matches_formula(scene):
    m, d, mx, dx, cfg = scene
    cfg = clean(cfg)
    hits = cast_camera_rays(mx, dx, cfg)
    rgb, _ = render_rgbd(mx, dx, cfg, jax.random.PRNGKey(0))
    light = np.asarray(cfg.light_direction) / np.linalg.norm(cfg.light_direction)
    ids = np.asarray(hits.geom_id)
    ball = ids == 3
    normals = np.asarray(hits.points_world)[ball] - d.geom_xpos[3]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lambert = np.maximum(0.0, -normals @ light)
    want = np.clip(np.array([0.9, 0.1, 0.1]) * (cfg.ambient + cfg.diffuse * lambert)[:, None], 0, 1)
    np.testing.assert_allclose(np.asarray(rgb)[ball], np.round(want * 255), atol=1)


def test_depth_noise_statistics():
    rng = np.random.default_rng(1)
    z = rng.uniform(0.4, 1.5)
    cfg = pinhole.CameraConfig(width=WIDTH, height=HEIGHT, depth_quantum=0.0, dropout_fraction=0.0)
    depth = jnp.full((200, 500), z, jnp.float32)
    noisy = np.asarray(cam.degrade_depth(cfg, depth, jnp.ones_like(depth), jax.random.PRNGKey(3)), np.float64)
    err = noisy - z
    sigma = cfg.depth_noise_per_m2 * z * z
    assert abs(err.mean()) < 4 * sigma / np.sqrt(err.size)
    assert abs(err.std() / sigma - 1) < 0.02
    quantized = np.asarray(cam.degrade_depth(dataclasses.replace(cfg, depth_quantum=0.001, dropout_fraction=0.1),
                                             depth, jnp.ones_like(depth), jax.random.PRNGKey(4)), np.float64)
    kept = quantized > 0
    assert abs(1 - kept.mean() - 0.1) < 0.005
    np.testing.assert_allclose(quantized[kept] * 1000, np.round(quantized[kept] * 1000), atol=1e-3)
    grazing = cam.degrade_depth(cfg, depth, jnp.full_like(depth, np.cos(np.radians(85))), jax.random.PRNGKey(5))
    assert float(jnp.max(grazing)) == 0.0
    far = cam.degrade_depth(cfg, jnp.full((4, 4), 3.5), jnp.ones((4, 4)), jax.random.PRNGKey(6))
    assert float(jnp.max(far)) == 0.0


def test_depth_to_points_against_open3d(o3d):
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.3, 1.2, (HEIGHT, WIDTH)).astype(np.float32)
    depth[rng.random((HEIGHT, WIDTH)) < 0.2] = 0.0
    k = np.array([[30.0, 0, 15.2], [0, 28.0, 11.7], [0, 0, 1]])
    points, valid = pinhole.depth_to_points(jnp.asarray(depth), jnp.asarray(k, jnp.float32))
    intr = o3d.camera.PinholeCameraIntrinsic(WIDTH, HEIGHT, k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    ref = np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), intr, depth_scale=1.0, depth_trunc=10.0).points)
    np.testing.assert_array_equal(np.asarray(valid), depth.reshape(-1) > 0)
    np.testing.assert_allclose(np.asarray(points)[np.asarray(valid)], ref, atol=1e-5)
    assert np.all(np.asarray(points)[~np.asarray(valid)] == 0)


def test_jit_and_vmap_over_two_envs(scene):
    m, d, mx, dx, cfg = scene
    shifted = dx.replace(geom_xpos=dx.geom_xpos.at[3].add(jnp.array([0.0, 0.05, 0.0])))
    batch = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), dx, shifted)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    render = jax.jit(jax.vmap(lambda data, key: cam.render_rgbd(mx, data, cfg, key)))
    rgb, depth = render(batch, keys)
    assert rgb.shape == (2, HEIGHT, WIDTH, 3) and rgb.dtype == jnp.uint8
    assert depth.shape == (2, HEIGHT, WIDTH) and depth.dtype == jnp.float32
    for i, data in enumerate((dx, shifted)):
        single_rgb, single_depth = render_rgbd(mx, data, cfg, keys[i])
        np.testing.assert_array_equal(np.asarray(rgb[i]), np.asarray(single_rgb))
        np.testing.assert_allclose(np.asarray(depth[i]), np.asarray(single_depth), atol=1e-6)
    assert not np.array_equal(np.asarray(depth[0]), np.asarray(depth[1]))
    again = render(batch, keys)
    np.testing.assert_array_equal(np.asarray(again[1]), np.asarray(depth))


def test_renderable_geom_filters(scene):
    m, d, mx, dx, cfg = scene
    assert cam.renderable_geom_ids(m, cfg) == (0, 1, 3, 4, 5)
    assert cam.renderable_geom_ids(m, cfg, include_static=False) == (3, 4, 5)
    assert cam.renderable_geom_ids(m, cfg, exclude_bodies=(m.body("ball").id,)) == (0, 1, 4, 5)
    with pytest.raises(ValueError, match="out of range"):
        cam.cast_camera_rays(mx, dx, cfg, geom_ids=(99,))
    with pytest.raises(ValueError, match="empty"):
        cam.cast_camera_rays(mx, dx, cfg, geom_ids=())
