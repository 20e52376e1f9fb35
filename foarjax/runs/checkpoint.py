"""Checkpoints: params, model state, optimizer state, step, RNG, config and extras, saved atomically.

Layout of a run folder (``save_checkpoint`` keeps the newest ``keep`` of them)::

    <run>/ckpt_<step>/arrays.npz    every array under a readable path key, e.g. params/point_encoder/conv1/w
    <run>/ckpt_<step>/arrays.1.npz  ... further shards when the arrays exceed ``max_file_bytes`` (15 MB)
    <run>/ckpt_<step>/tree.json     format version, step, the pytree structure, dtypes, the shards' checksums
    <run>/ckpt_<step>/config.json   the resolved config (plain JSON)

Shards keep every file at most ``max_file_bytes`` (an array larger than that gets a file of its own), so
a checkpoint can travel where files are size-limited (a job's returned outputs, an attachment).

A checkpoint is written into a temporary folder next to its final place and moved there with one
``os.replace``, so a crash never leaves a half-written ``ckpt_<step>``. Pytrees may nest dicts (string
keys), lists, tuples, NamedTuples, None and arrays (including bfloat16 and typed PRNG keys).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import re
import shutil
import tempfile
import zipfile
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

FORMAT_VERSION = 1
_CKPT_RE = re.compile(r"^ckpt_(\d+)$")
MAX_FILE_BYTES = 15_000_000
"""Default largest arrays file of a checkpoint (bytes)."""
_NPZ_ENTRY_OVERHEAD = 512  # zip and npy headers per array, bytes (generous)


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, from another format version or does not match ``like``."""


class Checkpoint(NamedTuple):
    """What ``load_checkpoint`` returns."""

    params: Any
    state: Any
    opt_state: Any
    step: int
    rng: Any
    config: dict
    extra: Any
    path: str


def _encode(tree: Any, path: str, arrays: dict, dtypes: dict) -> dict:
    """Structure description of ``tree``; fills ``arrays`` (npz-storable) and ``dtypes`` by path key."""
    if tree is None:
        return {"kind": "none"}
    if isinstance(tree, dict):
        for k in tree:
            if not isinstance(k, str) or "/" in k or not k:
                raise CheckpointError(f"checkpoint: dict key {k!r} at {path or '<root>'} must be a non-empty str "
                                      "without '/'")
        return {"kind": "dict", "items": {k: _encode(v, f"{path}/{k}", arrays, dtypes) for k, v in tree.items()}}
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        cls = type(tree)
        return {"kind": "namedtuple", "class": f"{cls.__module__}:{cls.__qualname__}",
                "items": {f: _encode(getattr(tree, f), f"{path}/{f}", arrays, dtypes) for f in tree._fields}}
    if isinstance(tree, (list, tuple)):
        return {"kind": "list" if isinstance(tree, list) else "tuple",
                "items": [_encode(v, f"{path}/{i}", arrays, dtypes) for i, v in enumerate(tree)]}
    key = path.lstrip("/")
    x = tree
    leaf = {"kind": "array", "key": key}
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        leaf["prng_impl"] = str(jax.random.key_impl(x))
        x = jax.random.key_data(x)
    x = np.asarray(x)
    dtypes[key] = str(x.dtype)
    if x.dtype.kind not in "biufc":
        # bfloat16 and other extension dtypes: store the raw bits, the dtype name restores them.
        x = x.view(f"u{x.dtype.itemsize}")
    arrays[key] = x
    leaf["shape"] = list(x.shape)
    return leaf


# modules whose NamedTuples older checkpoints name by their former top-level path
_MOVED_MODULES = {"foarjax.optim": "foarjax.training.optim"}


def _decode(desc: dict, arrays: dict, dtypes: dict) -> Any:
    kind = desc["kind"]
    if kind == "none":
        return None
    if kind == "dict":
        return {k: _decode(v, arrays, dtypes) for k, v in desc["items"].items()}
    if kind == "namedtuple":
        module, _, qualname = desc["class"].partition(":")
        module = _MOVED_MODULES.get(module, module)
        try:
            cls = importlib.import_module(module)
            for part in qualname.split("."):
                cls = getattr(cls, part)
        except (ImportError, AttributeError) as err:
            raise CheckpointError(f"checkpoint: cannot import NamedTuple class {desc['class']}: {err}") from err
        return cls(**{k: _decode(v, arrays, dtypes) for k, v in desc["items"].items()})
    if kind in ("list", "tuple"):
        items = [_decode(v, arrays, dtypes) for v in desc["items"]]
        return items if kind == "list" else tuple(items)
    key = desc["key"]
    x = arrays[key]
    dtype = jnp.dtype(dtypes[key])
    if x.dtype != dtype:
        x = x.view(dtype)
    x = jnp.asarray(x)
    if "prng_impl" in desc:
        x = jax.random.wrap_key_data(x, impl=desc["prng_impl"])
    return x


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def list_checkpoints(directory: str) -> list[tuple[int, str]]:
    """(step, path) of every ``ckpt_<step>`` folder in a run folder, oldest first."""
    if not os.path.isdir(directory):
        return []
    found = [(int(m.group(1)), os.path.join(directory, name))
             for name in os.listdir(directory) if (m := _CKPT_RE.match(name))]
    return sorted(found)


def shard_names(arrays: dict, max_file_bytes: int) -> list[list[str]]:
    """The array names of each shard, in order, so that no shard exceeds ``max_file_bytes`` unless one
    array alone does (it then gets a shard of its own)."""
    shards, size = [[]], 0
    for name, value in arrays.items():
        nbytes = int(np.asarray(value).nbytes) + _NPZ_ENTRY_OVERHEAD
        if shards[-1] and size + nbytes > max_file_bytes:
            shards.append([])
            size = 0
        shards[-1].append(name)
        size += nbytes
    return shards


def _shard_file(index: int) -> str:
    return "arrays.npz" if index == 0 else f"arrays.{index}.npz"


def save_checkpoint(directory: str, *, params, state, opt_state, step: int, rng, config: dict,
                    extra: Any = None, keep: int = 3, max_file_bytes: int = MAX_FILE_BYTES) -> str:
    """Write ``<directory>/ckpt_<step>`` atomically and delete all but the newest ``keep``; returns its path.

    ``config``: a JSON-able dict (e.g. ``foarjax.common.config.to_dict`` of the run's configs); ``extra``: any
    pytree of arrays (normalization statistics, data-loader state) or None. The arrays are split over
    files of at most ``max_file_bytes`` (see the module docstring).
    """
    if max_file_bytes < 1:
        raise CheckpointError(f"checkpoint: max_file_bytes must be >= 1, got {max_file_bytes}")
    if keep < 1:
        raise CheckpointError(f"checkpoint: keep must be >= 1, got {keep}")
    step = int(step)
    arrays: dict = {}
    dtypes: dict = {}
    tree = {"params": params, "state": state, "opt_state": opt_state, "rng": rng, "extra": extra}
    structure = {k: _encode(v, k, arrays, dtypes) for k, v in tree.items()}
    try:
        config_text = json.dumps(config, indent=2, sort_keys=True)
    except TypeError as err:
        raise CheckpointError(f"checkpoint: config is not JSON-serializable: {err}") from err

    os.makedirs(directory, exist_ok=True)
    final = os.path.join(directory, f"ckpt_{step}")
    tmp = tempfile.mkdtemp(prefix=f".tmp_ckpt_{step}_", dir=directory)
    try:
        files = []
        for index, names in enumerate(shard_names(arrays, max_file_bytes)):
            npz_path = os.path.join(tmp, _shard_file(index))
            with open(npz_path, "wb") as f:
                np.savez(f, **{name: arrays[name] for name in names})
                f.flush()
                os.fsync(f.fileno())
            files.append({"file": _shard_file(index), "sha256": _sha256(npz_path)})
        meta = {"format_version": FORMAT_VERSION, "step": step, "structure": structure, "dtypes": dtypes,
                "arrays_files": files}
        with open(os.path.join(tmp, "tree.json"), "w") as f:
            json.dump(meta, f)
        with open(os.path.join(tmp, "config.json"), "w") as f:
            f.write(config_text)
        if os.path.exists(final):
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for _, old in list_checkpoints(directory)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _resolve(directory: str, step: int | None) -> str:
    if not os.path.exists(directory):
        raise CheckpointError(f"checkpoint: {directory} does not exist")
    if os.path.exists(os.path.join(directory, "tree.json")) and step is None:
        return directory
    found = list_checkpoints(directory)
    if not found:
        raise CheckpointError(f"checkpoint: no ckpt_<step> folder (and no tree.json) in {directory}")
    if step is None:
        return found[-1][1]
    for s, path in found:
        if s == step:
            return path
    raise CheckpointError(f"checkpoint: step {step} not in {directory}; available: {[s for s, _ in found]}")


def _check_like(saved: Any, like: Any, path: str) -> None:
    """Raise CheckpointError at the first path where structure, shape or dtype differ."""
    s_leaves, s_def = jax.tree_util.tree_flatten_with_path(saved)
    l_leaves, l_def = jax.tree_util.tree_flatten_with_path(like)
    s_paths = [jax.tree_util.keystr(p) for p, _ in s_leaves]
    l_paths = [jax.tree_util.keystr(p) for p, _ in l_leaves]
    if s_def != l_def:
        missing = sorted(set(l_paths) - set(s_paths))
        unexpected = sorted(set(s_paths) - set(l_paths))
        raise CheckpointError(f"checkpoint: structure of {path!r} does not match `like`: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]} (saved {s_def}, wanted {l_def})"[:2000])
    for (p, s), (_, w) in zip(s_leaves, l_leaves):
        if jnp.shape(s) != jnp.shape(w):
            raise CheckpointError(f"checkpoint: {path}{jax.tree_util.keystr(p)} has shape {jnp.shape(s)}, "
                                  f"`like` wants {jnp.shape(w)}")


def _read_meta(path: str) -> tuple[dict, dict]:
    """tree.json and config.json of one ``ckpt_<step>`` folder, checked for presence and format version."""
    try:
        with open(os.path.join(path, "tree.json")) as f:
            meta = json.load(f)
        with open(os.path.join(path, "config.json")) as f:
            config = json.load(f)
    except FileNotFoundError as err:
        raise CheckpointError(f"checkpoint: {path} is incomplete: {err.filename} is missing") from err
    except json.JSONDecodeError as err:
        raise CheckpointError(f"checkpoint: {path} has a corrupt JSON file: {err}") from err
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint: {path} has format version {version!r}; this foarjax reads "
                              f"version {FORMAT_VERSION}")
    return meta, config


def saved_shapes(directory: str, name: str = "params", *, step: int | None = None) -> dict[str, tuple[int, ...]]:
    """{path: shape} of every array under ``name`` (params, state, opt_state, rng or extra) of a checkpoint,
    read from its tree.json alone (no array is loaded). Paths are the arrays files' keys without the
    leading ``name/``, e.g. ``point_encoder/conv1/w``."""
    meta, _ = _read_meta(_resolve(directory, step))
    if name not in meta["structure"]:
        raise CheckpointError(f"checkpoint: no {name!r} in {directory}; known: {sorted(meta['structure'])}")
    shapes = {}

    def walk(desc):
        if desc["kind"] == "array":
            shapes[desc["key"][len(name) + 1:]] = tuple(desc["shape"])
        elif desc["kind"] != "none":
            items = desc["items"]
            for child in (items.values() if isinstance(items, dict) else items):
                walk(child)

    walk(meta["structure"][name])
    return shapes


def load_checkpoint(directory: str, *, like: dict | None = None, step: int | None = None) -> Checkpoint:
    """Load the newest (or the given ``step``) checkpoint of a run folder, or one ``ckpt_<step>`` folder.

    ``like``: optional dict with any of the keys params/state/opt_state/rng/extra whose pytrees (e.g. from
    ``jax.eval_shape`` of the init) the loaded ones must match in structure and shapes.
    """
    path = _resolve(directory, step)
    meta, config = _read_meta(path)
    # checkpoints written before sharding name one file by its checksum alone
    files = meta.get("arrays_files") or [{"file": "arrays.npz", "sha256": meta.get("arrays_sha256")}]
    arrays = {}
    for entry in files:
        npz_path = os.path.join(path, entry["file"])
        if not os.path.exists(npz_path):
            raise CheckpointError(f"checkpoint: {path} is incomplete: {entry['file']} is missing")
        if _sha256(npz_path) != entry["sha256"]:
            raise CheckpointError(f"checkpoint: {npz_path} is truncated or corrupt (checksum mismatch)")
        try:
            with np.load(npz_path, allow_pickle=False) as npz:
                arrays.update({k: npz[k] for k in npz.files})
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
            raise CheckpointError(f"checkpoint: {npz_path} is truncated or corrupt: {err}") from err
    missing = sorted(set(meta["dtypes"]) - set(arrays))
    if missing:
        raise CheckpointError(f"checkpoint: {path} lacks {len(missing)} array(s), e.g. {missing[:3]}")
    tree = {k: _decode(v, arrays, meta["dtypes"]) for k, v in meta["structure"].items()}
    for name, want in (like or {}).items():
        if name not in tree:
            raise CheckpointError(f"checkpoint: `like` has unknown key {name!r}; known: {sorted(tree)}")
        _check_like(tree[name], want, name)
    return Checkpoint(params=tree["params"], state=tree["state"], opt_state=tree["opt_state"],
                      step=int(meta["step"]), rng=tree["rng"], config=config, extra=tree["extra"], path=path)
