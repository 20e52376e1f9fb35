"""The training run: configs, dataset preparation, the jitted data-parallel loop, checkpoints, metrics.

    cfgs = resolve_configs(RunConfig(task="peel"), overrides=["train.lr=1e-4"])
    summary = train(cfgs)            # -> runs/<name>/{config.json, checkpoints/, metrics.jsonl, loss.png}

Per step there are two dispatches and no host round trip (``foarjax.training.inputs``): the device-side batch
sampler (jitted with a batch-sharded output over the data mesh, its key ``fold_in(data_key, state.step)``) and
the sharded train step. The RNG lives in the ``TrainState``, so a run resumed from a checkpoint continues bit for bit.
Metrics are fetched only every ``log_every`` steps.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import time
import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.atomic_io import write_text_atomic
from foarjax.training import parallel
from foarjax.runs import artifacts
from foarjax.runs.checkpoint import list_checkpoints, load_checkpoint, save_checkpoint
from foarjax.common.interrupts import Interrupted, StopRequests
from foarjax.common.config import apply_overrides, to_dict
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import PolicyConfig, policy_preset
from foarjax.training.report import (check_empty_clouds, check_sparse_capacity, plot_losses, read_metrics,  # noqa: F401
                                  schedule_forecast_note, summary_table)
from foarjax.training.fit import fit_schedule, loop_rate, refit_schedule, refit_step
from foarjax.training.inputs import make_loop_functions, schedule_on_mesh
from foarjax.training.step import TrainConfig, TrainState, init_train_state, init_train_state_on_host

DATA_ROOT = "data"
DEFAULT_NUM_DEMOS = 8  # episodes generated when the default dataset folder is empty


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What to train on and how the loop runs (the optimizer and batch size are in ``TrainConfig``).

    task / policy / preset: names (``foarjax.sim.TASK_NAMES``, ``foarjax.policy.names()``, paper / small /
    tiny). steps: train steps. ckpt_every / log_every: steps between checkpoints / metric lines (a
    checkpoint and a line are also written at the last step); ckpt_min_s: a checkpoint due by steps is
    skipped if the last one is more recent than this (s; a GPU runs 50 steps in about a second, and each
    checkpoint costs 0.1-1 s); keep_last: checkpoints kept. data_dir:
    dataset folder (default ``data/<task>``); if it holds no dataset, ``num_demos`` episodes (None: 8) are
    generated there first, into another folder than the default only when ``num_demos`` is given, at ``demo_camera`` (W, H) resolution (None: the task's) and capped at ``demo_max_steps``
    control steps (None: the task's). out_dir: the run folder (default ``runs/<task>-<policy>-<time>``).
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

    if run_cfg.task not in sim.TASK_NAMES:
        raise ValueError(f"unknown task {run_cfg.task!r}; known: {list(sim.TASK_NAMES)}")
    policy_cfg = policy_preset(run_cfg.preset, run_cfg.policy)
    if run_cfg.obs is not None:
        policy_cfg = dataclasses.replace(policy_cfg, obs=run_cfg.obs)
    train_cfg = TrainConfig(total_steps=run_cfg.steps, warmup_steps=min(2000, max(1, run_cfg.steps // 10)),
                            seed=run_cfg.seed, **_preset_batch(run_cfg.preset))
    cfgs = RunConfigs(run=run_cfg, policy=policy_cfg, train=train_cfg, pipeline=default_pipeline(policy_cfg))
    cfgs = apply_overrides(cfgs, list(overrides))
    if cfgs.policy.name != cfgs.run.policy:
        raise ValueError(f"policy.name={cfgs.policy.name!r} contradicts run.policy={cfgs.run.policy!r}; set "
                         "--policy instead")
    if cfgs.policy.obs == "state" and cfgs.policy.state_dim == 0:
        state_dim = sim.make(run_cfg.task).state_dim
        cfgs = dataclasses.replace(cfgs, policy=dataclasses.replace(cfgs.policy, state_dim=state_dim))
    check_pipeline_matches(cfgs.pipeline, cfgs.policy)
    return cfgs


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


def default_run_dir(run_cfg: RunConfig, root: str = artifacts.DEFAULT_ROOT) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join(root, f"{run_cfg.task}-{run_cfg.policy}-{run_cfg.preset}-{stamp}")


def prepare_dataset(run_cfg: RunConfig, *, progress: bool = True, log=print, render: bool = True) -> str:
    """The validated dataset folder for ``run_cfg``, generating ``num_demos`` episodes first if absent
    (without RGB-D when ``render`` is False: enough for state observations, and much faster)."""
    from foarjax.collect import DemoRequest, generate_demos
    from foarjax.data import validate_dataset
    from foarjax.data.writer import META_FILE

    path = run_cfg.data_dir or os.path.join(DATA_ROOT, run_cfg.task)
    if not os.path.exists(os.path.join(path, META_FILE)):
        if os.path.exists(path) and not (os.path.isdir(path) and not os.listdir(path)):
            raise ValueError(f"{path} exists but holds no dataset ({META_FILE} missing); pass another --data or "
                             "remove it")
        if run_cfg.data_dir is not None and run_cfg.num_demos is None:  # a mistyped --data must not start minutes of work
            raise ValueError(f"no dataset at {path}; make one with python -m foarjax.demos --task {run_cfg.task} "
                             f"--out {path}, or pass --num-demos N to generate N episodes there first")
        if os.path.isdir(path):  # an empty folder: the new dataset is moved into its place
            os.rmdir(path)
        num_demos = run_cfg.num_demos or DEFAULT_NUM_DEMOS
        log(f"no dataset at {path}: generating {num_demos} {run_cfg.task} demonstrations first")
        summary = generate_demos(DemoRequest(
            task=run_cfg.task, num=num_demos, out=path, seed=run_cfg.seed, render=render,
            camera=None if run_cfg.demo_camera is None else tuple(run_cfg.demo_camera),
            max_steps=run_cfg.demo_max_steps, progress=progress))
        log(f"generated {summary['episodes']} episodes ({summary['steps']} steps, expert ASR "
            f"{summary['expert_asr']:.2f}) in {summary['compile_s'] + summary['run_s']:.0f} s")
    validate_dataset(path, expected_task=run_cfg.task)
    return path


def dataset_checksum(meta: dict) -> str:
    """SHA-256 over the dataset's per-file checksums (identifies the exact data a run saw)."""
    return hashlib.sha256(json.dumps(meta["checksums"], sort_keys=True).encode()).hexdigest()


def norm_stats_for(dataset, pipeline: PipelineConfig) -> dict:
    """Action bounds from the demonstrations, widened by the augmentation's reach (see data/normalize)."""
    from foarjax.data.normalize import compute_norm_stats

    from foarjax.data.normalize import compute_state_stats

    action = np.asarray(dataset["action"])
    aug = pipeline.augment
    stats = compute_norm_stats(action[:, :3], width=action[:, 9],
                               translation=aug.translation if aug.spatial else 0.0,
                               rotation_deg=aug.rotation_deg if aug.spatial else 0.0)
    if pipeline.obs == "state":
        stats.update(compute_state_stats(np.asarray(dataset["state"])))
    return stats


def check_dataset_matches(dataset, dataset_path: str, policy_cfg: PolicyConfig) -> None:
    """Raise ValueError if a state-observation policy's dataset has no state, or one of another size."""
    if policy_cfg.obs != "state":
        return
    if "state" not in dataset.fields:
        raise ValueError(f"{dataset_path} has no 'state' field (it was generated before state observations were "
                         f"recorded); regenerate it: python -m foarjax.demos --task {dataset.task} --out DIR --no-render")
    size = dataset.meta["features"]["state"]["shape"][0]
    if size != policy_cfg.state_dim:
        raise ValueError(f"{dataset_path}: its state observations have {size} entries, the policy expects "
                         f"{policy_cfg.state_dim} (the task's state changed since the dataset was made); regenerate it")


def run_config_dict(cfgs: RunConfigs, *, norm_stats: dict, dataset, dataset_path: str) -> dict:
    """The JSON of ``config.json`` (layout in ``foarjax.runs.artifacts``)."""
    generator = dataset.meta.get("generator_config") or {}
    return {
        "format_version": artifacts.RUN_FORMAT_VERSION,
        "run": to_dict(cfgs.run), "policy": to_dict(cfgs.policy), "train": to_dict(cfgs.train),
        "pipeline": to_dict(cfgs.pipeline), "norm_stats": norm_stats,
        "task": {"name": cfgs.run.task, "config": generator.get("task_config")},
        "dataset": {"path": os.path.abspath(dataset_path), "checksum": dataset_checksum(dataset.meta),
                    "num_episodes": dataset.num_episodes, "num_steps": dataset.num_steps},
    }


def _checkpoint_trees(state: TrainState) -> dict:
    return dict(params=state.params, state=state.model_state, opt_state=state.opt_state, rng=state.rng,
                extra={"ema_params": state.ema_params})


def save_train_state(run_dir: str, state: TrainState, config: dict, keep: int) -> str:
    trees = jax.device_get(_checkpoint_trees(state))
    return save_checkpoint(artifacts.run_paths(run_dir).checkpoints, step=int(state.step), config=config,
                           keep=keep, **trees)


def restore_train_state(run_dir: str, like: TrainState) -> TrainState:
    """The newest checkpoint of ``run_dir`` as a TrainState shaped like ``like``."""
    ckpt = load_checkpoint(artifacts.run_paths(run_dir).checkpoints, like=_checkpoint_trees(like))
    return TrainState(params=ckpt.params, model_state=ckpt.state, opt_state=ckpt.opt_state,
                      ema_params=ckpt.extra["ema_params"], step=jnp.asarray(ckpt.step, like.step.dtype),
                      rng=ckpt.rng)


def _apply_schedule(cfgs: RunConfigs, mesh, run_dir: str, norm_stats, dataset, dataset_path: str, bar):
    """After a (re)fit: the run config, the schedule argument on the mesh and config.json (rewritten)."""
    schedule = schedule_on_mesh(cfgs.train, mesh)
    config = run_config_dict(cfgs, norm_stats=norm_stats, dataset=dataset, dataset_path=dataset_path)
    artifacts.write_run_config(run_dir, config)
    bar.total = cfgs.run.steps
    return cfgs.run, schedule, config


def _truncate_metrics(path: str, last_step: int) -> None:
    """Drop metric lines logged after the checkpoint a run resumes from (they will be logged again)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line for line in f if line.strip() and json.loads(line)["step"] <= last_step]
    write_text_atomic(path, "".join(lines))


def train(cfgs: RunConfigs, *, resume: bool = False, progress: bool = True, log=print) -> dict:
    """Run (or resume) training; returns a summary (run dir, steps, final metrics, timings)."""
    from tqdm import tqdm

    from foarjax import policy as policy_lib
    from foarjax.data import open_dataset

    start_time = time.perf_counter()
    run_cfg = cfgs.run
    policy = policy_lib.get(run_cfg.policy)
    run_dir = run_cfg.out_dir or default_run_dir(run_cfg)
    paths = artifacts.run_paths(run_dir)
    if resume:
        saved = artifacts.read_run_config(run_dir)
        classes = {"policy": PolicyConfig, "pipeline": PipelineConfig, "train": TrainConfig}
        for section, cls in classes.items():
            # read back through today's dataclass, so that fields added since the run started take their
            # defaults instead of refusing the resume
            if to_dict(artifacts.config_from_json(cls, saved[section])) != to_dict(getattr(cfgs, section)):
                raise ValueError(f"--resume: the {section} config differs from the one saved in {paths.config}; "
                                 "resume without changing it (or start a new run)")
    elif os.path.exists(paths.config):
        raise ValueError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    if resume and cfgs.run.fit_steps:
        raise ValueError("--steps auto fits the schedule when a run starts; --resume continues a run to the "
                         f"steps saved in {paths.config}: leave --steps out (or pass a number)")

    mesh = parallel.make_data_mesh()
    parallel.check_batch_divisible(cfgs.train.batch_size, mesh)
    phases, phase_start = {}, time.perf_counter()

    def phase(name):  # seconds since the previous phase ended, for the summary's setup breakdown
        nonlocal phase_start
        now = time.perf_counter()
        phases[name], phase_start = now - phase_start, now

    dataset_path = prepare_dataset(run_cfg, progress=progress, log=log, render=cfgs.policy.obs != "state")
    phase("dataset_s")
    dataset = open_dataset(dataset_path, expected_task=run_cfg.task)
    check_dataset_matches(dataset, dataset_path, cfgs.policy)
    norm_stats = norm_stats_for(dataset, cfgs.pipeline)
    config = run_config_dict(cfgs, norm_stats=norm_stats, dataset=dataset, dataset_path=dataset_path)
    if resume and saved["dataset"]["checksum"] != config["dataset"]["checksum"]:
        raise ValueError(f"--resume: the dataset at {dataset_path} differs from the one the run started with")
    artifacts.write_run_config(run_dir, config)  # on resume only the run section (e.g. steps) can change
    artifacts.write_latest(run_dir)

    phase("open_s")
    sample_batch, sampler_data, train_step, schedule = make_loop_functions(cfgs, policy, dataset, norm_stats, mesh,
                                                                           phase=phase)

    if resume and list_checkpoints(paths.checkpoints):
        # Only the shapes of a fresh state are needed to check the checkpoint: nothing is initialized.
        like = jax.eval_shape(lambda: init_train_state(policy, cfgs.policy, cfgs.train))
        state = restore_train_state(run_dir, like)
        log(f"resuming {run_dir} from step {int(state.step)}")
    else:
        state = init_train_state_on_host(policy, cfgs.policy, cfgs.train)
    _truncate_metrics(paths.metrics, int(state.step))
    state = parallel.put_replicated(state, mesh)
    first_step = int(state.step)
    phase("init_s")
    setup_s = time.perf_counter() - start_time

    metrics_file = open(paths.metrics, "a")
    loop_start = time.perf_counter()
    last_log_time, last_log_step, final, stopped_at = loop_start, first_step, {}, None
    last_ckpt_time = loop_start
    forecast_done = run_cfg.fit_steps
    batch_warnings: list[str] = []
    fit, refit, refit_at, fit_cap = None, None, None, run_cfg.steps
    interrupted, ckpt_path = None, None
    try:
        with StopRequests() as stop, tqdm(total=run_cfg.steps, initial=first_step, unit="step", disable=not progress,
                  desc=f"train {run_cfg.policy} on {run_cfg.task}") as bar:
            step = first_step
            while step < run_cfg.steps:
                step += 1
                batch = sample_batch(sampler_data, state.step)
                state, metrics = train_step(state, batch, schedule)
                if step == first_step + 1:  # one wait, so the summary can tell compilation from training
                    jax.block_until_ready(state.step)
                    phase("first_step_s")
                    batch_warnings = (check_empty_clouds(cfgs.policy, batch, log)
                                      + check_sparse_capacity(cfgs.policy, batch, log))
                    if run_cfg.fit_steps and step < run_cfg.steps:
                        cfgs, fit = fit_schedule(cfgs, step, train_step, state, sample_batch, sampler_data,
                                                 schedule, deadline=loop_start + run_cfg.time_limit_s)
                        run_cfg, schedule, config = _apply_schedule(cfgs, mesh, run_dir, norm_stats, dataset,
                                                                    dataset_path, bar)
                        refit_at = refit_step(first_step, cfgs.train.warmup_steps, run_cfg.ckpt_every,
                                              run_cfg.steps)
                        log(f"fitted the schedule to the time limit: {fit['steps_per_s']:.1f} steps/s over "
                            f"{fit['timed_steps']} trial steps -> {run_cfg.steps} steps (warm-up "
                            f"{cfgs.train.warmup_steps}); --steps {run_cfg.steps} repeats this run")
                    steady_start = time.perf_counter()
                elif step == refit_at:
                    cfgs, refit = refit_schedule(cfgs, step, first_step, steady_start,
                                                 deadline=loop_start + run_cfg.time_limit_s, cap=fit_cap)
                    run_cfg, schedule, config = _apply_schedule(cfgs, mesh, run_dir, norm_stats, dataset,
                                                                dataset_path, bar)
                    log(f"refitted the schedule at step {step} from the loop's own rate: "
                        f"{refit['steps_per_s']:.1f} steps/s -> {run_cfg.steps} steps; --steps {run_cfg.steps} "
                        f"--train.warmup_steps={cfgs.train.warmup_steps} repeats this run")
                bar.update(1)
                last = step == run_cfg.steps
                if stop.requested and not last:  # Ctrl-C / SIGTERM: this step is done; checkpoint it and stop
                    last, interrupted = True, stop.signum
                if step % run_cfg.log_every == 0 or last:
                    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    now = time.perf_counter()
                    if not last and run_cfg.time_limit_s is not None and now - loop_start > run_cfg.time_limit_s:
                        last, stopped_at = True, step
                    rate = (step - last_log_step) * cfgs.train.batch_size / max(now - last_log_time, 1e-9)
                    if run_cfg.time_limit_s is not None and not forecast_done and step > first_step + 1:
                        forecast_done = True
                        note = schedule_forecast_note(step, loop_rate(step, first_step, steady_start, now),
                                                      run_cfg.time_limit_s - (now - loop_start),
                                                      cfgs.train.total_steps)
                        if note:
                            log(note)
                    final = {"step": step, **values, "samples_per_s": rate, "wall_s": now - start_time}
                    metrics_file.write(json.dumps(final) + "\n")
                    metrics_file.flush()
                    last_log_time, last_log_step = now, step
                    bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{rate:.1f}")
                if last or (step % run_cfg.ckpt_every == 0
                            and time.perf_counter() - last_ckpt_time >= run_cfg.ckpt_min_s):
                    ckpt_path = save_train_state(run_dir, state, config, run_cfg.keep_last)
                    last_ckpt_time = time.perf_counter()
                if interrupted is not None:
                    break
                if stopped_at is not None:
                    log(f"time limit of {run_cfg.time_limit_s:.0f} s reached: stopped at step {step} of "
                        f"{run_cfg.steps} (continue with --resume)")
                    if step < 0.9 * cfgs.train.total_steps:
                        log(f"note: the learning-rate schedule (warm-up + cosine over {cfgs.train.total_steps} "
                            f"steps) is {100 * step / cfgs.train.total_steps:.0f} % done and the rate is still "
                            f"{final['lr'] / cfgs.train.lr:.0%} of its peak; for a run that must fit a time "
                            f"limit, pass --steps near what the time allows (here about {step})")
                    break
    finally:
        metrics_file.close()
    loop_end = time.perf_counter()
    plot_losses(paths.metrics, paths.loss_plot)
    if interrupted is not None:
        import signal

        raise Interrupted(interrupted, f"interrupted by {signal.Signals(interrupted).name} at step {step} of "
                                       f"{run_cfg.steps}: checkpoint {ckpt_path} written; continue with "
                                       f"python -m foarjax.train --out {run_dir} --resume")
    last_step = stopped_at if stopped_at is not None else run_cfg.steps
    steady = None
    if last_step > first_step + 1:
        steady = loop_rate(last_step, first_step, steady_start, loop_end) * cfgs.train.batch_size
    return {"run_dir": run_dir, "steps": last_step, "planned_steps": run_cfg.steps, "first_step": first_step,
            "schedule_done": last_step / cfgs.train.total_steps, "fit": fit, "refit": refit,
            "final": final, "phases_s": phases, "steady_samples_per_s": steady,
            "batch_warnings": batch_warnings,
            "setup_s": setup_s, "total_s": time.perf_counter() - start_time, "devices": mesh.devices.size,
            "device": str(jax.devices()[0].device_kind), "dataset": dataset_path}
