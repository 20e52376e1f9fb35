"""The on-disk episode schema: which fields a dataset holds, their per-step shapes, dtypes and rates.

A dataset stores three kinds of fields (see docs/reference/dataset.md, "sim -> data"):

- ``"control"`` rate (10 Hz): one row per control step, all episodes concatenated, split by
  ``episode_ends``;
- ``"ft"`` rate (100 Hz): one row per F/T sample, split by ``ft_episode_ends``;
- ``"episode"`` rate: one row per episode (seed, length, camera calibration, task metrics).

Image fields (``rgb``, ``depth``) take their per-step shape from the task camera's resolution and are
absent when a dataset was generated without rendering.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SCHEMA_VERSION = 1
"""Bumped whenever a change to this module makes older datasets unreadable."""

RATES = ("control", "ft", "episode")
IMAGE_FIELDS = ("rgb", "depth")
INDEX_FIELDS = ("episode_ends", "ft_episode_ends")
"""Cumulative end offsets (E,) int64 into the control-rate and F/T-rate arrays."""


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One stored field. ``shape`` is per row (per step, per F/T sample or per episode)."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    rate: str
    doc: str

    def to_json(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype, "rate": self.rate}


def _core_specs() -> tuple[FieldSpec, ...]:
    return (
        FieldSpec("ee_pos", (3,), "float32", "control", "TCP position, world frame, m"),
        FieldSpec("ee_quat", (4,), "float32", "control", "TCP orientation (w, x, y, z), world frame"),
        FieldSpec("gripper_width", (), "float32", "control", "finger opening, m"),
        FieldSpec("action", (10,), "float32", "control",
                  "10 Hz target: xyz (m) + 6-D rotation + width (m), camera frame"),
        FieldSpec("progress", (), "float32", "control", "task progress in [0, 1]"),
        FieldSpec("phase", (), "int32", "control",
                  "expert phase id (0 approach/grasp, 1 contact work, 2 put down, 3 done)"),
        FieldSpec("ft", (6,), "float32", "ft",
                  "raw wrist force (N) and torque (N m), sensor frame, bias + noise + load included"),
        FieldSpec("ft_time", (), "float32", "ft", "seconds since episode start"),
        FieldSpec("ft_sensor_quat", (4,), "float32", "ft",
                  "sensor-frame orientation (w, x, y, z) in the world frame at each F/T sample"),
        FieldSpec("seed", (), "int64", "episode", "the episode's generator seed"),
        FieldSpec("length", (), "int32", "episode", "number of control steps"),
        FieldSpec("intrinsics", (3, 3), "float32", "episode", "pinhole camera matrix, pixels"),
        FieldSpec("cam_to_world", (4, 4), "float32", "episode", "camera pose (OpenCV axes) in the world"),
        FieldSpec("score", (), "float32", "episode", "the task's metric"),
        FieldSpec("success", (), "bool", "episode", "the expert succeeded"),
    )


def image_specs(height: int, width: int) -> tuple[FieldSpec, FieldSpec]:
    """The ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) uint16 millimetre specs for one camera."""
    if int(height) < 1 or int(width) < 1:
        raise ValueError(f"camera resolution must be positive, got {height}x{width}")
    h, w = int(height), int(width)
    return (
        FieldSpec("rgb", (h, w, 3), "uint8", "control", "global camera colour image"),
        FieldSpec("depth", (h, w), "uint16", "control",
                  "depth along the optical axis, mm, 0 = no return"),
    )


STATE_FIELD = "state"
"""The task's privileged state observation (``Task.observe_state``): optional, absent in datasets written
before state observations were recorded."""


def state_spec(dim: int) -> FieldSpec:
    """The ``state`` (dim,) float32 spec: the task's state observation at each control step."""
    if int(dim) < 1:
        raise ValueError(f"state observation size must be positive, got {dim}")
    return FieldSpec(STATE_FIELD, (int(dim),), "float32", "control",
                     "privileged scene state (Task.observe_state; world frame, m): no post-grasp tool pose")


def field_specs(height: int | None, width: int | None) -> dict[str, FieldSpec]:
    """All required fields for a camera of ``height`` x ``width`` pixels (None: no images stored)."""
    specs = list(_core_specs())
    if (height is None) != (width is None):
        raise ValueError("give both camera height and width, or neither (no images)")
    if height is not None:
        specs = list(image_specs(height, width)) + specs
    return {s.name: s for s in specs}


def ft_samples_per_step(fps: int, ft_rate: int) -> int:
    """F/T samples per control step (10 at 10 Hz / 100 Hz); the rates must divide evenly."""
    if fps <= 0 or ft_rate <= 0:
        raise ValueError(f"fps and ft_rate must be positive, got fps={fps}, ft_rate={ft_rate}")
    if ft_rate % fps:
        raise ValueError(f"ft_rate ({ft_rate} Hz) must be a whole multiple of fps ({fps} Hz)")
    return ft_rate // fps


def extra_spec(name: str, row_shape: tuple[int, ...], dtype, rate: str) -> FieldSpec:
    """A field outside the schema (task-specific metrics); only numeric and bool dtypes are stored."""
    if rate not in RATES:
        raise ValueError(f"field {name!r}: unknown rate {rate!r}; expected one of {RATES}")
    dt = np.dtype(dtype)
    if dt.kind not in "biuf":
        raise ValueError(f"field {name!r}: dtype {dt} cannot be stored (numeric or bool only)")
    return FieldSpec(name, tuple(int(s) for s in row_shape), dt.name, rate, "task-specific field")
