"""Closed-loop evaluation throughput of a state-observation policy (no rendering): episodes/s and control
steps/s of the jitted loop (``foarjax.evaluation.closed_loop.make_closed_loop``), compile time apart.

    python experiments/bench/state_eval.py --policy foar --batch 50 --steps 300 --out state_eval.json

The weights are random (an untrained policy of the ``state`` preset's shapes): throughput does not depend
on them, and initializing them costs no compilation. Each timing is the median of ``--repeats`` calls
after the compiling one. Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time


def random_trained_policy(task_name: str, policy_name: str):
    """A ``TrainedPolicy`` of the state preset's shapes with N(0, 0.05) weights and demo-free norm stats."""
    import jax
    import numpy as np

    from foarjax import policy, sim
    from foarjax.data.normalize import fixed_norm_stats
    from foarjax.runs.artifacts import TrainedPolicy
    from foarjax.training.loop import default_pipeline

    task = sim.make(task_name)
    cfg = dataclasses.replace(policy.policy_preset("state", policy_name), state_dim=task.state_dim)
    params_like, state_like = jax.eval_shape(lambda key: policy.get(policy_name).init(key, cfg), jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: (0.05 * rng.normal(size=s.shape)).astype(s.dtype), params_like)
    model_state = jax.tree_util.tree_map(lambda s: np.ones(s.shape, s.dtype), state_like)
    stats = dict(fixed_norm_stats(), state_min=[-1.0] * task.state_dim, state_max=[1.0] * task.state_dim)
    return TrainedPolicy(policy=policy.get(policy_name), policy_cfg=cfg, params=params, model_state=model_state,
                         norm_stats=stats, pipeline_cfg=default_pipeline(cfg), task=task_name, task_overrides={},
                         step=0, checkpoint="", config={})


def measure(args) -> dict:
    import jax

    from foarjax.evaluation import closed_loop as ev

    trained = random_trained_policy(args.task, args.policy)
    eval_cfg = ev.EvalConfig(episodes=args.batch, batch=args.batch, max_steps=args.steps, video_episodes=0)
    task = ev.make_eval_task(trained, eval_cfg)
    run = ev.make_closed_loop(task, trained, eval_cfg)
    keys = ev.episode_keys(0, args.batch)
    start = time.perf_counter()
    compiled = run.compile(keys)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*run.weights, keys))
        times.append(time.perf_counter() - start)
    run_s = statistics.median(times)
    device = jax.devices()[0]
    return {"task": args.task, "policy": args.policy, "preset": "state", "batch": args.batch, "steps": args.steps,
            "device": f"{device.platform}: {device.device_kind}", "compile_s": compile_s, "run_s": run_s,
            "episodes_per_s": args.batch / run_s * (args.steps / (args.full_steps or args.steps)),
            "control_steps_per_s": args.batch * args.steps / run_s, "repeats": args.repeats}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="wipe")
    parser.add_argument("--policy", default="foar")
    parser.add_argument("--batch", type=int, default=50, help="environments in the loop")
    parser.add_argument("--steps", type=int, default=300, help="control steps timed per call")
    parser.add_argument("--full-steps", type=int, default=300,
                        help="control steps of a whole episode: episodes/s scales the timed steps to it (default 300)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)
    from foarjax import _xla_env

    _xla_env.add_cpu_xla_flags()
    from foarjax.common.atomic_io import write_json_atomic

    result = measure(args)
    write_json_atomic(args.out, result)
    print(f"{'measure':<34s}{'value':>14s}")
    for name in ("batch", "steps", "compile_s", "run_s", "control_steps_per_s", "episodes_per_s"):
        value = result[name]
        print(f"{name:<34s}{value:>14.3f}" if isinstance(value, float) else f"{name:<34s}{value:>14d}")
    print(f"device {result['device']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
