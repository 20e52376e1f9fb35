"""The training run: prepare the data, compile the loop, build or restore the state, train, finish.

    cfgs = resolve_configs(RunConfig(task="peel"), overrides=["train.lr=1e-4"])
    summary = train(cfgs)            # -> runs/<name>/{config.json, checkpoints/, metrics.jsonl, loss.png}

Per step there are two dispatches and no host round trip (``foarjax.training.inputs``): the device-side batch
sampler (jitted with a batch-sharded output over the data mesh, its key ``fold_in(data_key, state.step)``) and
the sharded train step. The RNG lives in the ``TrainState``, so a run resumed from a checkpoint continues bit for bit.
Metrics are fetched only every ``log_every`` steps. The configs are in ``foarjax.training.configs``, the
dataset's preparation in ``foarjax.training.dataset`` (both re-exported here).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp

from foarjax.common.atomic_io import write_text_atomic
from foarjax.common.config import to_dict
from foarjax.common.interrupts import Interrupted, StopRequests
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import PolicyConfig
from foarjax.runs import artifacts
from foarjax.runs.checkpoint import list_checkpoints, load_checkpoint, save_checkpoint
from foarjax.training import parallel
from foarjax.training.configs import (RunConfig, RunConfigs, check_pipeline_matches, default_pipeline,  # noqa: F401
                                      resolve_configs, resume_configs)
from foarjax.training.dataset import (DATA_ROOT, DEFAULT_NUM_DEMOS, check_dataset_matches,  # noqa: F401
                                      dataset_checksum, norm_stats_for, prepare_dataset, run_config_dict)
from foarjax.training.fit import fit_schedule, loop_rate, refit_schedule, refit_step
from foarjax.training.inputs import make_loop_functions, schedule_on_mesh
from foarjax.training.report import (check_empty_clouds, check_sparse_capacity, plot_losses, read_metrics,  # noqa: F401
                                     schedule_forecast_note, sparse_overflow_summary, summary_table,
                                     tally_sparse_overflow)
from foarjax.training.step import (TrainConfig, TrainState, flat_layout, init_train_state, init_train_state_on_host,
                                  is_flat, tree_layout)


def default_run_dir(run_cfg: RunConfig, root: str = artifacts.DEFAULT_ROOT) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join(root, f"{run_cfg.task}-{run_cfg.policy}-{run_cfg.preset}-{stamp}")


def _checkpoint_trees(state: TrainState) -> dict:
    state = tree_layout(state)  # checkpoints hold trees, whatever the layout in memory
    return dict(params=state.params, state=state.model_state, opt_state=state.opt_state, rng=state.rng,
                extra={"ema_params": state.ema_params})


def save_train_state(run_dir: str, state: TrainState, config: dict, keep: int) -> str:
    trees = jax.device_get(_checkpoint_trees(state))
    return save_checkpoint(artifacts.run_paths(run_dir).checkpoints, step=int(state.step), config=config,
                           keep=keep, **trees)


def restore_train_state(run_dir: str, like: TrainState, policy_cfg=None) -> TrainState:
    """The newest checkpoint of ``run_dir`` as a TrainState shaped like ``like``. With ``policy_cfg``, weights
    of another network than the config's are one ValueError ("config says X, weights are Y"). The state
    comes in ``like``'s layout (flat or trees)."""
    checkpoints = artifacts.run_paths(run_dir).checkpoints
    tree_like = jax.eval_shape(tree_layout, like) if is_flat(like) else like
    if policy_cfg is not None:
        artifacts.check_weights_match_config(checkpoints, policy_cfg, tree_like.params)
    ckpt = load_checkpoint(checkpoints, like=_checkpoint_trees(tree_like))
    state = TrainState(params=ckpt.params, model_state=ckpt.state, opt_state=ckpt.opt_state,
                       ema_params=ckpt.extra["ema_params"], step=jnp.asarray(ckpt.step, like.step.dtype),
                       rng=ckpt.rng)
    return flat_layout(state) if is_flat(like) else state


def _truncate_metrics(path: str, last_step: int) -> None:
    """Drop metric lines logged after the checkpoint a run resumes from (they will be logged again)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line for line in f if line.strip() and json.loads(line)["step"] <= last_step]
    write_text_atomic(path, "".join(lines))


class RunData(NamedTuple):
    """What a run trains on: the dataset folder and its reader, the normalization statistics and the
    ``config.json`` content written for them."""

    path: str
    dataset: object
    norm_stats: dict
    config: dict


class LoopFunctions(NamedTuple):
    """The loop's compiled pieces (``make_loop_functions``)."""

    sample_batch: object
    sampler_data: object
    train_step: object


@dataclasses.dataclass
class LoopProgress:
    """The host-side bookkeeping of the loop (the device side is the ``TrainState``): the configs and
    schedule (a fit changes them), what was logged and checkpointed, and how the loop ended."""

    cfgs: RunConfigs
    schedule: jax.Array
    config: dict
    first_step: int
    start_time: float  # when ``train`` was called
    loop_start: float
    fit_cap: int  # the run's own step limit: a refit stays under it
    step: int = 0
    steady_start: float | None = None  # when the first step (its compilation) ended
    last_log_time: float = 0.0
    last_log_step: int = 0
    last_ckpt_time: float = 0.0
    forecast_done: bool = False
    final: dict = dataclasses.field(default_factory=dict)
    batch_warnings: list = dataclasses.field(default_factory=list)
    sparse_overflow: jax.Array | None = None  # device-side tally over all steps (report.tally_sparse_overflow)
    fit: dict | None = None
    refit: dict | None = None
    refit_at: int | None = None
    stopped_at: int | None = None  # the step the time limit stopped the run at
    interrupted: int | None = None  # the signal that stopped it
    ckpt_path: str | None = None
    loop_end: float | None = None


class Phases:
    """``phase(name)`` records ``seconds[name]``: the time since the previous phase ended (the summary's setup
    breakdown)."""

    def __init__(self):
        self.seconds, self._start = {}, time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name], self._start = now - self._start, now


def train(cfgs: RunConfigs, *, resume: bool = False, progress: bool = True, log=print) -> dict:
    """Run (or resume) training; returns a summary (run dir, steps, final metrics, timings).

    The steps: check the run folder, prepare the data (generate, validate, statistics, config.json),
    compile the loop's functions, build or restore the train state, run the loop, finish (plot, summary).
    """
    from foarjax import policy as policy_lib

    start_time = time.perf_counter()
    policy = policy_lib.get(cfgs.run.policy)
    run_dir = cfgs.run.out_dir or default_run_dir(cfgs.run)
    saved = check_run_folder(cfgs, run_dir, resume)
    mesh = parallel.make_data_mesh()
    parallel.check_batch_divisible(cfgs.train.batch_size, mesh)
    phase = Phases()
    data = prepare_run_data(cfgs, run_dir, saved, progress=progress, log=log, phase=phase)
    phase("open_s")
    sample_batch, sampler_data, train_step, schedule = make_loop_functions(cfgs, policy, data.dataset,
                                                                           data.norm_stats, mesh, phase=phase)
    state = initial_train_state(cfgs, policy, run_dir, resume, mesh, log)
    phase("init_s")
    setup_s = time.perf_counter() - start_time
    loop = LoopFunctions(sample_batch, sampler_data, train_step)
    run = LoopProgress(cfgs=cfgs, schedule=schedule, config=data.config, first_step=int(state.step),
                       start_time=start_time, loop_start=time.perf_counter(), fit_cap=cfgs.run.steps)
    run_steps(run, state, loop, run_dir, data, mesh, phase, progress=progress, log=log)
    return finish_run(run, run_dir, mesh, data.path, phase.seconds, setup_s=setup_s)


def check_run_folder(cfgs: RunConfigs, run_dir: str, resume: bool) -> dict | None:
    """The saved ``config.json`` of the run to resume (None for a new run), after checking that ``cfgs``
    may continue it, or that ``run_dir`` holds no run yet."""
    paths = artifacts.run_paths(run_dir)
    saved = None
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
    if resume and cfgs.run.steps > cfgs.train.total_steps:
        raise ValueError(f"--resume --steps {cfgs.run.steps}: this run's learning-rate schedule ends at step "
                         f"{cfgs.train.total_steps} (train.total_steps in {paths.config}), so every step past it "
                         f"would train at learning rate 0; resume to at most {cfgs.train.total_steps} steps, or "
                         f"start a new run with --steps {cfgs.run.steps}")
    return saved


def prepare_run_data(cfgs: RunConfigs, run_dir: str, saved: dict | None, *, progress: bool, log,
                     phase=lambda name: None) -> RunData:
    """The dataset (generated first if absent), checked against the policy and, on resume (``saved``), against
    the one the run started with; its statistics; ``config.json`` and ``runs/LATEST`` written."""
    from foarjax.data import open_dataset

    path = prepare_dataset(cfgs.run, progress=progress, log=log, render=cfgs.policy.obs != "state")
    phase("dataset_s")
    dataset = open_dataset(path, expected_task=cfgs.run.task)
    check_dataset_matches(dataset, path, cfgs.policy)
    norm_stats = norm_stats_for(dataset, cfgs.pipeline, cfgs.policy)
    config = run_config_dict(cfgs, norm_stats=norm_stats, dataset=dataset, dataset_path=path)
    if saved is not None and saved["dataset"]["checksum"] != config["dataset"]["checksum"]:
        raise ValueError(f"--resume: the dataset at {path} differs from the one the run started with")
    artifacts.write_run_config(run_dir, config)  # on resume only the run section (e.g. steps) can change
    artifacts.write_latest(run_dir)
    return RunData(path, dataset, norm_stats, config)


def initial_train_state(cfgs: RunConfigs, policy, run_dir: str, resume: bool, mesh, log) -> TrainState:
    """The newest checkpoint's state when resuming a run that has one, else a fresh one; replicated on
    ``mesh``. Metric lines logged after that checkpoint are dropped (the loop logs them again)."""
    paths = artifacts.run_paths(run_dir)
    if resume and list_checkpoints(paths.checkpoints):
        # Only the shapes of a fresh state are needed to check the checkpoint: nothing is initialized.
        like = jax.eval_shape(lambda: init_train_state(policy, cfgs.policy, cfgs.train))
        state = restore_train_state(run_dir, like, cfgs.policy)
        log(f"resuming {run_dir} from step {int(state.step)}")
    else:
        state = init_train_state_on_host(policy, cfgs.policy, cfgs.train)
    _truncate_metrics(paths.metrics, int(state.step))
    return parallel.put_replicated(state, mesh)


def run_steps(run: LoopProgress, state: TrainState, loop: LoopFunctions, run_dir: str, data: RunData, mesh,
              phase, *, progress: bool, log) -> None:
    """Train from ``run.first_step`` to the run's steps, or until the time limit or a signal stops it (then
    with a checkpoint of the last step done); ``run`` records how it went."""
    from tqdm import tqdm

    paths = artifacts.run_paths(run_dir)
    run.last_log_time = run.last_ckpt_time = run.loop_start
    run.last_log_step = run.step = run.first_step
    run.forecast_done = run.cfgs.run.fit_steps
    run_cfg = run.cfgs.run
    with open(paths.metrics, "a") as metrics_file, StopRequests() as stop, \
            tqdm(total=run_cfg.steps, initial=run.first_step, unit="step", disable=not progress,
                 desc=f"train {run_cfg.policy} on {run_cfg.task}") as bar:
        while run.step < run.cfgs.run.steps:
            run.step += 1
            step = run.step
            batch = loop.sample_batch(loop.sampler_data, state.step)
            state, metrics = loop.train_step(state, batch, run.schedule)
            run.sparse_overflow = tally_sparse_overflow(run.sparse_overflow, metrics)
            if step == run.first_step + 1:  # one wait, so the summary can tell compilation from training
                jax.block_until_ready(state.step)
                phase("first_step_s")
                run.batch_warnings = (check_empty_clouds(run.cfgs.policy, batch, log)
                                      + check_sparse_capacity(run.cfgs.policy, batch, log))
                if run.cfgs.run.fit_steps and step < run.cfgs.run.steps:
                    _fit_to_time_limit(run, state, loop, run_dir, data, mesh, bar, log)
                run.steady_start = time.perf_counter()
            elif step == run.refit_at:
                _refit_to_time_limit(run, run_dir, data, mesh, bar, log)
            bar.update(1)
            last = step == run.cfgs.run.steps
            if stop.requested and not last:  # Ctrl-C / SIGTERM: this step is done; checkpoint it and stop
                last, run.interrupted = True, stop.signum
            if step % run.cfgs.run.log_every == 0 or last:
                last = _log_metrics(run, metrics, last, metrics_file, bar, log)
            if last or (step % run.cfgs.run.ckpt_every == 0
                        and time.perf_counter() - run.last_ckpt_time >= run.cfgs.run.ckpt_min_s):
                run.ckpt_path = save_train_state(run_dir, state, run.config, run.cfgs.run.keep_last)
                run.last_ckpt_time = time.perf_counter()
            if run.interrupted is not None:
                break
            if run.stopped_at is not None:
                _log_time_limit_stop(run, log)
                break
    run.loop_end = time.perf_counter()


def _fit_to_time_limit(run: LoopProgress, state, loop: LoopFunctions, run_dir, data: RunData, mesh, bar, log):
    """After the first step: the schedule fitted to the time limit from a trial's rate (``training.fit``)."""
    run_cfg = run.cfgs.run
    run.cfgs, run.fit = fit_schedule(run.cfgs, run.step, loop.train_step, state, loop.sample_batch,
                                     loop.sampler_data, run.schedule, deadline=run.loop_start + run_cfg.time_limit_s)
    _apply_schedule(run, mesh, run_dir, data, bar)
    run.refit_at = refit_step(run.first_step, run.cfgs.train.warmup_steps, run.cfgs.run.ckpt_every,
                              run.cfgs.run.steps)
    log(f"fitted the schedule to the time limit: {run.fit['steps_per_s']:.1f} steps/s over "
        f"{run.fit['timed_steps']} trial steps -> {run.cfgs.run.steps} steps (warm-up "
        f"{run.cfgs.train.warmup_steps}); --steps {run.cfgs.run.steps} repeats this run")


def _refit_to_time_limit(run: LoopProgress, run_dir, data: RunData, mesh, bar, log):
    """At ``run.refit_at``: the schedule refitted from the loop's own rate (``training.fit``)."""
    run.cfgs, run.refit = refit_schedule(run.cfgs, run.step, run.first_step, run.steady_start,
                                         deadline=run.loop_start + run.cfgs.run.time_limit_s,
                                         cap=run.fit_cap)
    _apply_schedule(run, mesh, run_dir, data, bar)
    steps = run.cfgs.run.steps
    log(f"refitted the schedule at step {run.step} from the loop's own rate: "
        f"{run.refit['steps_per_s']:.1f} steps/s -> {steps} steps; --steps {steps} "
        f"--train.warmup_steps={run.cfgs.train.warmup_steps} repeats this run")


def _apply_schedule(run: LoopProgress, mesh, run_dir: str, data: RunData, bar) -> None:
    """After a (re)fit: the schedule argument on the mesh, config.json rewritten, the progress bar's total."""
    run.schedule = schedule_on_mesh(run.cfgs.train, mesh)
    run.config = run_config_dict(run.cfgs, norm_stats=data.norm_stats, dataset=data.dataset, dataset_path=data.path)
    artifacts.write_run_config(run_dir, run.config)
    bar.total = run.cfgs.run.steps


def _log_metrics(run: LoopProgress, metrics, last: bool, metrics_file, bar, log) -> bool:
    """One metric line (fetched from the device); -> ``last``, set when the time limit is spent."""
    run_cfg, train_cfg, step = run.cfgs.run, run.cfgs.train, run.step
    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
    now = time.perf_counter()
    if not last and run_cfg.time_limit_s is not None and now - run.loop_start > run_cfg.time_limit_s:
        last, run.stopped_at = True, step
    rate = (step - run.last_log_step) * train_cfg.batch_size / max(now - run.last_log_time, 1e-9)
    if run_cfg.time_limit_s is not None and not run.forecast_done and step > run.first_step + 1:
        run.forecast_done = True
        note = schedule_forecast_note(step, loop_rate(step, run.first_step, run.steady_start, now),
                                      run_cfg.time_limit_s - (now - run.loop_start), train_cfg.total_steps)
        if note:
            log(note)
    run.final = {"step": step, **values, "samples_per_s": rate, "wall_s": now - run.start_time}
    metrics_file.write(json.dumps(run.final) + "\n")
    metrics_file.flush()
    run.last_log_time, run.last_log_step = now, step
    bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{rate:.1f}")
    return last


def _log_time_limit_stop(run: LoopProgress, log) -> None:
    """Say where the time limit stopped the run, and warn if its learning-rate schedule is far from done."""
    run_cfg, train_cfg, step = run.cfgs.run, run.cfgs.train, run.step
    log(f"time limit of {run_cfg.time_limit_s:.0f} s reached: stopped at step {step} of "
        f"{run_cfg.steps} (continue with --resume)")
    if step < 0.9 * train_cfg.total_steps:
        log(f"note: the learning-rate schedule (warm-up + cosine over {train_cfg.total_steps} "
            f"steps) is {100 * step / train_cfg.total_steps:.0f} % done and the rate is still "
            f"{run.final['lr'] / train_cfg.lr:.0%} of its peak; for a run that must fit a time "
            f"limit, pass --steps near what the time allows (here about {step})")


def finish_run(run: LoopProgress, run_dir: str, mesh, dataset_path: str, phases: dict, *, setup_s: float) -> dict:
    """The loss plot, then the summary; ``Interrupted`` (naming the checkpoint) if a signal stopped the run."""
    run_cfg, train_cfg = run.cfgs.run, run.cfgs.train
    paths = artifacts.run_paths(run_dir)
    plot_losses(paths.metrics, paths.loss_plot)
    if run.interrupted is not None:
        import signal

        raise Interrupted(run.interrupted, f"interrupted by {signal.Signals(run.interrupted).name} at step "
                                           f"{run.step} of {run_cfg.steps}: checkpoint {run.ckpt_path} written; "
                                           f"continue with python -m foarjax.train --out {run_dir} --resume")
    last_step = run.stopped_at if run.stopped_at is not None else run_cfg.steps
    steady = None
    if last_step > run.first_step + 1:
        steady = loop_rate(last_step, run.first_step, run.steady_start, run.loop_end) * train_cfg.batch_size
    return {"run_dir": run_dir, "steps": last_step, "planned_steps": run_cfg.steps, "first_step": run.first_step,
            "schedule_done": last_step / train_cfg.total_steps, "fit": run.fit, "refit": run.refit,
            "final": run.final, "phases_s": phases, "steady_samples_per_s": steady,
            "batch_warnings": run.batch_warnings,
            "sparse_overflow": sparse_overflow_summary(run.cfgs.policy, run.sparse_overflow),
            "setup_s": setup_s, "total_s": time.perf_counter() - run.start_time, "devices": mesh.devices.size,
            "device": str(jax.devices()[0].device_kind), "dataset": dataset_path}
