"""Device-side training batches: sample (episode, step) uniformly, build the observation, augment, normalize.

Per sample, all inside one jitted function (batch keys as in docs/reference/dataset.md):

- depth (mm) -> camera-frame points (``foarjax.common.camera.depth_to_points``), colours from the RGB frame,
  workspace crop by mask (static N = H·W points, or ``num_points`` drawn from the valid ones);
- F/T history: the ``ft_history`` (T_o = 200) samples up to the step's own sample, left-padded by
  repeating the episode's first sample; each sample rotated with its own sensor orientation into the
  world and then into the camera frame (precomputed once per dataset);
- the action chunk ``action[t : t + horizon]``, padded with the episode's last action (the first entry is
  the target executed at t, matching the controller, which executes a chunk from its inference step);
- the future-contact label (``foarjax.data.labels.future_contact_labels``, computed once per dataset);
- augmentation (``foarjax.data.augment``), normalization (``foarjax.data.normalize``), and the RGB frame
  resized to 224×224 (bilinear, a non-aspect-preserving squash as the authors).

``build_observation`` runs the same cloud/F-T/image steps without augmentation for closed-loop rollouts,
so training and evaluation crop in the same frame (the authors' train/eval crop mismatch is not kept).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.checks import check_array
from foarjax.data.augment import (AugmentConfig, augment_actions, augment_ft, augment_state, check_state_layout,
                                  color_jitter, rotation_center, sample_rigid, sample_yaw_shift, state_part,
                                  transform_positions, world_motion_in_camera)
from foarjax.data.labels import frame_ft_indices, future_contact_labels
from foarjax.data.normalize import check_norm_stats, normalize_actions, normalize_ft, normalize_state
from foarjax.common.camera import depth_to_points
from foarjax.common.geometry import ft_sensor_to_camera, transform_points

REQUIRED_FIELDS = ("rgb", "depth", "action", "ft", "ft_time", "ft_sensor_quat", "episode_ends",
                   "ft_episode_ends", "intrinsics", "cam_to_world")
STATE_REQUIRED_FIELDS = ("state", "action", "ft", "ft_time", "ft_sensor_quat", "episode_ends", "ft_episode_ends",
                         "cam_to_world")
"""What a state-observation batch needs: no images (a dataset generated with ``--no-render`` will do)."""
OBS_MODES = ("pointcloud", "state")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Static sizes and constants of the training batch.

    image_size: predictor image side (px); ft_history: T_o samples at ``ft_rate`` Hz; horizon: T_a steps;
    num_points: points kept per cloud (None: every pixel, N = H·W); crop_frame / crop_min / crop_max:
    the workspace box (m) in the world (robot base) or camera frame; depth_scale: m per stored depth unit;
    fps, ft_rate: control and F/T rates (Hz); contact_*: the future-contact label (paper: ±2 s; the
    authors' code: past 1.99 s, future 3.0 s, torque 8 N·m); contact_tare: label from the reading minus
    the mean of each episode's first ``contact_tare_s`` (sensor bias + gripper weight, arm at rest), as
    the evaluation tares its thresholds; False: the raw reading; augment: see ``AugmentConfig``.
    obs: "pointcloud" (clouds and the predictor's image from RGB-D) or "state" (the dataset's ``state``
    field, normalized by the norm stats' state range; no images; ``augment.spatial`` is refused, the
    scene motion of ``augment.state_translation`` / ``augment.state_yaw_deg`` takes its place).
    """

    image_size: int = 224
    ft_history: int = 200
    horizon: int = 20
    num_points: int | None = None
    crop_frame: Literal["world", "camera"] = "world"
    # The tabletop workspace every task shares (boards, objects, racks and put-down spots lie within
    # x 0.3-0.8, y -0.3-0.3 m, moved boards included), from 6 mm above the table plane: ~5 sigma of the
    # camera's vertical depth noise, so the featureless table drops out and the sparse encoder's
    # capacity goes to the objects and the tool.
    crop_min: tuple[float, float, float] = (0.2, -0.45, 0.006)
    crop_max: tuple[float, float, float] = (0.85, 0.4, 0.6)
    depth_scale: float = 0.001
    fps: float = 10.0
    ft_rate: float = 100.0
    contact_force_threshold: float = 8.0
    contact_torque_threshold: float = 5.0
    contact_past_s: float = 2.0
    contact_future_s: float = 2.0
    # The simulated sensor is not tared (bias ~ N(0, 2 N) per axis on top of the 5.9 N gripper weight), so
    # raw thresholds mislabel whole episodes: of two wipe demos, one was "contact" at every step.
    contact_tare: bool = True
    contact_tare_s: float = 0.5
    # Spatial augmentation is off by default: the simulated camera never moves, and with RISE's ±0.2 m /
    # ±30° the wipe policies never learned to grasp (docs/decisions/data_pipeline.md, docs/results.md).
    augment: AugmentConfig = AugmentConfig(spatial=False)
    obs: Literal["pointcloud", "state"] = "pointcloud"

    def __post_init__(self):
        if self.obs not in OBS_MODES:
            raise ValueError(f"PipelineConfig.obs: unknown {self.obs!r}; known: {list(OBS_MODES)}")
        if self.obs == "state" and self.augment.spatial:
            raise ValueError("PipelineConfig: spatial augmentation moves point clouds and cannot move a state "
                             "observation; set pipeline.augment.spatial=False with obs='state'")
        if self.obs != "state" and self.augment.state_motion:
            raise ValueError("PipelineConfig: augment.state_translation / state_yaw_deg move state observations; "
                             "point clouds move with augment.spatial")
        if self.crop_frame not in ("world", "camera"):
            raise ValueError(f"PipelineConfig.crop_frame: unknown {self.crop_frame!r}; known: ['world', 'camera']")
        if any(lo >= hi for lo, hi in zip(self.crop_min, self.crop_max)):
            raise ValueError(f"PipelineConfig: crop_min {self.crop_min} must be below crop_max {self.crop_max}")
        if min(self.image_size, self.ft_history, self.horizon) < 1:
            raise ValueError("PipelineConfig: image_size, ft_history and horizon must be >= 1")


def crop_mask(points: jnp.ndarray, valid: jnp.ndarray, cam_to_world: jnp.ndarray, cfg: PipelineConfig) -> jnp.ndarray:
    """(B, N) bool: valid camera-frame points (B, N, 3) inside the workspace box of ``cfg.crop_frame``."""
    where = transform_points(cam_to_world, points) if cfg.crop_frame == "world" else points
    low, high = jnp.asarray(cfg.crop_min, jnp.float32), jnp.asarray(cfg.crop_max, jnp.float32)
    return valid & jnp.all((where >= low) & (where <= high), axis=-1)


def _cloud(rgb: jnp.ndarray, depth_m: jnp.ndarray, intrinsics, cam_to_world, cfg: PipelineConfig, key):
    """Cropped cloud from (B, H, W, 3) float [0, 1] colours and (B, H, W) depth in metres."""
    points, valid = depth_to_points(depth_m, intrinsics)
    colors = rgb.reshape(rgb.shape[0], -1, 3)
    mask = crop_mask(points, valid, cam_to_world, cfg)
    if cfg.num_points is not None:
        # Random valid points first (scores in [2, 3) beat invalid ones in [0, 1)); fewer valid: padded, masked.
        scores = jax.random.uniform(key, mask.shape) + 2.0 * mask
        _, keep = jax.lax.top_k(scores, cfg.num_points)
        points = jnp.take_along_axis(points, keep[..., None], axis=1)
        colors = jnp.take_along_axis(colors, keep[..., None], axis=1)
        mask = jnp.take_along_axis(mask, keep, axis=1)
    return points, colors, mask


def _resize(rgb: jnp.ndarray, size: int) -> jnp.ndarray:
    return jax.image.resize(rgb, (rgb.shape[0], size, size, 3), method="linear")


def build_observation(rgb: jnp.ndarray, depth_m: jnp.ndarray, intrinsics: jnp.ndarray, cam_to_world: jnp.ndarray,
                      ft_camera: jnp.ndarray, cfg: PipelineConfig, norm_stats: dict,
                      key: jax.Array | None = None) -> dict:
    """Policy observation without augmentation (closed-loop rollouts).

    rgb (B, H, W, 3) uint8; depth_m (B, H, W) m (0 = no return); intrinsics (B, 3, 3); cam_to_world
    (B, 4, 4); ft_camera (B, T_o, 6) raw F/T already in the camera frame (``foarjax.common.geometry.ft_sensor_to_camera`` per sample).
    ``key`` is only needed when ``cfg.num_points`` subsamples the cloud.
    """
    rgb = rgb.astype(jnp.float32) / 255.0
    key = jax.random.PRNGKey(0) if key is None else key
    points, colors, mask = _cloud(rgb, depth_m, intrinsics, cam_to_world, cfg, key)
    return {"cloud_xyz": jnp.where(mask[..., None], points, 0.0), "cloud_rgb": colors, "cloud_mask": mask,
            "ft": normalize_ft(ft_camera, norm_stats), "image": _resize(rgb, cfg.image_size)}


def build_state_observation(state: jnp.ndarray, ft_camera: jnp.ndarray, norm_stats: dict) -> dict:
    """Policy observation of a state-observation policy: state (B, D) from ``Task.observe_state`` and
    ft_camera (B, T_o, 6) raw F/T in the camera frame -> {"state", "ft"}, both normalized."""
    return {"state": normalize_state(state, norm_stats), "ft": normalize_ft(ft_camera, norm_stats)}


def _host(arrays: dict, name: str) -> np.ndarray:
    return np.asarray(arrays[name])


def _check_dataset(arrays: dict, cfg: PipelineConfig) -> None:
    if cfg.obs == "state":
        if "state" not in arrays:
            raise ValueError("make_batch_sampler: the dataset has no 'state' field (it was generated before state "
                             "observations were recorded); regenerate it with python -m foarjax.demos")
        missing = [f for f in STATE_REQUIRED_FIELDS if f not in arrays]
    else:
        missing = [f for f in REQUIRED_FIELDS if f not in arrays]
    if missing:
        raise ValueError(f"make_batch_sampler: dataset arrays lack field(s) {missing} (a dataset generated "
                         "without rendering has no rgb/depth)")
    # NaNs would silently poison training: reject them once, on the host, when the dataset is loaded.
    checked = ("state",) if cfg.obs == "state" else ("intrinsics",)
    for name in ("ft", "ft_sensor_quat", "ft_time", "action", "cam_to_world") + checked:
        check_array(f"dataset field {name!r}", _host(arrays, name))
    num_frames = arrays["action"].shape[0]
    for name in ("state",) if cfg.obs == "state" else ("rgb", "depth"):
        if arrays[name].shape[0] != num_frames:
            raise ValueError(f"dataset field {name!r}: {arrays[name].shape[0]} rows, expected {num_frames}")


@dataclasses.dataclass(frozen=True)
class BatchSampler:
    """``sampler(key, batch_size) -> (batch, metrics)``; ``sampler.gather(key, frame_index)`` builds the
    batch for chosen global step indices (B,). Both are jitted. ``sampler.sample_from(data, key, batch_size)``
    is the same program with the dataset an explicit argument (``sampler.data``, the device arrays and
    tables), for callers that place the data themselves (the training loop replicates it on its mesh).

    metrics: empty_clouds () int32 (samples whose crop left no point; their mask is all False),
    mean_points () float32, action_out_of_range () float32 (fraction of normalized xyz/width targets
    outside [-1, 1]: nonzero means the norm stats are too tight for the augmentation), frame_index (B,).
    """

    sample: object
    gather: object
    sample_from: object
    data: dict
    valid_frames: jnp.ndarray
    contact_labels: jnp.ndarray

    def __call__(self, key: jax.Array, batch_size: int):
        return self.sample(key, batch_size)


def make_batch_sampler(arrays: dict, cfg: PipelineConfig, norm_stats: dict, *,
                       state_layout=None) -> BatchSampler:
    """Factory over a loaded dataset (``foarjax.data.reader.load_to_device`` with rgb and depth).

    arrays: the flat fields (rgb, depth, action, ft, ft_time, ft_sensor_quat), ``episode_ends`` and
    ``ft_episode_ends`` (cumulative ends), and per-episode ``intrinsics`` and ``cam_to_world``.
    Per-dataset tables (F/T in the camera frame, step -> F/T sample, contact labels) are built here once.
    state_layout: the task's ``Task.state_layout()``, needed only to augment state observations.
    """
    _check_dataset(arrays, cfg)
    layout = None
    if cfg.obs == "state" and cfg.augment.state_motion:
        if state_layout is None:
            raise ValueError("make_batch_sampler: augmenting state observations needs the task's state layout: "
                             "pass state_layout=foarjax.sim.make(task).state_layout()")
        layout = check_state_layout(state_layout, int(arrays["state"].shape[1]))
    check_norm_stats(norm_stats)
    if cfg.obs == "state" and "state_min" not in norm_stats:
        raise ValueError("make_batch_sampler: obs='state' needs the state range in the norm stats "
                         "(foarjax.data.normalize.compute_state_stats)")
    ends = _host(arrays, "episode_ends").astype(np.int64)
    ft_ends = _host(arrays, "ft_episode_ends").astype(np.int64)
    if ends.size == 0 or ends.size != ft_ends.size:
        raise ValueError(f"episode_ends ({ends.size}) and ft_episode_ends ({ft_ends.size}) must be non-empty "
                         "and of equal length")
    starts, ft_starts = np.concatenate([[0], ends[:-1]]), np.concatenate([[0], ft_ends[:-1]])
    empty = np.flatnonzero((ends <= starts) | (ft_ends <= ft_starts))
    if empty.size:
        e = empty[0]
        raise ValueError(f"episode at steps [{starts[e]}, {ends[e]}) has no steps or no F/T samples")
    frame_ft, labels = _episode_labels(_host(arrays, "ft").astype(np.float32), _host(arrays, "ft_time"),
                                       starts, ends, ft_starts, ft_ends, cfg)
    raw_ft = jnp.asarray(arrays["ft"], jnp.float32)
    # Every step but each episode's last is a sample (the authors' rule: the last has no future).
    valid = np.concatenate([np.arange(s, e - 1) if e - s > 1 else np.arange(s, e) for s, e in zip(starts, ends)])
    episode_of_step = np.repeat(np.arange(ends.size), ends - starts)
    episode_of_ft = np.repeat(np.arange(ends.size), ft_ends - ft_starts)

    cam_to_world = jnp.asarray(arrays["cam_to_world"], jnp.float32)
    ft_camera = ft_sensor_to_camera(raw_ft, jnp.asarray(arrays["ft_sensor_quat"], jnp.float32),
                             cam_to_world[jnp.asarray(episode_of_ft)])
    tables = dict(
        valid_frames=jnp.asarray(valid, jnp.int32),
        episode=jnp.asarray(episode_of_step, jnp.int32),
        last_step=jnp.asarray(ends - 1, jnp.int32),
        ft_start=jnp.asarray(ft_starts, jnp.int32),
        frame_ft=jnp.asarray(np.concatenate(frame_ft), jnp.int32),
        labels=jnp.asarray(np.concatenate(labels), jnp.float32),
    )
    data = dict(tables, action=jnp.asarray(arrays["action"], jnp.float32), ft_camera=ft_camera,
                cam_to_world=cam_to_world)
    if cfg.obs == "state":
        data["state"] = jnp.asarray(arrays["state"], jnp.float32)
    else:
        data.update(rgb=arrays["rgb"], depth=arrays["depth"], intrinsics=jnp.asarray(arrays["intrinsics"], jnp.float32))
    # The dataset travels as an argument, not as closed-over constants that jit would embed in the program.
    gather_jit = jax.jit(functools.partial(_gather, cfg=cfg, norm_stats=norm_stats, layout=layout))
    sample_jit = jax.jit(functools.partial(_sample, cfg=cfg, norm_stats=norm_stats, layout=layout), static_argnums=2)
    return BatchSampler(sample=functools.partial(sample_jit, data), gather=functools.partial(gather_jit, data),
                        sample_from=sample_jit, data=data, valid_frames=tables["valid_frames"], contact_labels=tables["labels"])


def contact_labels(cfg: PipelineConfig, ft, frame_ft_index, ft_length=None) -> jnp.ndarray:
    """(T,) bool future-contact labels of one episode's raw F/T (T_ft, 6) by ``cfg``'s rule (thresholds,
    window, tare): what training learns and what the demo previews plot."""
    return future_contact_labels(
        ft, frame_ft_index, force_threshold=cfg.contact_force_threshold, torque_threshold=cfg.contact_torque_threshold,
        window_past_s=cfg.contact_past_s, window_future_s=cfg.contact_future_s, ft_rate=cfg.ft_rate,
        subtract_static_load=cfg.contact_tare, static_window_s=cfg.contact_tare_s, ft_length=ft_length)


def _episode_labels(ft: np.ndarray, ft_time: np.ndarray, starts, ends, ft_starts, ft_ends, cfg: PipelineConfig):
    """Per episode, the F/T sample of each control step and its future-contact label, all episodes in one
    jitted, vmapped call over episodes padded to the longest (an eager call per episode compiled every
    distinct length again: 14.5 s for 20 wipe demos on a 2-core CPU). -> two lists of (T_e,) arrays,
    sample indices global (into the flat F/T arrays)."""
    num_episodes, steps, ft_lengths = len(ends), ends - starts, ft_ends - ft_starts
    ft_pad = np.zeros((num_episodes, int(ft_lengths.max()), 6), np.float32)
    time_pad = np.full((num_episodes, int(ft_lengths.max())), np.inf, np.float32)  # +inf: never the nearest
    for e, (fs, fe) in enumerate(zip(ft_starts, ft_ends)):
        ft_pad[e, :fe - fs], time_pad[e, :fe - fs] = ft[fs:fe], ft_time[fs:fe]
    frame_time = np.arange(int(steps.max()), dtype=np.float32) / np.float32(cfg.fps)

    def one(ft_e, time_e, length_e):
        index = frame_ft_indices(time_e, frame_time)
        return index, contact_labels(cfg, ft_e, index, ft_length=length_e)

    index, label = jax.device_get(jax.jit(jax.vmap(one))(ft_pad, time_pad, ft_lengths.astype(np.int32)))
    return ([index[e, :n] + fs for e, (n, fs) in enumerate(zip(steps, ft_starts))],
            [label[e, :n] for e, n in enumerate(steps)])


def _gather(data: dict, key: jax.Array, frame_index: jnp.ndarray, *, cfg: PipelineConfig, norm_stats: dict,
            layout=None):
    key_jitter, key_rigid, key_points = jax.random.split(key, 3)
    batch = frame_index.shape[0]
    episode = data["episode"][frame_index]
    steps = jnp.minimum(frame_index[:, None] + jnp.arange(cfg.horizon), data["last_step"][episode][:, None])
    actions = data["action"][steps]  # (B, T_a, 10) camera frame, m
    offsets_ft = jnp.arange(cfg.ft_history) - (cfg.ft_history - 1)
    ft_index = jnp.maximum(data["frame_ft"][frame_index][:, None] + offsets_ft, data["ft_start"][episode][:, None])
    ft = data["ft_camera"][ft_index]  # (B, T_o, 6) camera frame, N and N·m
    if cfg.obs == "state":
        state = data["state"][frame_index]
        if layout is not None:  # the whole scene moves: state, chunk and F/T together (foarjax.data.augment)
            rot, trans = sample_yaw_shift(key_rigid, batch, cfg.augment)
            center = state_part(state, layout, "tool_pos_at_reset")
            state = augment_state(rot, trans, center, state, layout)
            rot_cam, trans_cam, center_cam = world_motion_in_camera(rot, trans, center, data["cam_to_world"][episode])
            actions = augment_actions(rot_cam, trans_cam, center_cam, actions)
            ft = augment_ft(rot_cam, ft)
        out = {"state": normalize_state(state, norm_stats), "ft": normalize_ft(ft, norm_stats),
               "action": normalize_actions(actions, norm_stats), "contact": data["labels"][frame_index]}
        return out, _batch_metrics(out["action"], frame_index)

    rgb, _ = color_jitter(key_jitter, data["rgb"][frame_index].astype(jnp.float32) / 255.0, cfg.augment)
    depth_m = data["depth"][frame_index].astype(jnp.float32) * cfg.depth_scale
    points, colors, mask = _cloud(rgb, depth_m, data["intrinsics"][episode], data["cam_to_world"][episode], cfg,
                                  key_points)

    rot, trans = sample_rigid(key_rigid, batch, cfg.augment)
    center = rotation_center(points, mask, cfg.augment)
    points = jnp.where(mask[..., None], transform_positions(rot, trans, center, points), 0.0)
    actions = normalize_actions(augment_actions(rot, trans, center, actions), norm_stats)
    ft = normalize_ft(augment_ft(rot, ft), norm_stats)

    out = {"cloud_xyz": points, "cloud_rgb": colors, "cloud_mask": mask, "ft": ft,
           "image": _resize(rgb, cfg.image_size), "action": actions, "contact": data["labels"][frame_index]}
    return out, _batch_metrics(actions, frame_index, jnp.sum(mask, axis=1))


def _batch_metrics(actions: jnp.ndarray, frame_index: jnp.ndarray, points: jnp.ndarray | None = None) -> dict:
    """The sampler's metrics (``BatchSampler``) from the normalized actions and the points per cloud (B,)
    (None for state observations: no cloud, none empty, mean 0)."""
    bounded = jnp.concatenate([actions[..., :3], actions[..., 9:]], axis=-1)
    if points is None:
        empty, mean_points = jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    else:
        empty, mean_points = jnp.sum(points == 0).astype(jnp.int32), jnp.mean(points.astype(jnp.float32))
    return {"empty_clouds": empty, "mean_points": mean_points,
            "action_out_of_range": jnp.mean((jnp.abs(bounded) > 1.0).astype(jnp.float32)),
            "frame_index": frame_index}


def _sample(data: dict, key: jax.Array, batch_size: int, *, cfg: PipelineConfig, norm_stats: dict, layout=None):
    key_index, key_rest = jax.random.split(key)
    pick = jax.random.randint(key_index, (batch_size,), 0, data["valid_frames"].shape[0])
    return _gather(data, key_rest, data["valid_frames"][pick], cfg=cfg, norm_stats=norm_stats, layout=layout)
