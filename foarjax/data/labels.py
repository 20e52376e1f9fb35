"""Future-contact labels: is the tool in contact anywhere in a window around each control step?

The label trains FoAR's contact predictor φ. A control step t is labelled "contact" when the
magnitude of the force |F| exceeds ``force_threshold`` or the torque |τ| exceeds ``torque_threshold``
at any F/T sample whose time lies in [t − window_past_s, t + window_future_s] (the paper: ±2 s).

The F/T stream is the *raw* sensor reading: the per-episode bias, noise and the gripper and tool weight
are all in it, and the thresholds (8 N, 5 N·m) apply to it as they did for the authors. A tool held
steady loads the sensor by its weight, which is why the thresholds sit well above it. Optionally
(``subtract_static_load=True``) the mean of the first ``static_window_s`` of the episode (before the
grasp, when the arm is still: bias plus gripper weight) is subtracted first. It removes the constant
part only; the tool's weight after the grasp and the gripper weight's rotation with the wrist stay in.

Windows are whole F/T samples: ``round(window_s · ft_rate)`` samples either side of the step's own
sample, inclusive, clipped at the episode's ends (the authors pad by repeating the end samples, which
gives the same maximum). The authors' code takes the 200 samples up to and including the current one
and the 300 after it: ``window_past_s=1.99, window_future_s=3.0`` reproduces that set exactly, and
its training script uses ``torque_threshold=8``.

All functions are pure jnp, jittable and vmappable over episodes (pass ``ft_length`` for padded ones).
"""

from __future__ import annotations

import jax.numpy as jnp

from foarjax.common.checks import check_array


def samples_in(window_s, ft_rate) -> jnp.ndarray:
    """Whole F/T samples in a window of ``window_s`` seconds: ``round(window_s · ft_rate)`` int32."""
    return jnp.round(jnp.asarray(window_s, jnp.float32) * jnp.asarray(ft_rate, jnp.float32)).astype(jnp.int32)


def static_load(ft, *, ft_rate=100.0, static_window_s=0.5, ft_length=None) -> jnp.ndarray:
    """Mean raw F/T (6,) over the first ``static_window_s`` of an episode (bias + static load), N / N·m."""
    check_array("ft", ft, (None, 6))
    num = ft.shape[0] if ft_length is None else ft_length
    count = jnp.clip(jnp.minimum(samples_in(static_window_s, ft_rate), num), 1, ft.shape[0])
    weights = (jnp.arange(ft.shape[0]) < count).astype(ft.dtype)
    return (weights[:, None] * ft).sum(axis=0) / count.astype(ft.dtype)


def contact_mask(ft, *, force_threshold=8.0, torque_threshold=5.0) -> jnp.ndarray:
    """(…,) bool: |F| > ``force_threshold`` (N) or |τ| > ``torque_threshold`` (N·m) per F/T sample (…, 6)."""
    ft = jnp.asarray(ft)
    if ft.shape[-1:] != (6,):
        raise ValueError(f"ft: expected shape (..., 6) (force xyz, torque xyz), got {ft.shape}")
    force = jnp.linalg.norm(ft[..., :3], axis=-1)
    torque = jnp.linalg.norm(ft[..., 3:], axis=-1)
    return (force > force_threshold) | (torque > torque_threshold)


def future_contact_labels(ft, frame_ft_index, *, force_threshold=8.0, torque_threshold=5.0,
                          window_past_s=2.0, window_future_s=2.0, ft_rate=100.0,
                          subtract_static_load=False, static_window_s=0.5, ft_length=None) -> jnp.ndarray:
    """(T,) bool future-contact label per control step.

    ft: (T_ft, 6) float, raw wrist F/T at ``ft_rate`` Hz (N, N·m; any frame: only magnitudes matter).
    frame_ft_index: (T,) int, the F/T sample aligned with each control step (``frame_ft_indices``).
    ft_length: number of valid F/T samples when ``ft`` is padded (default: all ``T_ft``).
    """
    check_array("ft", ft, (None, 6))
    check_array("frame_ft_index", frame_ft_index, (None,), dtype_kind="iu")
    if ft.shape[0] == 0:
        raise ValueError("ft: empty F/T trace")
    ft = jnp.asarray(ft, jnp.float32)
    num = ft.shape[0] if ft_length is None else jnp.clip(jnp.asarray(ft_length, jnp.int32), 1, ft.shape[0])
    if subtract_static_load:
        ft = ft - static_load(ft, ft_rate=ft_rate, static_window_s=static_window_s, ft_length=num)
    exceeds = contact_mask(ft, force_threshold=force_threshold, torque_threshold=torque_threshold)
    # A prefix sum turns "any exceedance in [lo, hi]" into one subtraction per step: no loop over windows.
    prefix = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(exceeds.astype(jnp.int32))])
    centre = jnp.clip(jnp.asarray(frame_ft_index, jnp.int32), 0, num - 1)
    lo = jnp.maximum(centre - samples_in(window_past_s, ft_rate), 0)
    hi = jnp.minimum(centre + samples_in(window_future_s, ft_rate), num - 1)
    return prefix[hi + 1] - prefix[lo] > 0


def frame_ft_indices(ft_time, frame_time) -> jnp.ndarray:
    """(T,) int32: index of the F/T sample nearest in time to each frame (the authors' alignment).

    ft_time: (T_ft,) increasing seconds; frame_time: (T,) seconds. Ties go to the earlier sample.
    """
    check_array("ft_time", ft_time, (None,))
    check_array("frame_time", frame_time, (None,))
    ft_time, frame_time = jnp.asarray(ft_time), jnp.asarray(frame_time)
    if ft_time.shape[0] == 0:
        raise ValueError("ft_time: empty F/T trace")
    right = jnp.clip(jnp.searchsorted(ft_time, frame_time, side="left"), 0, ft_time.shape[0] - 1)
    left = jnp.clip(right - 1, 0, ft_time.shape[0] - 1)
    take_left = jnp.abs(frame_time - ft_time[left]) <= jnp.abs(ft_time[right] - frame_time)
    return jnp.where(take_left, left, right).astype(jnp.int32)
