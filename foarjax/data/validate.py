"""Check a dataset folder before anyone trains on it: every problem raises ``DatasetError`` by name.

Checks, cheapest first: ``meta.json`` present and of this schema version and task; every field's file
present with the shape and dtype ``meta.json`` promises (from the ``.npy`` header, without reading the
data) and not truncated; the episode index consistent (ends increasing, matching the row counts, F/T
samples = ``ft_samples_per_step`` x steps, ``length`` = ends differences); no NaN/Inf in float fields;
SHA-256 checksums.
"""

from __future__ import annotations

import json
import os

import numpy as np

from foarjax.data.schema import INDEX_FIELDS, SCHEMA_VERSION, STATE_FIELD, field_specs, state_spec
from foarjax.data.writer import DATASET_FORMAT, META_FILE, sha256_file

_META_KEYS = ("schema_version", "task", "fps", "ft_rate", "ft_samples_per_step", "num_episodes",
              "num_steps", "num_ft_samples", "image_size", "features", "index", "checksums")
_SCAN_ROWS_BYTES = 1 << 25  # NaN scan reads about 32 MB at a time, so huge files stay out of memory


class DatasetError(ValueError):
    """A dataset on disk is missing, corrupt, truncated or of the wrong version/task."""


def read_npy_header(path: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset in bytes) of a ``.npy`` file, reading only its header."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            offset = f.tell()
    except (ValueError, OSError, SyntaxError) as err:
        raise DatasetError(f"{os.path.basename(path)}: unreadable .npy header ({err})") from None
    if fortran:
        raise DatasetError(f"{os.path.basename(path)}: Fortran-ordered arrays are not supported")
    return tuple(shape), dtype, offset


def load_meta(directory: str) -> dict:
    """Parse ``meta.json``; checks the folder, format, schema version and required keys."""
    if not os.path.isdir(directory):
        raise DatasetError(f"dataset folder {directory} does not exist")
    path = os.path.join(directory, META_FILE)
    if not os.path.isfile(path):
        raise DatasetError(f"{directory}: missing {META_FILE} (not a dataset, or its writing never finished)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except ValueError as err:
        raise DatasetError(f"{META_FILE}: not valid JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{META_FILE}: format is not {DATASET_FORMAT!r}")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{META_FILE}: schema version {meta.get('schema_version')!r} does not match this "
                           f"foarjax's schema version {SCHEMA_VERSION}; regenerate the dataset")
    missing = [k for k in _META_KEYS if k not in meta]
    if missing:
        raise DatasetError(f"{META_FILE}: missing key(s) {missing}")
    return meta


def _check_schema(meta: dict) -> None:
    image_size = meta["image_size"]
    try:
        specs = field_specs(*(image_size or (None, None)))
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{META_FILE}: bad image_size {image_size!r} ({err})") from None
    features = meta["features"]
    if STATE_FIELD in features:  # optional; when present it must be a (D,) float32 control-rate field
        shape = features[STATE_FIELD].get("shape") or [0]
        try:
            specs[STATE_FIELD] = state_spec(shape[0])
        except (TypeError, ValueError, IndexError) as err:
            raise DatasetError(f"field {STATE_FIELD!r}: bad shape {shape!r} in {META_FILE} ({err})") from None
    for name, spec in specs.items():
        if name not in features:
            raise DatasetError(f"field {name!r}: missing from {META_FILE} features")
        got = features[name]
        if (tuple(got.get("shape", ())), got.get("dtype"), got.get("rate")) != (spec.shape, spec.dtype, spec.rate):
            raise DatasetError(f"field {name!r}: {META_FILE} says shape {got.get('shape')} dtype {got.get('dtype')} "
                               f"rate {got.get('rate')}, the schema says {list(spec.shape)} {spec.dtype} {spec.rate}")


def _rows_for_rate(meta: dict, rate: str) -> int:
    return {"control": meta["num_steps"], "ft": meta["num_ft_samples"], "episode": meta["num_episodes"]}[rate]


def _check_file(directory: str, name: str, info: dict, rows: int) -> None:
    if not isinstance(info, dict) or not {"shape", "dtype", "file"} <= set(info):
        raise DatasetError(f"field {name!r}: {META_FILE} entry needs shape, dtype and file, got {info!r}")
    try:
        np.dtype(info["dtype"])
    except TypeError:
        raise DatasetError(f"field {name!r}: unknown dtype {info['dtype']!r} in {META_FILE}") from None
    path = os.path.join(directory, info["file"])
    if not os.path.isfile(path):
        raise DatasetError(f"field {name!r}: missing file {os.path.basename(path)}")
    shape, dtype, offset = read_npy_header(path)
    want_shape = (rows, *info["shape"])
    if dtype != np.dtype(info["dtype"]):
        raise DatasetError(f"field {name!r}: dtype {dtype} in the file, {META_FILE} says {info['dtype']}")
    if shape[1:] != want_shape[1:]:
        raise DatasetError(f"field {name!r}: per-row shape {shape[1:]} in the file, {META_FILE} says "
                           f"{want_shape[1:]}")
    if shape[0] < rows:
        raise DatasetError(f"field {name!r}: truncated, {shape[0]} rows in the file, {META_FILE} says {rows}")
    if shape[0] != rows:
        raise DatasetError(f"field {name!r}: {shape[0]} rows in the file, {META_FILE} says {rows}")
    want_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    have_bytes = os.path.getsize(path) - offset
    if have_bytes < want_bytes:
        raise DatasetError(f"field {name!r}: truncated file, {have_bytes} of {want_bytes} data bytes present")
    if have_bytes > want_bytes:
        raise DatasetError(f"field {name!r}: {have_bytes - want_bytes} unexpected bytes after the data")


def _check_ends(name: str, ends: np.ndarray, total: int) -> np.ndarray:
    if ends.size and ends[0] < 1:
        raise DatasetError(f"{name}: first episode ends at {ends[0]}; every episode needs >= 1 row")
    steps = np.diff(ends)
    if np.any(steps < 1):
        bad = int(np.argmax(steps < 1)) + 1
        raise DatasetError(f"{name}: not strictly increasing at episode {bad} "
                           f"({ends[bad - 1]} then {ends[bad]})")
    if ends.size and ends[-1] != total:
        beyond = "beyond" if ends[-1] > total else "short of"
        raise DatasetError(f"{name}: last end {ends[-1]} is {beyond} the {total} stored rows (truncated?)")
    return np.diff(ends, prepend=0)


def _check_index(directory: str, meta: dict) -> None:
    ends = np.load(os.path.join(directory, meta["index"]["episode_ends"]["file"]))
    ft_ends = np.load(os.path.join(directory, meta["index"]["ft_episode_ends"]["file"]))
    lengths = _check_ends("episode_ends", ends, meta["num_steps"])
    ft_lengths = _check_ends("ft_episode_ends", ft_ends, meta["num_ft_samples"])
    per_step = meta["ft_samples_per_step"]
    if per_step * meta["fps"] != meta["ft_rate"]:
        raise DatasetError(f"{META_FILE}: ft_samples_per_step {per_step} x fps {meta['fps']} != ft_rate "
                           f"{meta['ft_rate']}")
    if not np.array_equal(ft_lengths, lengths * per_step):
        bad = int(np.argmax(ft_lengths != lengths * per_step))
        raise DatasetError(f"ft_episode_ends: episode {bad} has {ft_lengths[bad]} F/T samples for "
                           f"{lengths[bad]} steps (expected {per_step} per step)")
    stored = np.load(os.path.join(directory, meta["features"]["length"]["file"]))
    if not np.array_equal(stored, lengths):
        bad = int(np.argmax(stored != lengths))
        raise DatasetError(f"field 'length': episode {bad} says {stored[bad]} steps, episode_ends give {lengths[bad]}")


def _check_finite(directory: str, name: str, info: dict) -> None:
    array = np.load(os.path.join(directory, info["file"]), mmap_mode="r")
    row_bytes = max(1, array.itemsize * int(np.prod(array.shape[1:], dtype=np.int64)))
    step = max(1, _SCAN_ROWS_BYTES // row_bytes)
    for start in range(0, array.shape[0], step):
        chunk = np.asarray(array[start:start + step])
        finite = np.isfinite(chunk)
        if not finite.all():
            row = start + int(np.argmax(~finite.reshape(chunk.shape[0], -1).all(axis=1)))
            raise DatasetError(f"field {name!r}: NaN/Inf at row {row}")


def validate_dataset(directory: str, *, check_checksums: bool = True, check_values: bool = True,
                     expected_task: str | None = None) -> dict:
    """Validate a dataset folder; returns its meta or raises ``DatasetError`` naming field and problem.

    ``check_values`` scans float fields for NaN/Inf; ``check_checksums`` re-hashes every file (both read
    all the data; without them only headers and the small index arrays are read).
    """
    directory = os.fspath(directory)
    meta = load_meta(directory)
    if expected_task is not None and meta["task"] != expected_task:
        raise DatasetError(f"{META_FILE}: dataset is for task {meta['task']!r}, expected {expected_task!r}")
    _check_schema(meta)
    for name, info in meta["features"].items():
        if not isinstance(info, dict) or info.get("rate") not in ("control", "ft", "episode"):
            raise DatasetError(f"field {name!r}: unknown rate in {META_FILE} entry {info!r}")
        _check_file(directory, name, info, _rows_for_rate(meta, info["rate"]))
    for name in INDEX_FIELDS:
        if name not in meta["index"]:
            raise DatasetError(f"{META_FILE}: index entry {name!r} missing")
        _check_file(directory, name, meta["index"][name], meta["num_episodes"])
    _check_index(directory, meta)
    if check_values:
        for name, info in meta["features"].items():
            if np.dtype(info["dtype"]).kind == "f":
                _check_finite(directory, name, info)
    if check_checksums:
        files = {info["file"]: name for name, info in {**meta["features"], **meta["index"]}.items()}
        for file_name, name in files.items():
            if file_name not in meta["checksums"]:
                raise DatasetError(f"field {name!r}: no checksum for {file_name} in {META_FILE}")
            if sha256_file(os.path.join(directory, file_name)) != meta["checksums"][file_name]:
                raise DatasetError(f"field {name!r}: checksum mismatch for {file_name} (file changed or corrupt)")
    return meta
