"""Test helper: a run folder holding an untrained policy, made without compiling its init."""

import os

import jax
import numpy as np

from foarjax.runs.checkpoint import save_checkpoint
from foarjax.common.config import to_dict
from foarjax.data.normalize import fixed_norm_stats
from foarjax.policy import get
from foarjax.runs.artifacts import RUN_FORMAT_VERSION, write_latest, write_run_config


def untrained_weights(cfg):
    """Random weights of the policy's shapes (N(0, 0.05) params, unit BatchNorm statistics): an untrained
    policy without compiling its init, which costs minutes on a loaded 2-core CPU."""
    params_like, state_like = jax.eval_shape(lambda key: get(cfg.name).init(key, cfg), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: (0.05 * rng.normal(size=s.shape)).astype(s.dtype), params_like)
    state = jax.tree_util.tree_map(lambda s: np.ones(s.shape, s.dtype), state_like)
    return params, state


def write_untrained_run(root, cfg, pipeline, task_name, task_cfg, *, step, dataset=None):
    """runs/<task>-<policy>-test under ``root`` with config.json, one checkpoint and runs/LATEST."""
    params, state = untrained_weights(cfg)
    config = {"format_version": RUN_FORMAT_VERSION, "run": {}, "policy": to_dict(cfg), "train": {},
              "pipeline": to_dict(pipeline), "norm_stats": fixed_norm_stats(),
              "task": {"name": task_name, "config": to_dict(task_cfg)}, "dataset": dataset or {}}
    run_dir = os.path.join(root, "runs", f"{task_name}-{cfg.name}-test")
    save_checkpoint(os.path.join(run_dir, "checkpoints"), params=params, state=state, opt_state={}, step=step,
                    rng=jax.random.PRNGKey(1), config=config)
    write_run_config(run_dir, config)
    write_latest(run_dir)
    return run_dir
