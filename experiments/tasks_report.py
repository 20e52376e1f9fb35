"""Expert success rates and the "force is necessary" measurement, per task.

For each task, runs its scripted expert on ``--seeds`` seeds in three grasp-knowledge variants:
  true    — knows the actual grasp offset (privileged),
  nominal — assumes the nominal grasp offset, as vision alone would,
  ft      — nominal, then finds contact and regulates force with the noisy wrist F/T only,
and reports mean score (95 % bootstrap interval), success rate, ASR metrics and the gap nominal -> true.

    python experiments/tasks_report.py --tasks wipe,wipe_general --seeds 200 --out tasks_report.json
    python experiments/tasks_report.py --tasks wipe --seeds 4          # CPU-sized

Prints a markdown table and writes JSON (``--out``, atomically).
"""

from __future__ import annotations

import argparse
import ast
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import numpy as np

import foarjax.sim as sim
from foarjax.common.atomic_io import write_json_atomic
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds, make_collector

VARIANTS = ("true", "nominal", "ft")


def bootstrap_interval(values: np.ndarray, rng: np.random.Generator, draws: int = 2000) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean."""
    means = rng.choice(values, (draws, values.size), replace=True).mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def run_variant(task, variant: str, seeds: np.ndarray, batch: int) -> dict:
    collector = make_collector(task, render=False, expert_overrides={"grasp_knowledge": variant})
    parts = []
    t0 = time.perf_counter()
    for start in range(0, seeds.size, batch):
        chunk = seeds[start:start + batch]
        episodes = collect_expert_episodes(task, keys_from_seeds(chunk), seeds=chunk, collector=collector)
        parts.append({k: np.asarray(v) for k, v in episodes.items() if k.startswith("metric_") or
                      k in ("score", "success", "length", "grasp_kind")})
    seconds = time.perf_counter() - t0
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rng = np.random.default_rng(0)
    score = merged["score"].astype(np.float64)
    row = {"variant": variant, "episodes": int(seeds.size), "seconds": round(seconds, 1),
           "score_mean": float(score.mean()), "score_ci95": bootstrap_interval(score, rng),
           "success_rate": float(merged["success"].mean()), "mean_length": float(merged["length"].mean()),
           "per_episode_score": score.tolist(), "grasp_kind": merged["grasp_kind"].tolist()}
    row["per_episode"] = {}
    for key in merged:
        if key.startswith("metric_") and key not in ("metric_score", "metric_success"):
            row[key[len("metric_"):]] = float(merged[key].mean())
            row["per_episode"][key[len("metric_"):]] = merged[key].astype(np.float64).round(4).tolist()
    return row

def parse_override_value(text: str):
    """'3' -> 3, '0.5' -> 0.5, 'True' -> True, '(1, 2)' -> (1, 2); anything else stays a string ('move')."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="wipe,wipe_general")
    parser.add_argument("--seeds", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=200, help="episodes per vmapped call")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--override", action="append", default=[], help="task config override, e.g. disturbance=move")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.seeds < 1:
        raise ValueError("--seeds must be >= 1")
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    overrides = {}
    for item in args.override:
        key, _, text = item.partition("=")
        overrides[key] = parse_override_value(text)
    seeds = np.arange(args.first_seed, args.first_seed + args.seeds)
    report = {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()], "overrides": overrides,
              "tasks": {}}
    print("| task | variant | episodes | score (95 % CI) | success | ASR grasp | progress | s |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.tasks.split(","):
        task = sim.make(name, **overrides)
        rows = {}
        for variant in variants:
            row = run_variant(task, variant, seeds, args.batch)
            rows[variant] = row
            lo, hi = row["score_ci95"]
            print(f"| {name} | {variant} | {row['episodes']} | {row['score_mean']:.3f} ({lo:.3f}-{hi:.3f}) | "
                  f"{row['success_rate']:.3f} | {row.get('asr_grasp', float('nan')):.3f} | "
                  f"{row.get('progress', float('nan')):.3f} | {row['seconds']:.0f} |", flush=True)
        if "true" in rows and "nominal" in rows:
            gap = rows["true"]["score_mean"] - rows["nominal"]["score_mean"]
            summary = {"gap_true_minus_nominal": gap}
            if "ft" in rows and gap > 0:
                summary["ft_recovered_fraction"] = (rows["ft"]["score_mean"] - rows["nominal"]["score_mean"]) / gap
            print(f"{name}: score gap true - nominal = {gap:.3f}" +
                  (f", F/T recovers {summary['ft_recovered_fraction']:.0%} of it" if "ft_recovered_fraction" in summary
                   else ""))
            rows["summary"] = summary
        report["tasks"][name] = rows
    if args.out:
        write_json_atomic(args.out, report)


if __name__ == "__main__":
    main()
