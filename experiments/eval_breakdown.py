"""Where `wipe` episodes end, and how the outcome depends on the grasp height, from rollout metrics.json files.

    python experiments/eval_breakdown.py runs/wipe-rise/eval/metrics.json runs/wipe-foar/eval/metrics.json \
        --out breakdown.json

Each episode falls in exactly one outcome class (from its per-episode metrics):
``stop_before_grasp`` (a protective stop with the eraser never lifted), ``no_grasp`` (never lifted, no stop),
``grasped_no_wipe`` (lifted, erased < 10 %), ``wiped_then_stop`` (erased ≥ 10 %, then a stop),
``wiped_no_stop``. Episodes whose grasp closed are also binned by ``grasp_height`` (the fingertip
centre above the pad's bottom, ``per_episode_diagnostics``; the experts grasp at 40 / 54 / 68 mm):
bottom < 47 mm ≤ middle < 61 mm ≤ top. Per bin: episodes, lifted, protective stops after the lift, mean
erased fraction and score. Prints a markdown table per file and writes all of it as JSON (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

OUTCOMES = ("stop_before_grasp", "no_grasp", "grasped_no_wipe", "wiped_then_stop", "wiped_no_stop")
HEIGHT_BINS = (("bottom", 0.0, 0.047), ("middle", 0.047, 0.061), ("top", 0.061, np.inf))


def outcome_classes(per_episode: dict) -> np.ndarray:
    """(E,) index into OUTCOMES of each episode, from the per-episode wipe metrics."""
    grasp = np.asarray(per_episode["asr_grasp"]) > 0.5
    wiped = np.asarray(per_episode["asr_wipe"]) > 0.5
    stop = np.asarray(per_episode["protective_stop"]) > 0.5
    return np.select([~grasp & stop, ~grasp, ~wiped, stop], [0, 1, 2, 3], default=4)


def grasp_height_bins(per_episode: dict, diagnostics: dict) -> list[dict]:
    """One row per grasp-height bin (HEIGHT_BINS) of the episodes whose grasp closed."""
    heights = np.array([np.nan if h is None else h for h in diagnostics["grasp_height"]], np.float64)
    lifted = np.asarray(per_episode["asr_grasp"]) > 0.5
    stop = np.asarray(per_episode["protective_stop"]) > 0.5
    rows = []
    for name, low, high in HEIGHT_BINS:
        inside = np.isfinite(heights) & (heights >= low) & (heights < high)
        n = int(inside.sum())
        mean = lambda key: float(np.mean(np.asarray(per_episode[key])[inside])) if n else float("nan")
        rows.append({"bin": name, "episodes": n, "lifted": int((inside & lifted).sum()),
                     "stop_after_lift": int((inside & lifted & stop).sum()),
                     "erased_fraction": mean("erased_fraction"), "score": mean("score"),
                     "height_median_mm": float(np.median(heights[inside]) * 1e3) if n else float("nan")})
    return rows


def breakdown(result: dict) -> dict:
    """{"episodes", "outcomes": {name: count}, "grasp_height": rows or None} of one metrics.json."""
    per_episode = result["per_episode"]
    classes = outcome_classes(per_episode)
    out = {"checkpoint": result.get("checkpoint"), "policy": result.get("policy"),
           "train_step": result.get("train_step"), "episodes": int(classes.size),
           "outcomes": {name: int((classes == i).sum()) for i, name in enumerate(OUTCOMES)}, "grasp_height": None}
    diagnostics = result.get("per_episode_diagnostics") or {}
    if "grasp_height" in diagnostics:
        out["grasp_height"] = grasp_height_bins(per_episode, diagnostics)
    return out


def format_markdown(name: str, b: dict) -> str:
    n = b["episodes"]
    lines = [f"### {name}: {b['policy']} step {b['train_step']}, {n} episodes", "",
             "| outcome | episodes | share |", "|---|---|---|"]
    lines += [f"| {k} | {v} | {v / n:.1%} |" for k, v in b["outcomes"].items()]
    if b["grasp_height"] is not None:
        lines += ["", "| grasp height | closed | lifted | stops after lift | erased | score | median height |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['bin']} | {r['episodes']} | {r['lifted']} | {r['stop_after_lift']} | "
                  f"{r['erased_fraction']:.3f} | {r['score']:.3f} | {r['height_median_mm']:.1f} mm |"
                  for r in b["grasp_height"]]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("metrics", nargs="+", help="metrics.json files written by python -m foarjax.rollout")
    parser.add_argument("--out", default=None, help="write the breakdowns here as JSON")
    args = parser.parse_args(argv)
    results = {}
    for path in args.metrics:
        try:
            with open(path) as f:
                result = json.load(f)
            if result.get("task") not in ("wipe", "wipe_general"):
                raise ValueError(f"task {result.get('task')!r}, this breakdown is for wipe")
            results[path] = breakdown(result)
        except (OSError, ValueError, KeyError) as err:
            print(f"error: {path}: {err}", file=sys.stderr)
            return 2
        print(format_markdown(path, results[path]) + "\n")
    if args.out:
        from foarjax.common.atomic_io import write_json_atomic
        write_json_atomic(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
