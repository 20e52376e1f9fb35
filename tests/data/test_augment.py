"""Rigid augmentation invariants and colour jitter against colorsys / hand formulas."""

import colorsys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.data.augment import (AugmentConfig, adjust_colors, augment_actions, augment_ft, augment_state,
                                  check_state_layout, cloud_centroid, color_jitter, rotation_center, sample_rigid,
                                  sample_yaw_shift, state_part, transform_positions, world_motion_in_camera)
from foarjax.common.geometry import euler_to_matrix, matrix_to_rotation_6d
from numpy_reference import euler_to_matrix as _np_rot


def _random_rot6d(rng, shape):
    angles = rng.uniform(-np.pi, np.pi, size=shape + (3,))
    return np.asarray(matrix_to_rotation_6d(euler_to_matrix(jnp.asarray(angles, jnp.float32))))


def test_sample_rigid_ranges_and_properness():
    cfg = AugmentConfig()
    rot, trans = sample_rigid(jax.random.PRNGKey(0), 256, cfg)
    rot = np.asarray(rot, np.float64)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    assert np.all(np.abs(np.asarray(trans)) <= 0.2) and np.abs(np.asarray(trans)).max() > 0.18
    ry = -np.arcsin(np.clip(rot[:, 2, 0], -1, 1))  # Rz Ry Rx: element (2, 0) = -sin(ry)
    assert np.all(np.abs(ry) <= np.radians(30) + 1e-5)
    rot_off, trans_off = sample_rigid(jax.random.PRNGKey(0), 3, AugmentConfig(spatial=False))
    np.testing.assert_array_equal(np.asarray(rot_off), np.broadcast_to(np.eye(3), (3, 3, 3)))
    np.testing.assert_array_equal(np.asarray(trans_off), 0.0)


@pytest.mark.parametrize("about", ["centroid", "origin"])
def test_points_actions_and_ft_move_consistently(about):
    rng = np.random.default_rng(1)
    batch, n, horizon = 3, 50, 6
    cfg = AugmentConfig(rotate_about=about)
    points = rng.normal(size=(batch, n, 3)).astype(np.float32) * 0.2 + [0, 0, 0.8]
    mask = rng.random((batch, n)) < 0.8
    rot, trans = sample_rigid(jax.random.PRNGKey(1), batch, cfg)
    center = rotation_center(jnp.asarray(points), jnp.asarray(mask), cfg)
    want_center = np.zeros((batch, 3)) if about == "origin" else np.stack(
        [points[b][mask[b]].mean(axis=0) for b in range(batch)])
    np.testing.assert_allclose(np.asarray(center), want_center, rtol=1e-5, atol=1e-6)
    moved = np.asarray(transform_positions(rot, trans, center, jnp.asarray(points)), np.float64)
    r, t = np.asarray(rot, np.float64), np.asarray(trans, np.float64)
    want = np.einsum("bij,bnj->bni", r, points - want_center[:, None]) + want_center[:, None] + t[:, None]
    np.testing.assert_allclose(moved, want, atol=1e-5)
    # rigid: pairwise distances preserved
    d0 = np.linalg.norm(points[:, :, None] - points[:, None], axis=-1)
    d1 = np.linalg.norm(moved[:, :, None] - moved[:, None], axis=-1)
    np.testing.assert_allclose(d1, d0, atol=1e-5)

    actions = np.zeros((batch, horizon, 10), np.float32)
    actions[..., :3] = points[:, :horizon]
    actions[..., 3:9] = _random_rot6d(rng, (batch, horizon))
    actions[..., 9] = 0.05
    out = np.asarray(augment_actions(rot, trans, center, jnp.asarray(actions)), np.float64)
    np.testing.assert_allclose(out[..., :3], moved[:, :horizon], atol=1e-5)  # targets move with the points
    m = np.concatenate([actions[..., 3:9].reshape(batch, horizon, 2, 3), np.cross(
        actions[..., 3:6], actions[..., 6:9])[:, :, None]], axis=2)
    np.testing.assert_allclose(out[..., 3:9], np.einsum("bij,btjk->btik", r, m)[:, :, :2].reshape(
        batch, horizon, 6), atol=1e-5)
    np.testing.assert_array_equal(out[..., 9], actions[..., 9])

    ft = rng.normal(size=(batch, 7, 6)).astype(np.float32)
    ft_out = np.asarray(augment_ft(rot, jnp.asarray(ft)), np.float64)
    np.testing.assert_allclose(ft_out[..., :3], np.einsum("bij,btj->bti", r, ft[..., :3]), atol=1e-5)
    np.testing.assert_allclose(ft_out[..., 3:], np.einsum("bij,btj->bti", r, ft[..., 3:]), atol=1e-5)


def test_centroid_of_empty_cloud_is_origin():
    c = cloud_centroid(jnp.ones((2, 4, 3)), jnp.array([[False] * 4, [True, False, False, False]]))
    np.testing.assert_array_equal(np.asarray(c), [[0, 0, 0], [1, 1, 1]])


def _reference_adjust(img, b, c, s, h):
    """float64 numpy + colorsys transcription of torchvision's four adjustments."""
    gray = lambda x: x @ np.array([0.299, 0.587, 0.114])
    img = np.clip(img * b, 0, 1)
    img = np.clip(c * img + (1 - c) * gray(img).mean(), 0, 1)
    img = np.clip(s * img + (1 - s) * gray(img)[..., None], 0, 1)
    out = np.empty_like(img)
    for idx in np.ndindex(img.shape[:-1]):
        hh, ss, vv = colorsys.rgb_to_hsv(*img[idx])
        out[idx] = colorsys.hsv_to_rgb((hh + h) % 1.0, ss, vv)
    return out


def test_adjust_colors_matches_colorsys_reference():
    rng = np.random.default_rng(2)
    img = rng.random((2, 5, 6, 3))
    factors = [np.array(v) for v in ([0.7, 1.3], [1.2, 0.65], [0.85, 1.15], [0.07, -0.09])]
    got = np.asarray(adjust_colors(jnp.asarray(img, jnp.float32), *[jnp.asarray(f, jnp.float32) for f in factors]))
    for b in range(2):
        want = _reference_adjust(img[b], *[f[b] for f in factors])
        np.testing.assert_allclose(got[b], want, atol=2e-5)


def test_color_jitter_bounds_probability_and_identity():
    img = jax.random.uniform(jax.random.PRNGKey(3), (400, 4, 4, 3))
    out, applied = color_jitter(jax.random.PRNGKey(4), img, AugmentConfig())
    out, applied, img = np.asarray(out), np.asarray(applied), np.asarray(img)
    assert out.min() >= 0.0 and out.max() <= 1.0
    assert 0.12 < applied.mean() < 0.28  # p = 0.2
    np.testing.assert_array_equal(out[~applied], img[~applied])
    assert np.all(np.abs(out[applied] - img[applied]).max(axis=(1, 2, 3)) > 0)
    ident = adjust_colors(jnp.asarray(img), *(jnp.ones(400),) * 3, jnp.zeros(400))
    np.testing.assert_allclose(np.asarray(ident), img, atol=2e-6)
    off, none = color_jitter(jax.random.PRNGKey(4), jnp.asarray(img), AugmentConfig(color=False))
    np.testing.assert_array_equal(np.asarray(off), img)
    assert not np.asarray(none).any()


# ---- state observations: the whole scene moves rigidly in the world frame -----------------------------

LAYOUT = (("tcp_pos", 3), ("tcp_rot6d", 6), ("gripper_width", 1), ("tool_pos_at_reset", 3),
          ("tool_rot6d_at_reset", 6), ("object_pos", 6), ("object_rot6d", 12), ("tcp_in_tool_at_reset", 3),
          ("tcp_in_objects", 6), ("coarse_progress", 8))  # peel's layout: two objects


def _np_state(tcp, tcp_rot, width, tool, tool_rot, objs, objs_rot, progress):
    """The state vector of a scene, built as Task.observe_state builds it (6-D = first two rows), float64."""
    six = lambda m: m[:2].reshape(6)  # noqa: E731
    return np.concatenate([tcp, six(tcp_rot), [width], tool, six(tool_rot), objs.reshape(-1),
                           np.concatenate([six(m) for m in objs_rot]), tool_rot.T @ (tcp - tool),
                           np.concatenate([m.T @ (tcp - p) for p, m in zip(objs, objs_rot)]), progress])


def test_state_motion_matches_a_float64_rebuild_of_the_moved_scene():
    """augment_state on random scenes equals the state rebuilt from the scene moved in float64 (positions
    about the tool, orientations turned, the TCP's relative positions then unchanged by construction)."""
    rng = np.random.default_rng(11)
    states, moved, rots, shifts, centers = [], [], [], [], []
    for _ in range(6):
        rand_rot = lambda: _np_rot(rng.uniform(-np.pi, np.pi, 3))  # noqa: E731
        scene = dict(tcp=rng.uniform(-0.5, 0.5, 3), tcp_rot=rand_rot(), width=rng.uniform(0, 0.08),
                     tool=rng.uniform(-0.5, 0.5, 3), tool_rot=rand_rot(), objs=rng.uniform(-0.5, 0.5, (2, 3)),
                     objs_rot=[rand_rot(), rand_rot()], progress=rng.uniform(0, 1, 8))
        yaw, shift = _np_rot([0.0, 0.0, rng.uniform(-0.4, 0.4)]), np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
        c = scene["tool"]
        move = lambda p: yaw @ (p - c) + c + shift  # noqa: E731
        states.append(_np_state(**scene))
        moved.append(_np_state(move(scene["tcp"]), yaw @ scene["tcp_rot"], scene["width"], move(scene["tool"]),
                               yaw @ scene["tool_rot"], np.stack([move(p) for p in scene["objs"]]),
                               [yaw @ m for m in scene["objs_rot"]], scene["progress"]))
        rots.append(yaw), shifts.append(shift), centers.append(c)
    f32 = lambda x: jnp.asarray(np.stack(x), jnp.float32)  # noqa: E731
    state = f32(states)
    center = state_part(state, LAYOUT, "tool_pos_at_reset")
    np.testing.assert_allclose(np.asarray(center), np.stack(centers), atol=1e-6)
    out = augment_state(f32(rots), f32(shifts), center, state, check_state_layout(LAYOUT, state.shape[1]))
    np.testing.assert_allclose(np.asarray(out), np.stack(moved), atol=2e-5)
    # the invariant parts are the input's bit for bit (the moved scene's rebuild agrees with them above)
    np.testing.assert_array_equal(np.asarray(out)[:, -17:], np.asarray(state)[:, -17:])


def test_world_motion_in_camera_coordinates():
    """Moving a world point and reading it in the camera equals moving its camera coordinates."""
    rng = np.random.default_rng(3)
    cam = np.zeros((4, 4, 4))
    for b in range(4):
        cam[b, :3, :3], cam[b, :3, 3], cam[b, 3, 3] = _np_rot(rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-1, 1, 3), 1
    rot = np.stack([_np_rot([0, 0, a]) for a in rng.uniform(-0.5, 0.5, 4)])
    shift, center, p_cam = rng.uniform(-0.1, 0.1, (4, 3)), rng.uniform(-1, 1, (4, 3)), rng.uniform(-1, 1, (4, 5, 3))
    world = np.einsum("bij,bnj->bni", cam[:, :3, :3], p_cam) + cam[:, None, :3, 3]
    moved = np.einsum("bij,bnj->bni", rot, world - center[:, None]) + center[:, None] + shift[:, None]
    want = np.einsum("bji,bnj->bni", cam[:, :3, :3], moved - cam[:, None, :3, 3])
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    rot_c, shift_c, center_c = world_motion_in_camera(f32(rot), f32(shift), f32(center), f32(cam))
    got = transform_positions(rot_c, shift_c, center_c, f32(p_cam))
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5)
    want_rot = np.einsum("bji,bjk,bkl->bil", cam[:, :3, :3], rot, cam[:, :3, :3])
    np.testing.assert_allclose(np.asarray(rot_c), want_rot, atol=1e-5)


def test_sample_yaw_shift_ranges_and_identity():
    cfg = AugmentConfig(state_translation=0.04, state_yaw_deg=20.0)
    assert cfg.state_motion and not AugmentConfig().state_motion
    rot, shift = (np.asarray(x, np.float64) for x in sample_yaw_shift(jax.random.PRNGKey(2), 512, cfg))
    np.testing.assert_allclose(rot[:, 2], np.broadcast_to([0, 0, 1], (512, 3)), atol=1e-6)  # about vertical
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    assert np.all(np.abs(yaw) <= np.radians(20) + 1e-5) and np.abs(yaw).max() > np.radians(19)
    assert np.all(shift[:, 2] == 0) and np.all(np.abs(shift[:, :2]) <= 0.04) and np.abs(shift).max() > 0.039
    rot0, shift0 = sample_yaw_shift(jax.random.PRNGKey(2), 3, AugmentConfig())
    np.testing.assert_array_equal(np.asarray(rot0), np.broadcast_to(np.eye(3), (3, 3, 3)))
    np.testing.assert_array_equal(np.asarray(shift0), 0.0)


def test_state_layout_and_range_errors():
    with pytest.raises(ValueError, match=r"unknown state part\(s\) \['tool_speed'\]"):
        check_state_layout((("tcp_pos", 3), ("tool_speed", 3)), 6)
    with pytest.raises(ValueError, match="the layout fills 54 entries, the dataset.s state has 42"):
        check_state_layout(LAYOUT, 42)
    with pytest.raises(ValueError, match="state_yaw_deg in"):
        AugmentConfig(state_yaw_deg=-5.0)
    with pytest.raises(ValueError, match="state part 'tool_pos' not in"):
        state_part(jnp.zeros((1, 54)), LAYOUT, "tool_pos")
