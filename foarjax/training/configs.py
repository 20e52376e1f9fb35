"""What a run is: its configs (run, policy, train, pipeline), resolved from presets and overrides or read back
from a run folder to resume it.

    cfgs = resolve_configs(RunConfig(task="peel"), overrides=["train.lr=1e-4"])
    cfgs = resume_configs("runs/peel-foar-small-...", {"steps": 2000})
"""

from __future__ import annotations

import dataclasses
import os

from foarjax.common.config import apply_overrides
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import PolicyConfig, policy_preset
from foarjax.runs import artifacts
from foarjax.training.step import TrainConfig

# Fills ``policy.point_encoder.kernel_map_search`` of a new run when the config leaves it None; the choice is
# then written to the run's config.json like any field (the sparse encoder itself reads only its config).
KERNEL_MAP_SEARCH_ENV = "FOARJAX_KERNEL_MAP_SEARCH"


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What to train on and how the loop runs (the optimizer and batch size are in ``TrainConfig``).

    task / policy / preset: names (``foarjax.sim.task_names()``: the built-in tasks and any added with
    ``foarjax.sim.register_task``; ``foarjax.policy.names()``; paper / small / tiny / compact / state).
    steps: train steps. ckpt_every / log_every: steps between checkpoints / metric lines (a
    checkpoint and a line are also written at the last step); ckpt_min_s: a checkpoint due by steps is
    skipped if the last one is more recent than this (s; a GPU runs 50 steps in about a second, and each
    checkpoint costs 0.1-1 s); keep_last: checkpoints kept. data_dir:
    dataset folder (default ``data/<task>``); if it holds no dataset, ``num_demos`` episodes (None: 8) are
    generated there first, into another folder than the default only when ``num_demos`` is given, at
    ``demo_camera`` (W, H) resolution (None: the task's) and capped at ``demo_max_steps`` control steps
    (None: the task's). out_dir: the run folder (default ``runs/<task>-<policy>-<time>``).
    time_limit_s: wall-clock budget of the training loop (setup excluded); when a metric line finds it
    spent, the run checkpoints and stops early (``--resume`` continues it to ``steps``). fit_steps: with
    a time limit, measure the step rate after the first step and shorten the schedule to the steps that
    fit (at most ``steps``; ``foarjax.training.fit``, the CLI's ``--steps auto``). obs: the observation mode
    ("pointcloud" or "state"; None: the preset's), for the policy and the pipeline alike; a state run
    generates its demonstrations without rendering.

    The defaults are the CPU-sized run of ``python -m foarjax.train --task peel``: 8 generated demos and
    150 steps of the small preset at batch 8 (about 1.5-2 s per step on a 2-core CPU).
    """

    task: str = "peel"
    policy: str = "foar"
    preset: str = "small"
    steps: int = 150
    ckpt_every: int = 50
    ckpt_min_s: float = 60.0
    keep_last: int = 3
    log_every: int = 10
    seed: int = 0
    data_dir: str | None = None
    num_demos: int | None = None
    demo_camera: tuple[int, int] | None = None
    demo_max_steps: int | None = None
    out_dir: str | None = None
    time_limit_s: float | None = None
    fit_steps: bool = False
    obs: str | None = None

    def __post_init__(self):
        for name in ("steps", "ckpt_every", "keep_last", "log_every", "num_demos"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"run.{name} must be >= 1, got {getattr(self, name)}")
        if not self.ckpt_min_s >= 0:
            raise ValueError(f"run.ckpt_min_s must be >= 0 seconds, got {self.ckpt_min_s}")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise ValueError(f"run.time_limit_s must be > 0 seconds, got {self.time_limit_s}")
        if self.fit_steps and self.time_limit_s is None:
            raise ValueError("run.fit_steps (--steps auto) fits the schedule to a time limit: pass --time-limit")


@dataclasses.dataclass(frozen=True)
class RunConfigs:
    """All configs of a run; ``--section.field=value`` overrides address these sections."""

    run: RunConfig
    policy: PolicyConfig
    train: TrainConfig
    pipeline: PipelineConfig


def default_pipeline(policy_cfg: PolicyConfig) -> PipelineConfig:
    """The batch pipeline whose sizes and contact thresholds match the policy."""
    return PipelineConfig(image_size=policy_cfg.image_size, ft_history=policy_cfg.ft_history,
                          horizon=policy_cfg.action_horizon, obs=policy_cfg.obs,
                          contact_force_threshold=policy_cfg.contact_force_threshold,
                          contact_torque_threshold=policy_cfg.contact_torque_threshold)


def resolve_configs(run_cfg: RunConfig, overrides: list[str] | tuple[str, ...] = ()) -> RunConfigs:
    """Presets for ``run_cfg`` (policy preset, train defaults sized to the run), then ``overrides``."""
    from foarjax import sim

    sim.check_task_name(run_cfg.task)  # the built-in tasks and those added with sim.register_task
    policy_cfg = policy_preset(run_cfg.preset, run_cfg.policy)
    if run_cfg.obs is not None:
        policy_cfg = dataclasses.replace(policy_cfg, obs=run_cfg.obs)
    train_cfg = TrainConfig(total_steps=run_cfg.steps, warmup_steps=min(2000, max(1, run_cfg.steps // 10)),
                            seed=run_cfg.seed, **_preset_batch(run_cfg.preset))
    cfgs = RunConfigs(run=run_cfg, policy=policy_cfg, train=train_cfg, pipeline=default_pipeline(policy_cfg))
    cfgs = _search_method_from_env(apply_overrides(cfgs, list(overrides)))
    if cfgs.policy.name != cfgs.run.policy:
        raise ValueError(f"policy.name={cfgs.policy.name!r} contradicts run.policy={cfgs.run.policy!r}; set "
                         "--policy instead")
    if cfgs.policy.obs == "state" and cfgs.policy.state_dim == 0:
        state_dim = dataset_task(run_cfg).state_dim
        cfgs = dataclasses.replace(cfgs, policy=dataclasses.replace(cfgs.policy, state_dim=state_dim))
    check_pipeline_matches(cfgs.pipeline, cfgs.policy)
    return cfgs


def dataset_task(run_cfg: RunConfig, meta: dict | None = None):
    """The task as the run's dataset was made: the config changes its generator recorded applied (e.g. wipe's
    ``progress_blocks``, which sizes the state). ``meta``: the dataset's meta.json if already open, else it is
    read from the run's data folder; the default task when there is no dataset yet (the trainer then generates
    one with the defaults) or its meta.json cannot be read (validation says why later)."""
    from foarjax import sim
    from foarjax.data.validate import DatasetError, load_meta
    from foarjax.training.dataset import DATA_ROOT  # here, not at the top: that module imports this one

    if meta is None:
        try:
            meta = load_meta(run_cfg.data_dir or os.path.join(DATA_ROOT, run_cfg.task))
        except (DatasetError, OSError):
            meta = {}
    task_config = (meta.get("generator_config") or {}).get("task_config")
    return sim.make(run_cfg.task, **artifacts.task_overrides(run_cfg.task, task_config))


def _search_method_from_env(cfgs: RunConfigs) -> RunConfigs:
    method = os.environ.get(KERNEL_MAP_SEARCH_ENV) or None
    encoder = cfgs.policy.point_encoder
    if method is None or encoder.kernel_map_search is not None:
        return cfgs
    try:
        encoder = dataclasses.replace(encoder, kernel_map_search=method)
    except ValueError as err:
        raise ValueError(f"${KERNEL_MAP_SEARCH_ENV}: {err}") from None
    return dataclasses.replace(cfgs, policy=dataclasses.replace(cfgs.policy, point_encoder=encoder))


def resume_configs(run_dir: str, run_changes: dict | None = None,
                   overrides: list[str] | tuple[str, ...] = ()) -> RunConfigs:
    """The configs saved in ``run_dir``, with ``run_changes`` (e.g. more ``steps``) and ``overrides`` applied."""
    saved = artifacts.read_run_config(run_dir)
    if "export" in saved:
        raise ValueError(f"--resume: {run_dir} is an exported policy (inference weights, no optimizer state); "
                         f"resume the run it came from: {artifacts.run_folder_of(saved['export']['source'])}")
    run_cfg = dataclasses.replace(artifacts.config_from_json(RunConfig, saved["run"]), out_dir=run_dir,
                                  **(run_changes or {}))
    for name in ("task", "policy", "preset"):
        if getattr(run_cfg, name) != saved["run"][name]:
            raise ValueError(f"--resume: run {run_dir} was started with {name} {saved['run'][name]!r}, "
                             f"not {getattr(run_cfg, name)!r}")
    cfgs = RunConfigs(run=run_cfg, policy=artifacts.config_from_json(PolicyConfig, saved["policy"]),
                      train=artifacts.config_from_json(TrainConfig, saved["train"]),
                      pipeline=artifacts.config_from_json(PipelineConfig, saved["pipeline"]))
    cfgs = apply_overrides(cfgs, list(overrides))
    check_pipeline_matches(cfgs.pipeline, cfgs.policy)
    return cfgs


def _preset_batch(preset: str) -> dict:
    # Paper: batch 240 on one GPU. The CPU presets trade batch for steps so the default run fits minutes.
    return {"batch_size": {"paper": 240, "small": 8, "tiny": 2, "compact": 64, "state": 64}.get(preset, 8)}


def check_pipeline_matches(pipeline: PipelineConfig, policy_cfg: PolicyConfig) -> None:
    """Raise ValueError if the batches the pipeline builds do not have the policy's sizes."""
    for field, want in (("image_size", policy_cfg.image_size), ("ft_history", policy_cfg.ft_history),
                        ("horizon", policy_cfg.action_horizon), ("obs", policy_cfg.obs)):
        if getattr(pipeline, field) != want:
            raise ValueError(f"pipeline.{field}={getattr(pipeline, field)!r} does not match the policy's {want!r}"
                             + ("; choose the observation mode with --obs" if field == "obs" else ""))
