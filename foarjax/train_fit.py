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
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

FIT_MARGIN = 0.95  # share of the time left that is scheduled (rate noise, checkpoints, the last metric line)


def fitted_steps(done: int, steps_per_s: float, seconds_left: float, cap: int, margin: float = FIT_MARGIN) -> int:
    """Schedule length: the ``done`` steps plus those that fit ``margin`` of ``seconds_left`` at
    ``steps_per_s``, at least ``done`` and at most ``cap``."""
    if not steps_per_s > 0:
        raise ValueError(f"fitted_steps: the measured rate must be positive, got {steps_per_s} steps/s")
    more = int(margin * steps_per_s * max(seconds_left, 0.0))
    return int(min(cap, done + more))


def fitted_configs(cfgs, steps: int):
    """``cfgs`` (a ``train_loop.RunConfigs``) for a schedule of ``steps``: run.steps and train.total_steps
    set, the warm-up shortened to at most a tenth of the run, fitting switched off (it is done)."""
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
