"""Score against samples seen: closed-loop evaluation of several checkpoints of one run, plotted.

    python experiments/learning_curve.py runs/wipe-foar-state runs/wipe-rise-state --episodes 200 \
        --out curve.json --plot curve.png

For each run, every checkpoint in ``<run>/checkpoints`` (or the ones named by ``--steps``) is evaluated on
the same episode keys (``--seed``; key i of ``split(PRNGKey(seed), episodes)``, as ``foarjax.rollout``) with
reactive control ``--reactive``. The closed loop is compiled once per run: every checkpoint of a run has
the same shapes, so only the weights change between points. Samples seen = step x the run's batch size.
Writes JSON (per point: step, samples, the aggregate metrics with 95 % confidence intervals and the
per-episode metrics, so experiments/eval_breakdown.py-style splits can be made from it) atomically and
one plot (score with its interval per run), and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from foarjax import _xla_env
from foarjax.common.atomic_io import save_figure_atomic


def checkpoint_steps(run_dir: str, wanted: list[int] | None) -> list[tuple[int, str]]:
    """(step, folder) of the run's checkpoints, all or those in ``wanted`` (ValueError naming a missing one)."""
    from foarjax.runs.checkpoint import list_checkpoints
    from foarjax.runs.artifacts import run_paths

    found = list_checkpoints(run_paths(run_dir).checkpoints)
    if not found:
        raise ValueError(f"{run_dir} has no checkpoints")
    if wanted is None:
        return found
    by_step = dict(found)
    missing = [s for s in wanted if s not in by_step]
    if missing:
        raise ValueError(f"{run_dir}: no checkpoint at step(s) {missing}; it has {sorted(by_step)}")
    return [(s, by_step[s]) for s in wanted]


def run_curve(run_dir: str, args, log=print) -> dict:
    """{"run", "policy", "task", "batch_size", "points": [{step, samples, aggregate, timing}]} of one run."""
    import jax
    import numpy as np

    from foarjax.evaluation import closed_loop as ev
    from foarjax.evaluation import stats
    from foarjax.runs.artifacts import load_trained_policy, read_run_config

    batch_size = int(read_run_config(run_dir)["train"]["batch_size"])
    checkpoints = checkpoint_steps(run_dir, args.steps)
    first = load_trained_policy(checkpoints[0][1])
    eval_cfg = ev.EvalConfig(episodes=args.episodes, batch=min(args.batch, args.episodes), seed=args.seed,
                             reactive=ev.reactive_config(args.reactive), video_episodes=0,
                             max_steps=args.max_steps)
    task = ev.make_eval_task(first, eval_cfg)
    run = ev.make_closed_loop(task, first, eval_cfg)
    num_batches = -(-eval_cfg.episodes // eval_cfg.batch)
    keys = ev.episode_keys(eval_cfg.seed, num_batches * eval_cfg.batch)
    start = time.perf_counter()
    compiled = run.compile(keys[:eval_cfg.batch])
    compile_s = time.perf_counter() - start
    points = []
    for step, folder in checkpoints:
        trained = load_trained_policy(folder)
        start = time.perf_counter()
        parts = [jax.device_get(compiled(trained.params, trained.model_state,
                                         keys[b * eval_cfg.batch:(b + 1) * eval_cfg.batch])["metrics"])
                 for b in range(num_batches)]
        run_s = time.perf_counter() - start
        metrics = {k: np.concatenate([p[k] for p in parts])[:eval_cfg.episodes] for k in parts[0]}
        aggregate = stats.summarize_metrics(metrics, seed=args.seed)
        points.append({"step": step, "samples": step * batch_size, "aggregate": aggregate, "run_s": run_s,
                       "per_episode": {k: np.asarray(v).tolist() for k, v in metrics.items()}})
        score = aggregate["score"]
        log(f"{os.path.basename(os.path.normpath(run_dir))} step {step}: score {score['mean']:.3f} "
            f"[{score['ci_low']:.3f}, {score['ci_high']:.3f}] ({run_s:.0f} s)")
    return {"run": run_dir, "policy": first.policy_cfg.name, "task": first.task, "batch_size": batch_size,
            "weights": first.weights, "compile_s": compile_s, "points": points}


def plot_curves(path: str, curves: list[dict], metric: str = "score") -> str:
    """One line per run: ``metric`` (mean, 95 % interval as a band) against samples seen; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for curve in curves:
        x = [p["samples"] for p in curve["points"]]
        values = [p["aggregate"][metric] for p in curve["points"]]
        ax.plot(x, [v["mean"] for v in values], marker="o", label=f"{curve['policy']} ({curve['task']})")
        ax.fill_between(x, [v["ci_low"] for v in values], [v["ci_high"] for v in values], alpha=0.2)
    n = curves[0]["points"][0]["aggregate"][metric]["n"]
    ax.set_xlabel("training samples seen")
    ax.set_ylabel(f"{metric} ({n} episodes, 95 % CI)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return save_figure_atomic(fig, path, dpi=120)


def format_table(curves: list[dict]) -> str:
    lines = ["| run | step | samples | score (95 % CI) | grasp ASR | protective stops |", "|---|---|---|---|---|---|"]
    for curve in curves:
        for p in curve["points"]:
            a = p["aggregate"]
            stop = a.get("protective_stop", {}).get("mean", float("nan"))
            lines.append(f"| {curve['policy']} | {p['step']} | {p['samples']} | {a['score']['mean']:.3f} "
                         f"[{a['score']['ci_low']:.3f}, {a['score']['ci_high']:.3f}] | "
                         f"{a.get('asr_grasp', {}).get('mean', float('nan')):.3f} | {stop:.3f} |")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python experiments/learning_curve.py", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per point (default 200)")
    parser.add_argument("--batch", type=int, default=200, help="environments per jitted batch (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="episode keys (default 0, as foarjax.rollout)")
    parser.add_argument("--reactive", default="on", choices=("on", "off", "phi1", "detect"))
    parser.add_argument("--steps", type=lambda s: [int(v) for v in s.split(",")], default=None,
                        help="comma-separated checkpoint steps (default: every checkpoint)")
    parser.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default the task's)")
    parser.add_argument("--out", required=True, help="JSON output")
    parser.add_argument("--plot", default=None, help="PNG output (default: the JSON's name with .png)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.batch < 1:
        parser.error("--episodes and --batch must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    _xla_env.enable_compilation_cache()
    import jax

    from foarjax.common.atomic_io import write_text_atomic

    try:
        curves = [run_curve(run, args) for run in args.runs]
    except ValueError as err:
        print(f"learning_curve: {err}", file=sys.stderr)
        return 2
    device = jax.devices()[0]
    result = {"command": "python experiments/learning_curve.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "device": f"{device.platform}: {device.device_kind}", "episodes": args.episodes, "seed": args.seed,
              "reactive": args.reactive, "curves": curves}
    write_text_atomic(args.out, json.dumps(result, indent=1) + "\n")
    plot_curves(args.plot or os.path.splitext(args.out)[0] + ".png", curves)
    print(format_table(curves))
    return 0


if __name__ == "__main__":
    sys.exit(main())
