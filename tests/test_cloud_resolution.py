"""experiments/cloud_resolution.py: rendered wipe scenes as the localization probe's scene source."""

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.common.camera import CameraConfig, camera_intrinsics
from foarjax.data.pipeline import PipelineConfig
from foarjax.sim.camera import cast_camera_rays
from foarjax.sim.tasks.wipe import make_wipe

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("cloud_resolution", ROOT / "experiments/cloud_resolution.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _in_camera_frame(cfg: CameraConfig, point_world: np.ndarray) -> np.ndarray:
    """A world point (3,) in the camera's OpenCV axes (x right, y down, z forward), from position and look-at."""
    forward = np.subtract(cfg.look_at, cfg.position) / np.linalg.norm(np.subtract(cfg.look_at, cfg.position))
    right = np.cross(forward, cfg.up) / np.linalg.norm(np.cross(forward, cfg.up))
    offset = point_world - np.asarray(cfg.position)
    return np.array([offset @ right, offset @ np.cross(forward, right), offset @ forward])


def test_the_target_is_the_handle_centre_seen_by_the_camera(study):
    task = make_wipe(camera=CameraConfig(width=64, height=48))
    source, render = study.rendered_source(dict(resolution=(64, 48), crop="workspace", points=256, voxel=0.005),
                                           train_scenes=3, eval_scenes=3, batch=2, horizon=20,
                                           key=jax.random.PRNGKey(0))
    assert render["render_seconds_per_scene"] > 0
    c = task.cfg
    reset = jax.jit(task.reset)
    pixel_geoms = jax.jit(lambda data: cast_camera_rays(task.mjx_model, data, c.camera).geom_id)
    for i, seed, target in [(0, 0, source.train_target), (1, 1, source.train_target), (2, 2, source.train_target),
                            (None, study.HELD_OUT_SEED_OFFSET + 1, source.held_target[1:])]:
        state = reset(jax.random.PRNGKey(seed))
        # the handle sits on the pad: eraser origin + its yaw applied to (0, 0, pad half + handle half height)
        qpos = np.asarray(state.data.qpos[task.tool_qpos_adr:task.tool_qpos_adr + 7], np.float64)
        w, qx, qy, qz = qpos[3:]
        yaw = np.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        assert abs(qx) < 1e-6 and abs(qy) < 1e-6  # flat on the table at reset
        assert c.eraser_x[0] <= qpos[0] <= c.eraser_x[1] and c.eraser_y[0] <= qpos[1] <= c.eraser_y[1]
        offset = np.array([0.0, 0.0, c.pad_half_size[2] + c.handle_half_size[2]])
        handle_world = qpos[:3] + np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0],
                                            [0, 0, 1]]) @ offset
        expected = _in_camera_frame(c.camera, handle_world)
        np.testing.assert_allclose(np.asarray(target[0 if i is None else i]), expected, atol=1e-4)
        if i is not None:  # the chunk encodes it at 0.2 m per unit around the placement centre, at every step
            decoded = np.asarray(source.train_actions[i, :, :3]) * study.probe.METRES_PER_UNIT + source.centre
            np.testing.assert_allclose(decoded, np.broadcast_to(expected, (20, 3)), atol=1e-5)
        # the camera sees the handle where the target projects
        k = np.asarray(camera_intrinsics(c.camera))
        u, v = (k @ (expected / expected[2]))[:2]
        assert int(pixel_geoms(state.data)[int(round(v)), int(round(u))]) == task.handle_geom
    # the sideways direction leaves out the world's vertical, seen from the camera
    up = _in_camera_frame(c.camera, np.asarray(c.camera.position) + np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(source.normal, up, atol=1e-6)


def test_larger_resolutions_give_more_points_in_right_shapes(study):
    keys = study.scene_keys(0, 2)
    counts = {}
    for width, height in ((64, 48), (128, 96)):
        task = make_wipe(camera=CameraConfig(width=width, height=height))
        rgb, depth, _ = study.make_renderer(task)(keys)
        assert rgb.shape == (2, height, width, 3) and rgb.dtype == jnp.uint8 and depth.shape == (2, height, width)
        every = study.cloud_fn(task.cfg.camera, PipelineConfig())(rgb, depth, jax.random.PRNGKey(1))
        assert every["cloud_xyz"].shape == (2, height * width, 3) and every["cloud_mask"].dtype == jnp.bool_
        assert every["cloud_rgb"].shape == (2, height * width, 3)
        counts[width] = np.asarray(every["cloud_mask"]).sum(1)
        # more points asked than the crop holds: all of them kept, the rest padding (masked, at 0)
        many = int(counts[width].max()) + 50
        padded = study.cloud_fn(task.cfg.camera, PipelineConfig(num_points=many))(rgb, depth, jax.random.PRNGKey(2))
        mask, xyz = np.asarray(padded["cloud_mask"]), np.asarray(padded["cloud_xyz"])
        assert xyz.shape == (2, many, 3)
        np.testing.assert_array_equal(mask.sum(1), counts[width])
        assert np.all(xyz[~mask] == 0) and np.all(np.abs(xyz[mask]).sum(-1) > 0)
    assert np.all(counts[128] > 3 * counts[64])


def test_configurations_and_bad_flags(study):
    args = study.build_parser().parse_args(["--resolutions", "64x48, 128x96", "--points", "512,all",
                                            "--voxels", "0.005", "--steps", "10", "--eval-every", "5"])
    configs = study.parse_configs(args)
    assert [(c["resolution"], c["points"]) for c in configs] == [((64, 48), 512), ((64, 48), None),
                                                                   ((128, 96), 512), ((128, 96), None)]
    rows = [{"samples": 80, "held_out_sideways_mm_median": 9.0}, {"samples": 160, "held_out_sideways_mm_median": 7.5}]
    assert study.samples_to_reach(rows, 8.0) == 160 and study.samples_to_reach(rows, 5.0) is None


@pytest.mark.parametrize("flags, words", [(["--resolutions", "128by96"], "128by96"),
                                          (["--resolutions", "0x96"], "0x96"),
                                          (["--points", "many"], "many"),
                                          (["--crops", "desk"], "desk"),
                                          (["--steps", "10", "--eval-every", "3"], "multiple")])
def test_a_bad_flag_is_one_line(study, flags, words):
    with pytest.raises(SystemExit) as exit_info:
        study.main(flags)
    message = str(exit_info.value.code)
    assert words in message and "\n" not in message and message.startswith("cloud_resolution: error:")


@pytest.mark.slow
def test_a_tiny_study_writes_its_json_and_plot(study, tmp_path):
    out = tmp_path / "study"
    result = study.main(["--resolutions", "64x48", "--preset", "tiny", "--steps", "2", "--eval-every", "2",
                         "--batch", "2", "--train-scenes", "3", "--eval-scenes", "3", "--points", "128",
                         "--out", str(out)])
    saved = json.loads((out / "cloud_resolution.json").read_text())
    assert (out / "cloud_resolution.png").stat().st_size > 0
    (entry,) = saved["results"]
    assert entry["config"]["resolution"] == [64, 48] and entry["mean_points"] == 128
    assert entry["rows"][0]["samples"] == 4 and entry["train_seconds_per_step"] > 0
    assert "| 64x48 workspace 128 pts 5 mm | 128 |" in saved["table"] and saved["table"] == result["table"]
