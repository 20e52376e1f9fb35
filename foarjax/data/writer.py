"""Write episodes to disk as DP-style flat ``.npy`` arrays plus ``meta.json``, atomically.

Layout of a dataset folder (every array memory-mappable with ``np.load(..., mmap_mode="r")``)::

    meta.json              schema version, task, rates, features, generator config, checksums
    episode_ends.npy       (E,) int64   end offset of each episode in the control-rate arrays
    ft_episode_ends.npy    (E,) int64   end offset of each episode in the F/T-rate arrays
    <field>.npy            (N, ...)     control-rate fields, N = total control steps
                           (M, ...)     F/T-rate fields, M = total F/T samples
                           (E, ...)     per-episode fields

Episodes arrive stacked over a batch with a static ``T_max`` (what a vmapped rollout returns) and
are trimmed to their ``length`` here. ``DatasetWriter`` streams batch after batch into the files, so
memory stays at one batch however large the dataset; everything goes into ``<dir>.tmp-<random>``
and is moved into place with ``os.replace`` on ``close``, so a crash never leaves a half dataset.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
import secrets
import shutil
from typing import Mapping

import numpy as np

from foarjax.data.schema import (INDEX_FIELDS, SCHEMA_VERSION, STATE_FIELD, FieldSpec, extra_spec, field_specs,
                                 ft_samples_per_step, state_spec)

DATASET_FORMAT = "foarjax-dataset"
META_FILE = "meta.json"
_NPY_HEADER_BYTES = 128  # fixed so the header can be rewritten with the final row count on close


class _NpyAppender:
    """Appends rows to a ``.npy`` file whose header is finalised (with the true shape) on close."""

    def __init__(self, path: str, row_shape: tuple[int, ...], dtype: np.dtype):
        self.path, self.row_shape, self.dtype, self.rows = path, tuple(row_shape), np.dtype(dtype), 0
        self._file = open(path, "wb")
        self._file.write(self._header())

    def _header(self) -> bytes:
        header = repr({"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                       "shape": (self.rows, *self.row_shape)})
        preamble = b"\x93NUMPY\x01\x00"
        body_len = _NPY_HEADER_BYTES - len(preamble) - 2
        if len(header) + 1 > body_len:
            raise ValueError(f"{self.path}: shape {(self.rows, *self.row_shape)} too long for the npy header")
        body = header.ljust(body_len - 1).encode("latin1") + b"\n"
        return preamble + body_len.to_bytes(2, "little") + body

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        self._file.write(rows.tobytes())
        self.rows += rows.shape[0]

    def close(self) -> None:
        self._file.seek(0)
        self._file.write(self._header())
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def sha256_file(path: str, chunk_bytes: int = 1 << 22) -> str:
    """Hex SHA-256 of a whole file (what ``sha256sum`` prints)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(chunk_bytes), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _cast(name: str, x: np.ndarray, dtype: str) -> np.ndarray:
    target = np.dtype(dtype)
    if x.dtype == target:
        return x
    if not np.can_cast(x.dtype, target, casting="same_kind"):
        raise ValueError(f"field {name!r}: dtype {x.dtype} cannot be stored as {target}")
    return x.astype(target)


class DatasetWriter:
    """Streams batches of stacked episodes into a new dataset folder; use as a context manager.

    ``generator_config`` (JSON-able) records how the data was made (task config, seeds, versions).
    ``field_rates`` gives the rate of fields outside the schema (default: per-episode metrics).
    ``overwrite=True`` replaces an existing dataset (only a folder holding a foarjax ``meta.json``
    or an empty one; anything else is refused so a typo cannot delete unrelated files).
    """

    def __init__(self, directory: str, *, task: str, generator_config: Mapping, fps: int = 10,
                 ft_rate: int = 100, overwrite: bool = False, field_rates: Mapping[str, str] | None = None):
        self.directory = os.path.abspath(os.fspath(directory))
        self.task, self.fps, self.ft_rate = str(task), int(fps), int(ft_rate)
        self.ft_per_step = ft_samples_per_step(self.fps, self.ft_rate)
        try:
            self.generator_config = json.loads(json.dumps(dict(generator_config)))
        except TypeError as err:
            raise ValueError(f"generator_config must be JSON-serializable: {err}") from None
        self.field_rates = dict(field_rates or {})
        self.overwrite = overwrite
        _check_replaceable(self.directory, overwrite)
        parent = os.path.dirname(self.directory)
        os.makedirs(parent, exist_ok=True)
        self.tmp_dir = f"{self.directory}.tmp-{secrets.token_hex(4)}"
        os.makedirs(self.tmp_dir)
        self.specs: dict[str, FieldSpec] | None = None
        self.image_size: tuple[int, int] | None = None
        self._files: dict[str, _NpyAppender] = {}
        self._steps = self._ft_samples = 0
        self.num_episodes = 0
        self._closed = False

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _setup(self, batch: Mapping[str, np.ndarray]) -> None:
        rgb = batch.get("rgb")
        if rgb is not None:
            if rgb.ndim != 5:
                raise ValueError(f"field 'rgb': expected shape (E, T_max, H, W, 3), got {rgb.shape}")
            self.image_size = (int(rgb.shape[2]), int(rgb.shape[3]))
        elif "depth" in batch:
            raise ValueError("field 'depth' given without 'rgb'; store both images or neither")
        specs = field_specs(*(self.image_size or (None, None)))
        state = batch.get(STATE_FIELD)
        if state is not None:
            if state.ndim != 3:
                raise ValueError(f"field {STATE_FIELD!r}: expected shape (E, T_max, D), got {state.shape}")
            specs[STATE_FIELD] = state_spec(state.shape[2])
        for name, x in batch.items():
            if name in specs or name in INDEX_FIELDS:
                if name in INDEX_FIELDS:
                    raise ValueError(f"field {name!r} is reserved (the writer computes it)")
                continue
            rate = self.field_rates.get(name, "episode")
            lead = {"control": 2, "ft": 2, "episode": 1}[rate]
            if x.ndim < lead:
                raise ValueError(f"field {name!r}: a {rate}-rate field needs at least {lead} leading dims, "
                                 f"got shape {x.shape}")
            specs[name] = extra_spec(name, x.shape[lead:], x.dtype, rate)
        self.specs = specs
        for name, spec in specs.items():
            self._files[name] = _NpyAppender(os.path.join(self.tmp_dir, f"{name}.npy"), spec.shape, spec.dtype)
        for name in INDEX_FIELDS:
            self._files[name] = _NpyAppender(os.path.join(self.tmp_dir, f"{name}.npy"), (), np.int64)

    def add_episodes(self, episodes: Mapping) -> int:
        """Append a batch: control fields (E, T_max, ...), F/T fields (E, 10 T_max, ...), per-episode (E, ...).

        Returns the number of episodes added. Raises ValueError naming the field for a missing
        field, a wrong shape or dtype, a bad ``length`` or NaN/Inf in the stored (trimmed) part.
        """
        if self._closed:
            raise ValueError("the writer is closed")
        batch = {k: np.asarray(v) for k, v in episodes.items()}
        if "length" not in batch:
            raise ValueError("episodes: missing field 'length' (control steps per episode)")
        length = batch["length"]
        if length.ndim != 1 or length.dtype.kind not in "iu" or length.size == 0:
            raise ValueError(f"field 'length': expected a non-empty (E,) integer array, got "
                             f"shape {length.shape} dtype {length.dtype}")
        if "ee_pos" not in batch or batch["ee_pos"].ndim < 2:
            raise ValueError("episodes: missing field 'ee_pos' with shape (E, T_max, 3)")
        n_ep, t_max = length.shape[0], int(batch["ee_pos"].shape[1])
        if self.specs is None:  # T_max may differ between later batches: each is trimmed on its own
            self._setup(batch)
        if np.any(length < 1) or np.any(length > t_max):
            raise ValueError(f"field 'length': values must lie in [1, T_max={t_max}], got "
                             f"min {length.min()} max {length.max()}")
        missing = sorted(set(self.specs) - set(batch))
        if missing:
            raise ValueError(f"episodes: missing field(s) {missing}")
        unexpected = sorted(set(batch) - set(self.specs))
        if unexpected:
            raise ValueError(f"episodes: field(s) {unexpected} were not in the first batch")
        step_mask = np.arange(t_max)[None, :] < length[:, None]
        ft_mask = np.arange(t_max * self.ft_per_step)[None, :] < (length * self.ft_per_step)[:, None]
        rows = {}
        for name, spec in self.specs.items():
            x = batch[name]
            lead = {"control": (n_ep, t_max), "ft": (n_ep, t_max * self.ft_per_step), "episode": (n_ep,)}
            want = (*lead[spec.rate], *spec.shape)
            if x.shape != want:
                raise ValueError(f"field {name!r}: expected shape {want}, got {x.shape}")
            x = _cast(name, x, spec.dtype)
            if spec.rate == "control":
                x = x[step_mask]
            elif spec.rate == "ft":
                x = x[ft_mask]
            if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
                bad = int(x.size - np.count_nonzero(np.isfinite(x)))
                raise ValueError(f"field {name!r}: {bad} NaN/Inf value(s) in the stored steps")
            rows[name] = x
        for name, x in rows.items():
            self._files[name].append(x)
        ends = self._steps + np.cumsum(length.astype(np.int64))
        ft_ends = self._ft_samples + np.cumsum(length.astype(np.int64) * self.ft_per_step)
        self._files["episode_ends"].append(ends)
        self._files["ft_episode_ends"].append(ft_ends)
        self._steps, self._ft_samples = int(ends[-1]), int(ft_ends[-1])
        self.num_episodes += n_ep
        return n_ep

    def close(self) -> dict:
        """Finalise the files, write ``meta.json`` and move the dataset into place; returns the meta."""
        if self._closed:
            raise ValueError("the writer is already closed")
        if self.num_episodes == 0:
            self.abort()
            raise ValueError("no episodes were added; nothing to write")
        self._closed = True
        for f in self._files.values():
            f.close()
        meta = {
            "format": DATASET_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "task": self.task,
            "fps": self.fps,
            "ft_rate": self.ft_rate,
            "ft_samples_per_step": self.ft_per_step,
            "num_episodes": self.num_episodes,
            "num_steps": self._steps,
            "num_ft_samples": self._ft_samples,
            "image_size": list(self.image_size) if self.image_size else None,
            "features": {n: {**s.to_json(), "file": f"{n}.npy"} for n, s in self.specs.items()},
            "index": {n: {"shape": [], "dtype": "int64", "rate": "episode", "file": f"{n}.npy"}
                      for n in INDEX_FIELDS},
            "generator_config": self.generator_config,
            "checksums": {os.path.basename(f.path): sha256_file(f.path) for f in self._files.values()},
            "created": _creation_info(),
        }
        tmp_meta = os.path.join(self.tmp_dir, META_FILE + ".partial")
        with open(tmp_meta, "w") as f:
            json.dump(meta, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_meta, os.path.join(self.tmp_dir, META_FILE))
        self._move_into_place()
        return meta

    def _move_into_place(self) -> None:
        if not os.path.exists(self.directory):
            os.replace(self.tmp_dir, self.directory)
            return
        _check_replaceable(self.directory, self.overwrite)
        old = f"{self.directory}.old-{secrets.token_hex(4)}"
        os.replace(self.directory, old)
        os.replace(self.tmp_dir, self.directory)
        shutil.rmtree(old)

    def abort(self) -> None:
        """Drop everything written so far."""
        self._closed = True
        for f in self._files.values():
            if not f._file.closed:
                f._file.close()
        shutil.rmtree(self.tmp_dir, ignore_errors=True)


def _check_replaceable(directory: str, overwrite: bool) -> None:
    if not os.path.exists(directory):
        return
    if not overwrite:
        raise FileExistsError(f"{directory} already exists; pass overwrite=True (--overwrite) to replace it")
    if not os.path.isdir(directory):
        raise FileExistsError(f"{directory} exists and is not a folder; refusing to replace it")
    entries = os.listdir(directory)
    meta_path = os.path.join(directory, META_FILE)
    if entries and not os.path.isfile(meta_path):
        raise FileExistsError(f"{directory} is not empty and holds no {META_FILE}; refusing to replace it")
    if entries:
        try:
            with open(meta_path) as f:
                is_dataset = json.load(f).get("format") == DATASET_FORMAT
        except (OSError, ValueError, AttributeError):
            is_dataset = False
        if not is_dataset:
            raise FileExistsError(f"{directory} does not hold a foarjax dataset; refusing to replace it")


def _creation_info() -> dict:
    from foarjax import __version__

    return {"utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "foarjax": __version__, "numpy": np.__version__, "python": platform.python_version()}


def write_dataset(directory: str, episodes: Mapping, *, task: str, generator_config: Mapping,
                  fps: int = 10, ft_rate: int = 100, overwrite: bool = False,
                  field_rates: Mapping[str, str] | None = None) -> dict:
    """Write one batch of stacked episodes (see ``DatasetWriter.add_episodes``) as a dataset; returns meta."""
    writer = DatasetWriter(directory, task=task, generator_config=generator_config, fps=fps, ft_rate=ft_rate,
                           overwrite=overwrite, field_rates=field_rates)
    try:
        writer.add_episodes(episodes)
    except BaseException:
        writer.abort()
        raise
    return writer.close()
