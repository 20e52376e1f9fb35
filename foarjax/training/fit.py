"""Fit a run's learning-rate schedule to its time limit (``python -m foarjax.train --steps auto``).

A warm-up + cosine schedule only pays off if it finishes: a run stopped by its time limit halfway keeps
a high learning rate. With ``RunConfig.fit_steps`` the loop takes the run's first step (compilation
included), then times further steps on a throwaway copy of the state, and sets the schedule's length to
the steps that fit the time left at that rate (at most ``RunConfig.steps``). The fitted length is written
to config.json, and training continues from the untouched state.

The first step does not depend on the length chosen after it: the learning rate is 0 at step 0 for any
warm-up. So a fitted run is the run ``--steps N`` with the N it chose, bit for bit, and ``--resume``
continues it like any other run. The train step takes the schedule as data (``train_step.schedule_array``),
so fitting needs no second compilation.

The trial can misjudge the loop: it skips the checkpoints and metric lines, and on one H100 it timed
79 steps/s where the loop ran 32 (RISE ``small``, batch 64, a checkpoint every 50 steps). So the loop
fits once more from its own rate, checkpoints included, after ``REFIT_MIN_STEPS`` steps (or two checkpoint
intervals) but no later than the end of the warm-up. Until then the learning rate depends on the warm-up
length alone, which the refit keeps: the run is then ``--steps N --train.warmup_steps=W`` bit for bit.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

FIT_MARGIN = 0.95  # share of the time left that is scheduled (rate noise, checkpoints, the last metric line)
REFIT_MIN_STEPS = 200  # loop steps timed before the refit (more where two checkpoint intervals are longer)


def fitted_steps(done: int, steps_per_s: float, seconds_left: float, cap: int, margin: float = FIT_MARGIN) -> int:
    """Schedule length: the ``done`` steps plus those that fit ``margin`` of ``seconds_left`` at
    ``steps_per_s``, at least ``done`` and at most ``cap``."""
    if not steps_per_s > 0:
        raise ValueError(f"fitted_steps: the measured rate must be positive, got {steps_per_s} steps/s")
    more = int(margin * steps_per_s * max(seconds_left, 0.0))
    return int(min(cap, done + more))


def fitted_configs(cfgs, steps: int, warmup: int | None = None):
    """``cfgs`` (a ``train_loop.RunConfigs``) for a schedule of ``steps``: run.steps and train.total_steps
    set, the warm-up shortened to at most a tenth of the run (or set to ``warmup``), fitting switched off."""
    if warmup is None:
        warmup = min(cfgs.train.warmup_steps, max(1, steps // 10))
    return dataclasses.replace(cfgs, run=dataclasses.replace(cfgs.run, steps=steps, fit_steps=False),
                               train=dataclasses.replace(cfgs.train, total_steps=steps, warmup_steps=warmup))


def measure_step_rate(train_step, state, sample_batch, sampler_data, schedule, *, min_steps: int = 10,
                      min_seconds: float = 3.0, max_steps: int = 500) -> tuple[float, int]:
    """(steps/s, steps timed) of ``sample_batch`` + ``train_step`` (both compiled already) on a copy of
    ``state``, which is left untouched (the step donates the copy). Times at least ``min_steps`` steps and
    ``min_seconds``, at most ``max_steps``; waits on the device only every ``min_steps`` steps."""
    trial = jax.tree_util.tree_map(jnp.copy, state)
    jax.block_until_ready(trial)
    start, timed = time.perf_counter(), 0
    while True:
        for _ in range(min_steps):
            trial, _ = train_step(trial, sample_batch(sampler_data, trial.step), schedule)
        timed += min_steps
        jax.block_until_ready(trial.step)
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds or timed >= max_steps:
            del trial
            return timed / elapsed, timed


def refit_step(first_step: int, warmup: int, ckpt_every: int, total: int) -> int | None:
    """The loop step (steps done) at which to refit from the loop's own rate, or None: after
    ``REFIT_MIN_STEPS`` or two checkpoint intervals past the first step, capped at the warm-up's end (the
    learning rate so far must not depend on the length), and only if that leaves steps to time and to run."""
    at = min(first_step + 1 + max(REFIT_MIN_STEPS, 2 * ckpt_every), warmup)
    return at if first_step + 1 < at < total else None


def loop_rate(step: int, first_step: int, steady_start: float, now: float) -> float:
    """Steps/s of the loop since the first step (compilation) ended, checkpoints and metric lines included."""
    return (step - first_step - 1) / max(now - steady_start, 1e-9)


refit_rate = loop_rate  # what the refit times the loop with (a module name, so tests can set the rate)


def fit_schedule(cfgs, step: int, train_step, state, sample_batch, sampler_data, schedule, *,
                 deadline: float) -> tuple[object, dict]:
    """``cfgs`` (``train_loop.RunConfigs``) with the schedule fitted to the time left until ``deadline``
    (``time.perf_counter``) after measuring the rate on a copy of ``state`` (the trial's time is spent too)."""
    rate, timed = measure_step_rate(train_step, state, sample_batch, sampler_data, schedule)
    seconds_left = deadline - time.perf_counter()
    steps = _broadcast_steps(fitted_steps(step, rate, seconds_left, cfgs.run.steps))
    return fitted_configs(cfgs, steps), {"steps_per_s": rate, "timed_steps": timed, "steps": steps,
                                         "seconds_left": seconds_left}


def _broadcast_steps(steps: int) -> int:
    """Process 0's step count on every host (all must run the same schedule); ``steps`` on one host."""
    if jax.process_count() == 1:
        return steps
    from jax.experimental import multihost_utils

    return int(multihost_utils.broadcast_one_to_all(np.int32(steps)))


def refit_schedule(cfgs, step: int, first_step: int, steady_start: float, *, deadline: float,
                   cap: int) -> tuple[object, dict]:
    """``cfgs`` refitted at ``step`` from the loop's own rate since ``steady_start``, at most ``cap`` steps
    (the run's own limit): the schedule's length changes, its warm-up (still running, so the learning
    rate so far depends on it alone) stays."""
    now = time.perf_counter()
    rate = refit_rate(step, first_step, steady_start, now)
    steps = _broadcast_steps(fitted_steps(step, rate, deadline - now, cap))
    return (fitted_configs(cfgs, steps, warmup=cfgs.train.warmup_steps),
            {"at_step": step, "steps_per_s": rate, "steps": steps, "seconds_left": deadline - now})
