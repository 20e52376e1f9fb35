"""Train several policies on the same demonstrations, evaluate each on the same episodes, compare.

    # the FoAR vs RISE comparison on one GPU
    python experiments/compare_policies.py --task wipe --policies foar,rise --num-demos 50 \
        --steps 20000 --batch 64 --episodes 200 --eval-batch 200 --out runs/compare_wipe
    # CPU smoke run (minutes)
    python experiments/compare_policies.py --task wipe --policies foar,rise --preset tiny --num-demos 2 \
        --demo-steps 6 --demo-camera 32x24 --steps 2 --batch 2 --episodes 2 --max-steps 6 --out /tmp/cmp

Every policy trains with the same preset, steps, batch, seed and dataset (generated once into
``<out>/data`` if absent), then runs closed loop on the same ``--episodes`` episode keys, so per-episode
scores are paired: the difference of each policy's mean score to the first policy's comes with a paired
bootstrap 95 % interval. Each policy also gets its open-loop chunk errors (``foarjax.openloop``) on
``--openloop-data`` (held-out demonstrations) or its training data. Writes ``<out>/results.json`` and ``<out>/results.md`` (atomically) and prints
the markdown table; each policy's run folder ``<out>/<policy>`` keeps its checkpoints, metrics and plot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import numpy as np

from foarjax import _xla_env

from foarjax.evaluation import stats
from foarjax.evaluation import closed_loop as ev
from foarjax.runs import artifacts
from foarjax.training import loop as train_loop
from foarjax.common.atomic_io import write_json_atomic, write_text_atomic
from foarjax.demos import parse_resolution

TABLE_METRICS = ("score", "success", "asr_grasp")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="wipe")
    parser.add_argument("--policies", default="foar,rise", help="comma-separated; the first is the reference")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--num-demos", type=int, default=50)
    parser.add_argument("--demo-steps", type=int, default=None, help="cap demo length (control steps)")
    parser.add_argument("--demo-camera", default=None, help="demo camera WxH (default the task's)")
    parser.add_argument("--steps", type=int, default=20000, help="training steps per policy")
    parser.add_argument("--batch", type=int, default=64, help="training batch size")
    parser.add_argument("--no-ema", action="store_true", help="evaluate the raw weights instead of the EMA")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="per-policy training budget (stops early with a checkpoint)")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--eval-batch", type=int, default=200)
    parser.add_argument("--max-steps", type=int, default=None, help="control steps per evaluation episode")
    parser.add_argument("--reactive", default="on", help="on, off, phi1 or detect (RISE and DP report "
                        "phi = 0, so 'on' runs them without the contact correction)")
    parser.add_argument("--seed", type=int, default=0, help="init, data order and demo seed")
    parser.add_argument("--eval-seed", type=int, default=1, help="episode keys split(PRNGKey(eval_seed))")
    parser.add_argument("--openloop-frames", type=int, default=256,
                        help="dataset steps for the open-loop chunk errors (python -m foarjax.openloop); 0: skip")
    parser.add_argument("--openloop-data", default=None,
                        help="demonstrations for the open-loop errors, e.g. held-out ones (default: the training data)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    args.policies = [p for p in args.policies.split(",") if p]
    if not args.policies:
        parser.error("--policies: give at least one policy")
    if args.demo_camera is not None:
        try:
            args.demo_camera = parse_resolution(args.demo_camera)
        except ValueError as err:
            parser.error(f"--demo-camera: {err}")
    return args


def train_policy(args, policy: str, log) -> dict:
    run_cfg = train_loop.RunConfig(
        task=args.task, policy=policy, preset=args.preset, steps=args.steps, ckpt_every=args.steps,
        log_every=max(1, min(200, args.steps // 20)), seed=args.seed, data_dir=os.path.join(args.out, "data"),
        num_demos=args.num_demos, demo_camera=args.demo_camera, demo_max_steps=args.demo_steps,
        out_dir=os.path.join(args.out, policy), time_limit_s=args.time_limit)
    overrides = [f"train.batch_size={args.batch}", f"train.ema={not args.no_ema}"]
    return train_loop.train(train_loop.resolve_configs(run_cfg, overrides), progress=not args.quiet, log=log)


def evaluate_policy(args, run_dir: str) -> tuple[dict, dict]:
    trained = artifacts.load_trained_policy(run_dir)
    eval_cfg = ev.EvalConfig(episodes=args.episodes, batch=min(args.eval_batch, args.episodes),
                             max_steps=args.max_steps, reactive=ev.reactive_config(args.reactive), seed=args.eval_seed,
                             video_episodes=0)
    result = ev.evaluate(ev.make_eval_task(trained, eval_cfg), trained, eval_cfg)
    return result["metrics"], dict(result["timing"], reactive=args.reactive, train_step=int(trained.step))


def open_loop_summary(args, run_dir: str) -> dict | None:
    """``foarjax.openloop``'s aggregates of the trained policy on ``--openloop-data`` (or its training data)."""
    if args.openloop_frames <= 0:
        return None
    from foarjax.evaluation import open_loop as openloop
    from foarjax.data import open_dataset

    trained = artifacts.load_trained_policy(run_dir)
    data_dir = args.openloop_data or trained.config["dataset"]["path"]
    per_frame = openloop.open_loop_errors(trained, open_dataset(data_dir, expected_task=trained.task),
                                          frames=args.openloop_frames, batch=min(64, args.openloop_frames),
                                          seed=args.eval_seed)
    return dict(openloop.summarize(per_frame), dataset=os.path.abspath(data_dir))


def paired_difference(ours: np.ndarray, reference: np.ndarray, seed: int = 0) -> dict:
    """Mean of ``ours - reference`` over the same episodes, with its paired bootstrap 95 % interval."""
    diff = np.asarray(ours, np.float64) - np.asarray(reference, np.float64)
    low, high = stats.bootstrap_mean_interval(diff, seed=seed)
    return {"mean": float(diff.mean()), "ci_low": low, "ci_high": high}


def markdown_table(results: dict) -> str:
    names = list(results["policies"])
    head = ["policy", "train steps", *(f"{m} (95 % CI)" for m in TABLE_METRICS), f"score − {names[0]} (95 % CI)",
            "open-loop pos / rot error"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        row = results["policies"][name]
        cells = [name, str(row["train"]["steps"])]
        for metric in TABLE_METRICS:
            s = row["summary"].get(metric)
            cells.append("n/a" if s is None else f"{s['mean']:.3f} [{s['ci_low']:.3f}, {s['ci_high']:.3f}]")
        d = row.get("score_minus_reference")
        cells.append("—" if d is None else f"{d['mean']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}]")
        o = (row.get("openloop") or {}).get("all")
        cells.append("—" if o is None else f"{o['pos_mean_mm']['mean']:.1f} mm / {o['rot_mean_deg']['mean']:.1f}°")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.enable_compilation_cache()
    log = (lambda *_: None) if args.quiet else print
    os.makedirs(args.out, exist_ok=True)
    device = jax.devices()[0]
    results = {"task": args.task, "preset": args.preset, "num_demos": args.num_demos, "episodes": args.episodes,
               "eval_seed": args.eval_seed, "device": f"{device.platform}: {device.device_kind}",
               "devices": jax.device_count(), "jax": jax.__version__, "args": vars(args), "policies": {}}
    reference = None
    for policy in args.policies:
        start = time.perf_counter()
        summary = train_policy(args, policy, log)
        metrics, timing = evaluate_policy(args, summary["run_dir"])
        row = {"train": {k: summary[k] for k in ("steps", "planned_steps", "setup_s", "total_s")} |
                        {"samples_per_s": summary["final"].get("samples_per_s"), "loss": summary["final"].get("loss")},
               "eval": timing, "summary": stats.summarize_metrics(metrics, seed=args.eval_seed),
               "per_episode_score": np.asarray(metrics["score"]).tolist(),
               "openloop": open_loop_summary(args, summary["run_dir"]), "wall_s": time.perf_counter() - start}
        if reference is None:
            reference = np.asarray(metrics["score"])
        else:
            row["score_minus_reference"] = paired_difference(metrics["score"], reference, seed=args.eval_seed)
        results["policies"][policy] = row
        write_json_atomic(os.path.join(args.out, "results.json"), results)  # partial results survive a crash
        log(f"{policy}: score {row['summary']['score']['mean']:.3f} after {summary['steps']} steps "
            f"({row['wall_s']:.0f} s incl. training and evaluation)")
    table = markdown_table(results)
    write_text_atomic(os.path.join(args.out, "results.md"),
                      f"{args.task}, preset {args.preset}, {args.num_demos} demos, {args.episodes} episodes, "
                      f"{results['device']}\n\n{table}\n")
    print(table)
    print(json.dumps({p: r["summary"]["score"]["mean"] for p, r in results["policies"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
