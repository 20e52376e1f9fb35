"""The closed-loop episodes that experiments/wipe_anatomy.py and experiments/peel_anatomy.py follow step by step:
the rollout's evaluation flags, and one evaluation of a trained policy of the expected task together with the
state observations of its episodes at reset (the same keys and code as ``python -m foarjax.rollout``)."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def add_eval_arguments(parser: argparse.ArgumentParser, task: str) -> None:
    """--ckpt, --episodes, --batch, --seed and the reactive controller's flags of ``python -m foarjax.rollout``."""
    parser.add_argument("--ckpt", required=True, help=f"a {task} run folder, checkpoint or export")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--batch", type=int, default=None, help="environments per batch (default: all episodes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reactive", default="on", choices=("on", "off", "phi1", "detect"))
    parser.add_argument("--inference-every", type=int, default=None)
    parser.add_argument("--ensemble", default=None, choices=("act", "new", "old", "avg"))
    parser.add_argument("--ensemble-k", type=float, default=None, help="the act weights' decay (default 0.01)")
    parser.add_argument("--contact-ensemble-k", type=float, default=None, help="the contact buffer's own decay")
    parser.add_argument("--epsilon-mm", type=float, default=None, help="Algorithm 1's shift (default 6 mm)")


def run_episodes(args, task_name: str) -> dict | None:
    """Evaluate ``args.ckpt`` (a ``task_name`` policy) on ``args.episodes`` episodes: {"trained", "task", "cfg"
    (the EvalConfig), "trajectory", "metrics", "reset_state" (E, state_dim) numpy, "layout" (the task's
    ``state_layout()``)}; None after one ``error:`` line on stderr for a missing checkpoint or another task."""
    import foarjax  # noqa: F401  (XLA flags)
    import jax

    from foarjax.evaluation.closed_loop import (EvalConfig, evaluate, evaluated_keys, make_eval_task,
                                                reset_and_render_keys)
    from foarjax.rollout import reactive_of_args
    from foarjax.runs.artifacts import load_trained_policy

    try:
        trained = load_trained_policy(args.ckpt)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return None
    if trained.task != task_name:
        print(f"error: {args.ckpt} is a {trained.task} policy; this measurement is for {task_name}", file=sys.stderr)
        return None
    cfg = EvalConfig(episodes=args.episodes, batch=args.batch or args.episodes, seed=args.seed, video_episodes=0,
                     reactive=reactive_of_args(args))
    task = make_eval_task(trained, cfg)
    out = evaluate(task, trained, cfg)
    reset_keys, _ = reset_and_render_keys(evaluated_keys(cfg)[:args.episodes])
    reset_state = np.asarray(jax.jit(jax.vmap(lambda k: task.observe_state(task.reset(k))))(reset_keys))
    return {"trained": trained, "task": task, "cfg": cfg, "trajectory": out["trajectory"], "metrics": out["metrics"],
            "reset_state": reset_state, "layout": task.state_layout()}
