"""Training batch sampler on a tiny synthetic dataset (a known plane in depth, known actions and F/T),
checked against numpy float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.data.augment import AugmentConfig
from foarjax.data.normalize import fixed_norm_stats, unnormalize_actions
from foarjax.data.pipeline import PipelineConfig, build_observation, make_batch_sampler
from numpy_reference import quat_to_matrix

H, W, LENGTHS, FT_PER_STEP = 4, 6, (5, 3), 10
K = np.array([[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]])
NO_AUG = AugmentConfig(spatial=False, color=False)


def _dataset(seed=0):
    rng = np.random.default_rng(seed)
    n, e = sum(LENGTHS), len(LENGTHS)
    depth = np.full((n, H, W), 800, np.uint16)  # a plane 0.8 m in front of the camera
    depth[:, 0, 0] = 0                          # no return
    depth[:, 3, 5] = 3000                       # far behind the workspace
    depth[7] = 0                                # a frame with no depth at all
    action = np.zeros((n, 10), np.float32)
    t = np.arange(n)
    action[:, 0], action[:, 1], action[:, 2] = 0.01 * t, -0.02 * t, 0.5 + 0.01 * t
    action[:, 3:9] = [1, 0, 0, 0, 1, 0]
    action[:, 9] = 0.04 + 0.001 * t
    ft = (rng.normal(size=(n * FT_PER_STEP, 6)) * 2).astype(np.float32)
    ft[30, :3] = [0, 0, 20.0]  # one contact spike in episode 0, at its step 3
    quat = rng.normal(size=(n * FT_PER_STEP, 4)).astype(np.float32)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    ft_time = np.concatenate([np.arange(L * FT_PER_STEP) * 0.01 for L in LENGTHS]).astype(np.float32)
    # Camera 1 m above the world origin looking straight down: camera z -> world -z, y -> world -y.
    cam_to_world = np.tile(np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]], np.float32), (e, 1, 1))
    cam_to_world[1, :3, 3] = [0.05, 0.0, 1.0]
    arrays = dict(rgb=rng.integers(0, 256, size=(n, H, W, 3), dtype=np.uint8), depth=depth, action=action, ft=ft,
                  ft_time=ft_time, ft_sensor_quat=quat, episode_ends=np.cumsum(LENGTHS).astype(np.int32),
                  ft_episode_ends=np.cumsum(LENGTHS).astype(np.int32) * FT_PER_STEP,
                  intrinsics=np.tile(K.astype(np.float32), (e, 1, 1)), cam_to_world=cam_to_world)
    return {k: jnp.asarray(v) for k, v in arrays.items()}, arrays


CFG = PipelineConfig(image_size=8, ft_history=12, horizon=6, crop_min=(0.0, -1.0, -0.05), crop_max=(1.0, 1.0, 1.0),
                     contact_past_s=0.05, contact_future_s=0.05, contact_tare=False, augment=NO_AUG)


@pytest.fixture(scope="module")
def plain():
    """(device arrays, host arrays, unaugmented sampler) shared by the tests: one compile per batch size."""
    device, host = _dataset()
    return device, host, make_batch_sampler(device, CFG, fixed_norm_stats())


def test_shapes_dtypes_and_determinism():
    device, _ = _dataset()
    sampler = make_batch_sampler(device, dataclasses.replace(CFG, augment=AugmentConfig()), fixed_norm_stats())
    batch, metrics = sampler(jax.random.PRNGKey(0), 5)
    want = {"cloud_xyz": ((5, H * W, 3), jnp.float32), "cloud_rgb": ((5, H * W, 3), jnp.float32),
            "cloud_mask": ((5, H * W), jnp.bool_), "ft": ((5, 12, 6), jnp.float32),
            "image": ((5, 8, 8, 3), jnp.float32), "action": ((5, 6, 10), jnp.float32), "contact": ((5,), jnp.float32)}
    assert set(batch) == set(want)
    for key, (shape, dtype) in want.items():
        assert batch[key].shape == shape and batch[key].dtype == dtype, key
    again, _ = sampler(jax.random.PRNGKey(0), 5)
    for key in want:
        np.testing.assert_array_equal(np.asarray(batch[key]), np.asarray(again[key]))
    other, _ = sampler(jax.random.PRNGKey(1), 5)
    assert not np.array_equal(np.asarray(other["cloud_xyz"]), np.asarray(batch["cloud_xyz"]))
    # last steps of episodes are never samples
    frames = np.concatenate([np.asarray(sampler(jax.random.PRNGKey(k), 5)[1]["frame_index"]) for k in range(2, 14)])
    assert set(frames) <= {0, 1, 2, 3, 5, 6} and len(set(frames)) == 6
    rgb = np.asarray(batch["cloud_rgb"])
    assert rgb.min() >= 0 and rgb.max() <= 1 and int(metrics["empty_clouds"]) >= 0


def test_crop_and_points_match_numpy(plain):
    device, host, sampler = plain
    batch, metrics = sampler.gather(jax.random.PRNGKey(0), jnp.asarray([1, 6, 7]))
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    for row, frame, episode in ((0, 1, 0), (1, 6, 1), (2, 7, 1)):
        z = host["depth"][frame].astype(np.float64) / 1000
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
        c2w = host["cam_to_world"][episode].astype(np.float64)
        world = cam @ c2w[:3, :3].T + c2w[:3, 3]
        inside = (z.reshape(-1) > 0) & np.all((world >= [0.0, -1, -0.05]) & (world <= [1.0, 1, 1]), axis=1)
        np.testing.assert_array_equal(np.asarray(batch["cloud_mask"][row]), inside)
        np.testing.assert_allclose(np.asarray(batch["cloud_xyz"][row])[inside], cam[inside], atol=1e-6)
        np.testing.assert_allclose(np.asarray(batch["cloud_rgb"][row]), host["rgb"][frame].reshape(-1, 3) / 255.0,
                                   atol=1e-6)
    assert np.asarray(batch["cloud_mask"][0]).sum() > 0 and not np.asarray(batch["cloud_mask"][2]).any()
    assert int(metrics["empty_clouds"]) == 1


def test_actions_padded_with_last_and_round_trip(plain):
    device, host, sampler = plain
    stats = fixed_norm_stats()
    batch, metrics = sampler.gather(jax.random.PRNGKey(0), jnp.asarray([3, 0, 6]))
    metric = np.asarray(unnormalize_actions(batch["action"], stats))
    for row, (frame, last) in enumerate(((3, 4), (0, 4), (6, 7))):
        steps = np.minimum(frame + np.arange(6), last)
        np.testing.assert_allclose(metric[row], host["action"][steps], atol=2e-6)
    assert float(metrics["action_out_of_range"]) == 0.0


def test_contact_labels_aligned_with_ft_samples(plain):
    device, host, sampler = plain
    magnitude = np.maximum(np.linalg.norm(host["ft"][:, :3], axis=1) > 8, np.linalg.norm(host["ft"][:, 3:], axis=1) > 5)
    want = []
    for e, length in enumerate(LENGTHS):
        ft0 = sum(LENGTHS[:e]) * FT_PER_STEP
        for t in range(length):  # the step's own sample is 10 t; the window is +-5 samples inside the episode
            lo, hi = max(10 * t - 5, 0), min(10 * t + 5, length * FT_PER_STEP - 1)
            want.append(float(magnitude[ft0 + lo: ft0 + hi + 1].any()))
    np.testing.assert_array_equal(np.asarray(sampler.contact_labels), want)
    assert want[3] == 1.0 and want[2] == 0.0
    batch, _ = sampler.gather(jax.random.PRNGKey(0), jnp.asarray([3, 2, 2]))
    np.testing.assert_array_equal(np.asarray(batch["contact"]), [want[3], want[2], want[2]])


def test_contact_labels_tared_per_episode_by_default():
    """An untared sensor whose bias alone exceeds 8 N: raw thresholds call every step "contact"; the
    default tare (each episode's first 0.1 s mean subtracted) leaves only the real spike. numpy float64."""
    device, host = _dataset()
    ft = host["ft"].astype(np.float64) * 0.1
    ft[:, :3] += [3.0, -4.0, 9.0]            # bias + gripper weight: |F| ~ 10.3 N at rest
    ft[30, :3] += [0, 0, 20.0]               # the contact spike in episode 0, at its step 3
    device = dict(device, ft=jnp.asarray(ft, jnp.float32))
    cfg = dataclasses.replace(CFG, contact_tare=PipelineConfig().contact_tare, contact_tare_s=0.1)
    assert cfg.contact_tare  # the default
    tared = np.asarray(make_batch_sampler(device, cfg, fixed_norm_stats()).contact_labels)
    raw = np.asarray(make_batch_sampler(device, dataclasses.replace(cfg, contact_tare=False),
                                        fixed_norm_stats()).contact_labels)
    assert raw.all()
    want = []
    for e, length in enumerate(LENGTHS):
        ft0 = sum(LENGTHS[:e]) * FT_PER_STEP
        episode = ft[ft0: ft0 + length * FT_PER_STEP]
        episode = episode - episode[:10].mean(axis=0)
        over = (np.linalg.norm(episode[:, :3], axis=1) > 8) | (np.linalg.norm(episode[:, 3:], axis=1) > 5)
        for t in range(length):
            lo, hi = max(10 * t - 5, 0), min(10 * t + 5, length * FT_PER_STEP - 1)
            want.append(float(over[lo: hi + 1].any()))
    np.testing.assert_array_equal(tared, want)
    assert want == [0, 0, 0, 1, 0, 0, 0, 0]


def test_ft_history_rotated_per_sample_and_left_padded(plain):
    device, host, sampler = plain
    stats = fixed_norm_stats()
    batch, _ = sampler.gather(jax.random.PRNGKey(0), jnp.asarray([6, 2, 2]))
    scale = np.array(stats["ft_scale"])
    for row, (frame, ft_start, episode) in enumerate(((6, 50, 1), (2, 0, 0))):
        current = ft_start + 10 * (frame - (5 if episode else 0))
        index = np.maximum(np.arange(current - 11, current + 1), ft_start)  # repeat the first sample
        wc = host["cam_to_world"][episode][:3, :3].astype(np.float64).T
        want = np.stack([np.concatenate([wc @ quat_to_matrix(host["ft_sensor_quat"][j].astype(np.float64)) @ f
                                         for f in (host["ft"][j, :3], host["ft"][j, 3:])]) for j in index]) / scale
        np.testing.assert_allclose(np.asarray(batch["ft"][row]), want, rtol=1e-5, atol=1e-6)
    # frame 6 is episode 1's step 1: its window reaches before the start, so the first rows repeat
    np.testing.assert_array_equal(np.asarray(batch["ft"][0, 0]), np.asarray(batch["ft"][0, 1]))


def test_augmentation_is_rigid_and_consistent(plain):
    device, _, sampler = plain
    stats = fixed_norm_stats()
    frames = jnp.asarray([1, 5, 2])
    still, _ = sampler.gather(jax.random.PRNGKey(3), frames)
    aug_cfg = dataclasses.replace(CFG, augment=AugmentConfig(color=False))
    moved, _ = make_batch_sampler(device, aug_cfg, stats).gather(jax.random.PRNGKey(3), frames)
    np.testing.assert_array_equal(np.asarray(still["cloud_mask"]), np.asarray(moved["cloud_mask"]))
    a0 = np.asarray(unnormalize_actions(still["action"], stats), np.float64)
    a1 = np.asarray(unnormalize_actions(moved["action"], stats), np.float64)
    assert np.abs(a1[..., :3] - a0[..., :3]).max() > 0.01
    for b in range(3):
        mask = np.asarray(still["cloud_mask"][b])
        p0, p1 = np.asarray(still["cloud_xyz"][b], np.float64)[mask], np.asarray(moved["cloud_xyz"][b], np.float64)[mask]
        # distances from each point to each target position are preserved: same transform on both
        d0 = np.linalg.norm(p0[:, None] - a0[b, None, :, :3], axis=-1)
        d1 = np.linalg.norm(p1[:, None] - a1[b, None, :, :3], axis=-1)
        np.testing.assert_allclose(d1, d0, atol=1e-5)
    f0, f1 = np.asarray(still["ft"], np.float64), np.asarray(moved["ft"], np.float64)
    np.testing.assert_allclose(np.linalg.norm(f1[..., :3], axis=-1), np.linalg.norm(f0[..., :3], axis=-1), rtol=1e-5)


def test_subsampled_points_and_rollout_observation(plain):
    device, host, sampler = plain
    stats = fixed_norm_stats()
    cfg = dataclasses.replace(CFG, num_points=6)
    batch, _ = make_batch_sampler(device, cfg, stats).gather(jax.random.PRNGKey(0), jnp.asarray([1, 7, 7]))
    assert batch["cloud_xyz"].shape == (3, 6, 3)
    assert np.asarray(batch["cloud_mask"][0]).all() and not np.asarray(batch["cloud_mask"][1]).any()
    full, _ = sampler.gather(jax.random.PRNGKey(0), jnp.asarray([1, 1, 1]))
    # the rollout observation of the same frame equals the unaugmented training sample
    window = np.asarray(full["ft"][0]) * np.array(stats["ft_scale"])
    obs = build_observation(device["rgb"][1:2], device["depth"][1:2].astype(jnp.float32) / 1000,
                            device["intrinsics"][:1], device["cam_to_world"][:1], jnp.asarray(window[None]), CFG, stats)
    for key in ("cloud_xyz", "cloud_rgb", "cloud_mask", "ft", "image"):
        np.testing.assert_allclose(np.asarray(obs[key][0]), np.asarray(full[key][0]), atol=1e-6, err_msg=key)


def test_image_resize_is_bilinear(plain):
    # A horizontal ramp stays a ramp under half-pixel-centre bilinear upsampling (away from the borders).
    device = plain[0]
    ramp = np.broadcast_to((np.arange(W) * 40)[None, :, None], (H, W, 3)).astype(np.uint8)
    obs = build_observation(jnp.asarray(ramp[None]), jnp.full((1, H, W), 0.8), device["intrinsics"][:1],
                            device["cam_to_world"][:1], jnp.zeros((1, 12, 6)), dataclasses.replace(CFG, image_size=12),
                            fixed_norm_stats())
    row = np.asarray(obs["image"][0, 5, :, 0]) * 255
    x = (np.arange(12) + 0.5) * W / 12 - 0.5
    inner = (x >= 0) & (x <= W - 1)
    np.testing.assert_allclose(row[inner], 40 * x[inner], atol=1e-3)


def test_bad_datasets_raise(plain):
    device = plain[0]
    bad = dict(device, ft=device["ft"].at[3, 2].set(jnp.nan))
    with pytest.raises(ValueError, match="'ft'.*NaN"):
        make_batch_sampler(bad, CFG, fixed_norm_stats())
    missing = {k: v for k, v in device.items() if k != "depth"}
    with pytest.raises(ValueError, match="depth"):
        make_batch_sampler(missing, CFG, fixed_norm_stats())
    with pytest.raises(ValueError, match="crop_min"):
        PipelineConfig(crop_min=(1.0, 0, 0), crop_max=(0.0, 1, 1))
