"""Between a task and a policy, one call each way: ``observe`` (task states -> the policy's observation)
and ``act`` (the policy's output -> Algorithm 1's controller), then ``next_target`` (the controller ->
the world-frame target ``task.step`` takes). The closed-loop evaluation is built from these functions.

    ft = start_ft(task, states, trained.policy_cfg.ft_history)       # after jax.vmap(task.reset)(keys)
    seen = observe(task, trained, states, ft, render_keys)            # seen.obs: the policy's input dict
    phi, chunk = sample(params, model_state, seen.obs, key)           # trained.policy.sample_fn(policy_cfg)
    ctrl, used = act(task, trained, ctrl, states, ft, phi, chunk, mask=seen.finite)
    target, valid, ctrl = next_target(ctrl, states)                   # every control step
    states = jax.vmap(task.step)(states, target)
    ft, _ = update_ft(task, ft, states)

Everything is batched over B environments, pure and jittable (docs/guides/policy_in_a_loop.md).

Frames and units. ``task.step`` takes world-frame (robot base) targets (B, 10): TCP xyz in m, the 6-D
rotation (first two rows of the rotation matrix) and the gripper width in m. The policy sees and
predicts the camera frame (OpenCV axes: x right, y down, z forward), normalized (``foarjax.data.normalize``):
xyz and width mapped to [-1, 1] by the training norm stats, F/T divided by ``ft_scale``. ``task.render``
gives depth in metres (float32, 0 = no return); a dataset stores it as uint16 millimetres
(``PipelineConfig.depth_scale`` = 0.001 m per unit), so multiply stored depth by ``depth_scale`` before
``foarjax.data.pipeline.build_observation``. The F/T sensor reports in its own frame, which moves with
the wrist: every sample is rotated by its own orientation (``State.ft_quat``) into the camera frame.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from foarjax.common.camera import camera_intrinsics, camera_to_world
from foarjax.common.geometry import camera_target_to_world, ft_sensor_to_camera, world_target_to_camera
from foarjax.control import Controller, control_tick, on_inference
from foarjax.data.normalize import normalize_actions, unnormalize_actions
from foarjax.data.pipeline import build_observation, build_state_observation


def chunk_to_world(chunk_normalized: jnp.ndarray, norm_stats: dict, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """(..., T_a, 10) normalized camera-frame chunk -> world frame, m (6-D rotation re-orthonormalized)."""
    return camera_target_to_world(unnormalize_actions(chunk_normalized, norm_stats), cam_to_world)


def world_to_chunk(chunk_world: jnp.ndarray, norm_stats: dict, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """Inverse of ``chunk_to_world`` (for tests and for feeding expert targets to the controller)."""
    return normalize_actions(world_target_to_camera(chunk_world, cam_to_world), norm_stats)


def push_ft_history(history: jnp.ndarray, samples: jnp.ndarray) -> jnp.ndarray:
    """Append ``samples`` (B, S, 6) to the history (B, T_o, 6), dropping the oldest; oldest first."""
    return jnp.concatenate([history, samples], axis=1)[:, samples.shape[1]:]


def init_ft_history(samples: jnp.ndarray, length: int) -> jnp.ndarray:
    """History (B, length, 6) ending with ``samples`` (B, S, 6), left-padded by repeating the first sample
    (the training pipeline pads an episode's start the same way)."""
    padded = jnp.concatenate([jnp.repeat(samples[:, :1], length, axis=1), samples], axis=1)
    return padded[:, -length:]


def fill_nonfinite(samples: jnp.ndarray, previous: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Replace non-finite samples (B, S, 6) by the last finite one before them (``previous`` (B, 6) for
    the first). Returns (filled samples, (B,) bool: some sample was non-finite)."""
    finite = jnp.all(jnp.isfinite(samples), axis=-1)  # (B, S)
    stacked = jnp.concatenate([previous[:, None], samples], axis=1)
    index = jnp.where(jnp.concatenate([jnp.ones_like(finite[:, :1]), finite], axis=1),
                      jnp.arange(stacked.shape[1])[None], 0)
    source = jax.lax.cummax(index, axis=1)[:, 1:]
    return jnp.take_along_axis(stacked, source[..., None], axis=1), ~jnp.all(finite, axis=1)


class FTHistory(NamedTuple):
    """The F/T input of a policy, carried across control steps (a pytree).

    camera: (B, T_o, 6) float32 the last T_o sensor samples (100 Hz), camera frame, N and N·m, not
    normalized, oldest first; latest: (B, 6) the newest finite reading, sensor frame; tare: (B, 6) the
    mean reading at reset (zeros without taring), subtracted before Algorithm 1's thresholds; bad: (B,)
    bool, the latest read had a non-finite sample (replaced by the last finite one).
    """

    camera: jnp.ndarray
    latest: jnp.ndarray
    tare: jnp.ndarray
    bad: jnp.ndarray


def _read_ft(task, states, previous):
    """(reading (B, 10, 6) sensor frame, non-finite samples held, camera-frame copy, bad (B,))."""
    reading, bad = fill_nonfinite(jax.vmap(task.ft_reading)(states), previous)
    return reading, ft_sensor_to_camera(reading, states.ft_quat, camera_to_world(task.camera_config())), bad


def start_ft(task, states, length: int, *, tare: bool = True) -> FTHistory:
    """The history after ``jax.vmap(task.reset)``: the reset step's samples, left-padded to ``length``
    (the policy's ``ft_history``) by repeating the first; the first non-finite samples become zeros."""
    zero = jnp.zeros((states.prev_target.shape[0], 6), jnp.float32)
    reading, camera, bad = _read_ft(task, states, zero)
    return FTHistory(camera=init_ft_history(camera, length), latest=reading[:, -1],
                     tare=jnp.mean(reading, axis=1) if tare else zero, bad=bad)


def update_ft(task, ft: FTHistory, states) -> tuple[FTHistory, jnp.ndarray]:
    """After ``jax.vmap(task.step)``: push the step's 10 samples. Returns (history, the new samples
    (B, 10, 6) camera frame, N and N·m). A non-finite sample is replaced by the last finite one."""
    reading, camera, bad = _read_ft(task, states, ft.latest)
    return ft._replace(camera=push_ft_history(ft.camera, camera), latest=reading[:, -1], bad=bad), camera


class Observed(NamedTuple):
    """What ``observe`` returns. obs: the policy's input dict (keys of ``foarjax.policy.required_obs_keys``;
    point clouds: cloud_xyz (B, N, 3) m camera frame, 0 where masked, cloud_rgb (B, N, 3) in [0, 1],
    cloud_mask (B, N) bool, image (B, S, S, 3) in [0, 1], ft (B, T_o, 6) normalized camera frame; state
    observations: state (B, D) and ft, normalized). rgb: (B, H, W, 3) uint8 frame the cloud came from
    (None for state observations: nothing is rendered). finite: (B,) bool, every float entry of the
    environment's observation was finite; where False those entries were replaced by 0, and a chunk
    sampled from it should not be executed (pass ``mask=finite`` to ``act``)."""

    obs: dict
    rgb: Optional[jnp.ndarray]
    finite: jnp.ndarray


def observation_finite(obs: dict) -> jnp.ndarray:
    """(B,) bool: every floating-point entry of the batched observation ``obs`` is finite, per environment."""
    finite = None
    for value in obs.values():
        if jnp.issubdtype(value.dtype, jnp.floating):
            ok = jnp.all(jnp.isfinite(value).reshape(value.shape[0], -1), axis=1)
            finite = ok if finite is None else finite & ok
    return finite


def _zero_nonfinite(obs: dict) -> dict:
    return {k: jnp.where(jnp.isfinite(v), v, 0) if jnp.issubdtype(v.dtype, jnp.floating) else v
            for k, v in obs.items()}


def observe(task, trained, states, ft: FTHistory, render_keys: jnp.ndarray,
            cloud_key: Optional[jax.Array] = None) -> Observed:
    """The policy's observation of the batched task ``states`` (``Observed``; jittable).

    trained: a ``foarjax.runs.artifacts.TrainedPolicy`` (its policy_cfg.obs, pipeline_cfg and norm_stats
    are used). ft: the ``FTHistory`` of these environments. render_keys: (B, 2) one key per environment for
    the camera's noise (``task.render``); cloud_key: a key for ``pipeline_cfg.num_points`` subsampling
    (None: a fixed key). Point clouds are built as in training (``build_observation``, no augmentation):
    depth in m from ``task.render`` back-projected into the camera frame, cropped to the workspace box;
    pixels with no return (0) or a non-finite depth are masked out. State observations are
    ``task.observe_state`` (world frame, m) normalized by the norm stats' state range.
    """
    if trained.policy_cfg.obs == "state":
        obs = build_state_observation(jax.vmap(task.observe_state)(states), ft.camera, trained.norm_stats)
        rgb = None
    else:
        batch = render_keys.shape[0]
        cam_cfg = task.camera_config()
        rgb, depth = jax.vmap(task.render)(states, render_keys)
        obs = build_observation(rgb, depth, jnp.broadcast_to(camera_intrinsics(cam_cfg), (batch, 3, 3)),
                                jnp.broadcast_to(camera_to_world(cam_cfg), (batch, 4, 4)), ft.camera,
                                trained.pipeline_cfg, trained.norm_stats, cloud_key)
    return Observed(obs=_zero_nonfinite(obs), rgb=rgb, finite=observation_finite(obs))


def tcp_position(task, states) -> jnp.ndarray:
    """(B, 3) the TCP position of every environment, world frame, m."""
    return jax.vmap(lambda s: s.data.site_xpos[task.robot.tcp_site])(states)


def act(task, trained, ctrl: Controller, states, ft: FTHistory, phi: jnp.ndarray, chunk: jnp.ndarray, *,
        mask: Optional[jnp.ndarray] = None) -> tuple[Controller, jnp.ndarray]:
    """Algorithm 1, lines 5-17: a policy's output into the controller's buffers (jittable).

    phi: (B,) future-contact probability; chunk: (B, T_a, 10) the policy's normalized camera-frame chunk,
    mapped to the world frame (m) with ``trained.norm_stats`` and the task camera (``chunk_to_world``).
    The thresholds test the newest F/T reading minus ``ft.tare``. An environment is left out (its buffers
    keep running out its earlier chunks, then ``next_target`` holds its last target) where ``mask`` is
    False or its φ or chunk is not finite. Returns (controller, used (B,) bool: the chunk was added).
    """
    chunk = chunk_to_world(chunk.astype(jnp.float32), trained.norm_stats, camera_to_world(task.camera_config()))
    phi = phi.astype(jnp.float32)
    used = jnp.all(jnp.isfinite(chunk), axis=(1, 2)) & jnp.isfinite(phi)
    if mask is not None:
        used = used & mask
    latest = ft.latest - ft.tare
    ctrl = on_inference(ctrl, jnp.where(used, phi, 0.0), jnp.where(used[:, None, None], chunk, 0.0),
                        latest[:, :3], latest[:, 3:], tcp_position(task, states), mask=used)
    return ctrl, used


def next_target(ctrl: Controller, states) -> tuple[jnp.ndarray, jnp.ndarray, Controller]:
    """Algorithm 1, line 18: the target (B, 10) world frame that ``task.step`` takes this control step,
    valid (B,) bool (False: no chunk covers the step, so the environment's previous target is held) and
    the controller with its buffers popped."""
    action, valid, ctrl = control_tick(ctrl)
    return jnp.where(valid[:, None], action, states.prev_target), valid, ctrl
