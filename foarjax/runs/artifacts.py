"""The layout of a training run folder and the loader of its trained policy.

    runs/LATEST                                  text: path of the most recently started run
    runs/<name>/config.json                      resolved configs, norm stats, task, dataset (see below)
    runs/<name>/checkpoints/ckpt_<step>/         ``foarjax.runs.checkpoint`` folders (last few kept)
    runs/<name>/metrics.jsonl                    one JSON object per logged step
    runs/<name>/loss.png                         loss curves, written at the end

``config.json`` (also stored inside every checkpoint, so a checkpoint folder is self-contained) is::

    {"format_version": 1,
     "run": RunConfig, "policy": PolicyConfig, "train": TrainConfig, "pipeline": PipelineConfig,
     "norm_stats": {...}, "task": {"name": "peel", "config": <the dataset's task config or null>},
     "dataset": {"path": ..., "checksum": ..., "num_episodes": ..., "num_steps": ...}}

A checkpoint holds ``params`` (raw weights), ``state`` (model state: BatchNorm statistics),
``opt_state`` and ``rng`` (the rest of the training state, for resuming) and ``extra`` =
``{"ema_params": <params pytree or None>}``.

    trained = load_trained_policy(latest_run(), expected_policy="foar")
    phi, actions = trained.policy.sample(trained.params, trained.model_state, trained.policy_cfg, obs, key)
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from typing import Any, NamedTuple

from foarjax.common.atomic_io import write_text_atomic

RUN_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
CHECKPOINTS_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
LOSS_PLOT_FILE = "loss.png"
LATEST_FILE = "LATEST"
DEFAULT_ROOT = "runs"
CONFIG_SECTIONS = ("run", "policy", "train", "pipeline", "norm_stats", "task", "dataset")


SHORT_RUN_STEPS = 2000
"""A policy trained for fewer steps than this is a smoke test of the pipeline, not one that does its task:
``train``, ``rollout`` and ``openloop`` say so at the end (``short_run_note``), and ``python -m foarjax.train``
keeps only the newest checkpoint of such a run."""
SHORT_RUN_DOCS = ("docs/guides/gpu_training.md", "docs/reference/state_observations.md")


def short_run_note(steps: int, result: str) -> str | None:
    """Two lines for the end of a command's output when its policy trained for fewer than ``SHORT_RUN_STEPS``
    steps, None otherwise: ``result`` (e.g. "a score near 0") is what such a run gives, and what a real run takes."""
    if steps >= SHORT_RUN_STEPS:
        return None
    gpu, state = SHORT_RUN_DOCS
    return (f"note: {steps} training steps are a smoke test of the pipeline, not a trained policy: {result} is what "
            "such a run gives.\n"
            f"A policy that does the task trains for thousands of steps: on a GPU ({gpu}), or on a CPU in the state "
            f"mode of the force study (--preset state, 6 000 steps; {state}).")


class RunPaths(NamedTuple):
    """Paths inside one run folder."""

    root: str
    config: str
    checkpoints: str
    metrics: str
    loss_plot: str


def run_paths(run_dir: str) -> RunPaths:
    run_dir = os.fspath(run_dir)
    return RunPaths(root=run_dir, config=os.path.join(run_dir, CONFIG_FILE),
                    checkpoints=os.path.join(run_dir, CHECKPOINTS_DIR),
                    metrics=os.path.join(run_dir, METRICS_FILE), loss_plot=os.path.join(run_dir, LOSS_PLOT_FILE))


def write_run_config(run_dir: str, config: dict) -> str:
    """Write ``<run_dir>/config.json`` atomically after checking its sections; returns the path."""
    check_run_config(config, where=run_dir)
    path = run_paths(run_dir).config
    write_text_atomic(path, json.dumps(config, indent=2, sort_keys=True) + "\n")
    return path


def check_run_config(config: Any, *, where: str = "run config") -> dict:
    """Raise ValueError unless ``config`` is a run config dict of this format version."""
    if not isinstance(config, dict):
        raise ValueError(f"{where}: the run config must be a JSON object, got {type(config).__name__}")
    version = config.get("format_version")
    if version != RUN_FORMAT_VERSION:
        raise ValueError(f"{where}: run config format version {version!r}; this foarjax reads "
                         f"{RUN_FORMAT_VERSION}")
    missing = [k for k in CONFIG_SECTIONS if k not in config]
    if missing:
        raise ValueError(f"{where}: run config lacks section(s) {missing}")
    return config


def read_run_config(run_dir: str) -> dict:
    """``<run_dir>/config.json`` as a dict, checked."""
    path = run_paths(run_dir).config
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir} is not a training run: {CONFIG_FILE} is missing")
    try:
        with open(path) as f:
            config = json.load(f)
    except ValueError as err:
        raise ValueError(f"{path} is corrupt (not valid JSON: {err})") from None
    return check_run_config(config, where=path)


def write_latest(run_dir: str) -> str:
    """Record ``run_dir`` (absolute) in ``<parent of run_dir>/LATEST``, atomically; returns that file."""
    run_dir = os.path.abspath(run_dir)
    path = os.path.join(os.path.dirname(run_dir), LATEST_FILE)
    write_text_atomic(path, run_dir + "\n")
    return path


def latest_run(root: str = DEFAULT_ROOT) -> str:
    """The run folder named in ``<root>/LATEST`` (a relative entry is taken relative to ``root``)."""
    path = os.path.join(root, LATEST_FILE)
    if not os.path.isfile(path):
        raise ValueError(f"no {LATEST_FILE} file in {root!r}: no training run has started there "
                         "(run `python -m foarjax.train` first, or pass the run folder)")
    with open(path) as f:
        entry = f.read().strip()
    if not entry:
        raise ValueError(f"{path} is empty")
    run_dir = entry if os.path.isabs(entry) else os.path.join(root, entry)
    if not os.path.isdir(run_dir):
        raise ValueError(f"{path} names {run_dir}, which does not exist (moved or deleted?)")
    return run_dir


class TrainedPolicy(NamedTuple):
    """What a rollout needs from a training run.

    policy: ``foarjax.policy.Policy``; policy_cfg: ``PolicyConfig``; params: EMA weights when the run
    kept an EMA, else the raw weights; model_state: BatchNorm statistics; norm_stats: the action/F-T
    normalization dict; pipeline_cfg: ``foarjax.data.pipeline.PipelineConfig`` (use it with
    ``build_observation``); task: task name; task_overrides: config fields of the dataset's task that
    differ from the task's defaults (e.g. ``camera``), ready for ``foarjax.sim.make(task, **overrides)``;
    step: training steps taken; checkpoint: path of the loaded checkpoint folder; config: the full run
    config dict; weights: which copy ``params`` is, "ema" or "params" (an export keeps its source's).
    """

    policy: Any
    policy_cfg: Any
    params: Any
    model_state: Any
    norm_stats: dict
    pipeline_cfg: Any
    task: str
    task_overrides: dict
    step: int
    checkpoint: str
    config: dict
    weights: str = "params"


def resolve_checkpoint_dir(path: str) -> str:
    """A run folder, its ``checkpoints/`` folder or one ``ckpt_<step>`` folder -> the checkpoint to load."""
    from foarjax.runs.checkpoint import list_checkpoints

    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"checkpoint path {path} does not exist")
    if os.path.isfile(os.path.join(path, "tree.json")):
        return path
    for folder in (os.path.join(path, CHECKPOINTS_DIR), path):
        found = list_checkpoints(folder)
        if found:
            return found[-1][1]
    if os.path.isfile(os.path.join(path, CONFIG_FILE)):
        raise ValueError(f"run {path} has no checkpoint yet (nothing in {os.path.join(path, CHECKPOINTS_DIR)})")
    raise ValueError(f"{path} is neither a training run, a checkpoints folder nor a ckpt_<step> folder")


def config_from_json(cls: type, data: dict):
    """A frozen-dataclass config from its ``to_dict`` form: nested dataclasses rebuilt, lists as tuples.

    ``foarjax.common.config.from_dict`` cannot be used here yet: it mis-coerces fixed-length tuple fields such
    as ``crop_min: tuple[float, float, float]`` (it pairs the types with the values the wrong way round).
    """
    if not isinstance(data, dict):
        raise ValueError(f"config for {cls.__name__}: expected a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config field(s) {unknown} for {cls.__name__}; known: {sorted(names)}")

    def rebuild(value, annotation):
        if dataclasses.is_dataclass(annotation) and isinstance(value, dict):
            return config_from_json(annotation, value)
        if isinstance(value, list):
            return tuple(rebuild(v, None) for v in value)
        return value

    return cls(**{k: rebuild(v, hints[k]) for k, v in data.items()})


def task_overrides(task: str, task_config: dict | None) -> dict:
    """Top-level fields of ``task_config`` (a ``to_dict`` of the task's config) that differ from the
    defaults of ``task``, as config values ready for ``foarjax.sim.make(task, **overrides)``."""
    from foarjax import sim
    from foarjax.common.config import to_dict

    default = sim.make(task).cfg
    if not task_config:
        return {}
    try:
        saved = config_from_json(type(default), task_config)
    except (ValueError, TypeError) as err:
        raise ValueError(f"the run's task config does not fit task {task!r} of this foarjax: {err}") from None
    default_dict = to_dict(default)
    return {name: getattr(saved, name) for name, value in task_config.items() if default_dict.get(name) != value}


def run_folder_of(ckpt: str) -> str:
    """The run folder of a run, checkpoints/ or ckpt_<step> path (where evaluation outputs go by default)."""
    path = os.path.abspath(ckpt)
    for _ in range(3):
        if os.path.isfile(os.path.join(path, CONFIG_FILE)) and os.path.basename(path) != CHECKPOINTS_DIR \
                and not os.path.basename(path).startswith("ckpt_"):
            return path
        path = os.path.dirname(path)
    return os.path.abspath(ckpt)


def _leaf_shapes(tree) -> dict[str, tuple[int, ...]]:
    """{path: shape} of a pytree's arrays, the paths spelled as a checkpoint's array keys (``a/b/0/w``)."""
    import jax

    def name(entry):
        return str(next(getattr(entry, a) for a in ("key", "idx", "name") if hasattr(entry, a)))

    return {"/".join(name(e) for e in path): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _as_policy(policy_cfg, name: str):
    """``policy_cfg``'s sizes under policy ``name``: the fields in which the two policies' defaults differ
    (the name and what it implies) take ``name``'s."""
    import dataclasses

    own, other = type(policy_cfg)(name=policy_cfg.name), type(policy_cfg)(name=name)
    return dataclasses.replace(policy_cfg, **{f.name: getattr(other, f.name) for f in dataclasses.fields(own)
                                              if getattr(own, f.name) != getattr(other, f.name)})


def _init_shapes(make_cfg) -> dict[str, tuple[int, ...]] | None:
    """The parameter shapes that the config ``make_cfg()`` initializes (abstractly), or None if that
    config does not build."""
    import jax

    from foarjax import policy as policy_lib

    try:
        cfg = make_cfg()
        params, _ = jax.eval_shape(lambda key: policy_lib.get(cfg.name).init(key, cfg), jax.random.PRNGKey(0))
    except (ValueError, TypeError, KeyError):
        return None
    return _leaf_shapes(params)


def weights_owner(saved: dict[str, tuple[int, ...]], policy_cfg) -> str | None:
    """Which policy the saved parameter shapes belong to: ``'foar'`` when another policy at ``policy_cfg``'s
    sizes has exactly these arrays, ``'foar' of preset 'small'`` when a preset of the config's own policy
    has them, None when neither does."""
    import dataclasses

    from foarjax import policy as policy_lib

    for name in policy_lib.POLICY_NAMES:
        if name != policy_cfg.name and _init_shapes(lambda: _as_policy(policy_cfg, name)) == saved:
            return repr(name)
    for preset in policy_lib.PRESETS:
        if _init_shapes(lambda: dataclasses.replace(policy_lib.policy_preset(preset, policy_cfg.name),
                                                    state_dim=policy_cfg.state_dim)) == saved:
            return f"{policy_cfg.name!r} of preset {preset!r}"
    return None


def check_weights_match_config(ckpt_dir: str, policy_cfg, params_like) -> None:
    """Raise ValueError in one line when the checkpoint's weights are not those of the policy its
    config.json describes (e.g. FoAR's arrays under a RISE config): "config says X, weights are Y"."""
    from foarjax.runs.checkpoint import saved_shapes

    saved, wanted = saved_shapes(ckpt_dir, "params"), _leaf_shapes(params_like)
    if saved == wanted:
        return
    owner = weights_owner(saved, policy_cfg)
    if owner is None:
        differ = sorted(set(saved) ^ set(wanted)) or sorted(k for k in saved if saved[k] != wanted[k])
        owner = f"of a network it does not describe (first differences: {differ[:3]})"
    raise ValueError(f"checkpoint {ckpt_dir}: config says {policy_cfg.name!r}, weights are {owner}; its "
                     f"{CONFIG_FILE} and arrays come from different runs: load the run folder the weights were "
                     f"trained in (its {CONFIG_FILE} matches them)")


def load_trained_policy(path: str, *, expected_policy: str | None = None) -> TrainedPolicy:
    """Load the newest checkpoint of a run folder (or a given ``ckpt_<step>`` folder) for inference.

    Raises ValueError on a missing or corrupt checkpoint, a run of another policy than
    ``expected_policy``, and unknown task or policy names; parameter shapes are checked against the
    policy's own init for the saved config.
    """
    import jax
    import jax.numpy as jnp

    from foarjax import policy as policy_lib
    from foarjax import sim
    from foarjax.runs.checkpoint import CheckpointError, load_checkpoint
    from foarjax.data.normalize import check_norm_stats
    from foarjax.data.pipeline import PipelineConfig

    ckpt_dir = resolve_checkpoint_dir(path)
    try:
        with open(os.path.join(ckpt_dir, CONFIG_FILE)) as f:
            config = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"checkpoint {ckpt_dir} is incomplete: {CONFIG_FILE} is missing") from None
    except ValueError as err:
        raise ValueError(f"checkpoint {ckpt_dir} has a corrupt {CONFIG_FILE}: {err}") from None
    check_run_config(config, where=ckpt_dir)

    policy_name = config["policy"].get("name")
    if expected_policy is not None:
        policy_lib.get(expected_policy)  # an unknown expected name is its own error
        if policy_name != expected_policy:
            raise ValueError(f"checkpoint {ckpt_dir} is from policy {policy_name!r}, expected {expected_policy!r}")
    policy = policy_lib.get(policy_name)
    task = config["task"].get("name")
    if task not in sim.task_names():  # the built-in tasks and those added with sim.register_task
        raise ValueError(f"checkpoint {ckpt_dir} is for unknown task {task!r}; known: {list(sim.task_names())}"
                         " (a task of your own: sim.register_task it before loading)")
    policy_cfg = config_from_json(policy_lib.PolicyConfig, config["policy"])
    pipeline_cfg = config_from_json(PipelineConfig, config["pipeline"])
    norm_stats = check_norm_stats(config["norm_stats"])

    params_like, state_like = jax.eval_shape(lambda key: policy.init(key, policy_cfg), jax.random.PRNGKey(0))
    export = config.get("export") or {}
    stored = export.get("weights_dtype", "float32")  # an export may store its weights as float16
    if stored not in ("float32", "float16"):
        raise ValueError(f"checkpoint {ckpt_dir}: unknown export weights_dtype {stored!r}; known: float32, float16")
    stored_like = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(a.shape, stored) if jnp.issubdtype(a.dtype, jnp.floating) else a, params_like)
    try:
        check_weights_match_config(ckpt_dir, policy_cfg, params_like)
        ckpt = load_checkpoint(ckpt_dir, like={"params": stored_like, "state": state_like})
    except CheckpointError as err:
        raise ValueError(f"cannot load the trained policy from {ckpt_dir}: {err}") from None
    extra = ckpt.extra if isinstance(ckpt.extra, dict) else {}
    weights = "params" if extra.get("ema_params") is None else "ema"
    params = ckpt.params if weights == "params" else extra["ema_params"]
    if stored != "float32":  # computed in float32 as trained, on the rounded weights
        params = jax.tree_util.tree_map(lambda a, like: a.astype(like.dtype), params, params_like)
    weights = export.get("weights", weights)  # an export names its source's copy
    return TrainedPolicy(policy=policy, policy_cfg=policy_cfg, params=params, model_state=ckpt.state,
                         norm_stats=norm_stats, pipeline_cfg=pipeline_cfg, task=task,
                         task_overrides=task_overrides(task, config["task"].get("config")), step=ckpt.step,
                         checkpoint=ckpt.path, config=config, weights=weights)
