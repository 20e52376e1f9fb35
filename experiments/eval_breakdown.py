"""Where `wipe` and `peel` episodes end, and how the outcome depends on the grasp height, from rollout
metrics.json files.

    python experiments/eval_breakdown.py runs/wipe-rise/eval/metrics.json runs/wipe-foar/eval/metrics.json \
        --out breakdown.json

Each episode falls in exactly one outcome class (from its per-episode metrics):
``stop_before_grasp`` (a protective stop with the eraser never lifted), ``no_grasp`` (never lifted, no stop),
``grasped_no_wipe`` (lifted, erased < 10 %), ``wiped_then_stop`` (erased ≥ 10 %, then a stop),
``wiped_no_stop``. Episodes whose grasp closed are also binned by ``grasp_height`` (the fingertip
centre above the pad's bottom, ``per_episode_diagnostics``; the experts grasp at 40 / 54 / 68 mm):
bottom < 47 mm ≤ middle < 61 mm ≤ top. Per bin: episodes, lifted, protective stops after the lift, mean
erased fraction and score.

`peel`: ``no_grasp`` (never lifted), ``no_stroke`` (lifted, the blade pressed the skin over the strip for
under 0.1 s), ``nothing_peeled``, ``peeled_some`` (under half), ``peeled_half`` (at least half: success's
share). Per outcome, and per grasp-height bin (the TCP above the blade's bottom; the experts grasp at 64 /
89 / 114 mm: bottom < 76.5 mm ≤ middle < 101.5 mm ≤ top), the mean seconds the blade spent pressing the skin
in each part of ``foarjax.sim.tasks.peel.STROKE_PARTS`` (peeling, too light, too slow, gouging, off the top
line). Prints markdown tables per file and writes all of it as JSON (atomically).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

OUTCOMES = ("stop_before_grasp", "no_grasp", "grasped_no_wipe", "wiped_then_stop", "wiped_no_stop")
HEIGHT_BINS = (("bottom", 0.0, 0.047), ("middle", 0.047, 0.061), ("top", 0.061, np.inf))
PEEL_OUTCOMES = ("no_grasp", "no_stroke", "nothing_peeled", "peeled_some", "peeled_half")
PEEL_HEIGHT_BINS = (("bottom", 0.0, 0.0765), ("middle", 0.0765, 0.1015), ("top", 0.1015, np.inf))
TASKS = ("wipe", "wipe_general", "peel")
STROKE_PARTS = ("peel", "light", "slow", "gouge", "off_line")  # foarjax.sim.tasks.peel.STROKE_PARTS


def outcome_classes(per_episode: dict) -> np.ndarray:
    """(E,) index into OUTCOMES of each episode, from the per-episode wipe metrics."""
    grasp = np.asarray(per_episode["asr_grasp"]) > 0.5
    wiped = np.asarray(per_episode["asr_wipe"]) > 0.5
    stop = np.asarray(per_episode["protective_stop"]) > 0.5
    return np.select([~grasp & stop, ~grasp, ~wiped, stop], [0, 1, 2, 3], default=4)


def grasp_height_bins(per_episode: dict, diagnostics: dict) -> list[dict]:
    """One row per grasp-height bin (HEIGHT_BINS) of the episodes whose grasp closed."""
    heights = _heights(diagnostics)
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


def _heights(diagnostics: dict) -> np.ndarray:
    return np.array([np.nan if h is None else h for h in diagnostics["grasp_height"]], np.float64)


def stroke_seconds(diagnostics: dict) -> dict:
    """{part: (E,) seconds} of a peel evaluation's ``<part>_s`` diagnostics: STROKE_PARTS' first, in their
    order (metrics.json may hold them sorted), then any others."""
    names = [k[:-2] for k in diagnostics if k.endswith("_s")]
    names = [p for p in STROKE_PARTS if p in names] + [p for p in names if p not in STROKE_PARTS]
    return {p: np.array([0.0 if v is None else v for v in diagnostics[p + "_s"]], np.float64) for p in names}


def peel_outcome_classes(per_episode: dict, parts: dict) -> np.ndarray:
    """(E,) index into PEEL_OUTCOMES of each episode, from the per-episode peel metrics and stroke seconds."""
    grasp = np.asarray(per_episode["asr_grasp"]) > 0.5
    peeled = np.asarray(per_episode["peeled_fraction"], np.float64)
    pressed = sum(parts.values()) if parts else np.zeros_like(peeled)
    return np.select([~grasp, pressed < 0.1, peeled <= 0.0, peeled < 0.5], [0, 1, 2, 3], default=4)


def _peel_row(name: str, inside: np.ndarray, per_episode: dict, parts: dict, heights=None) -> dict:
    n = int(inside.sum())
    mean = lambda values: float(np.mean(np.asarray(values, np.float64)[inside])) if n else float("nan")
    row = {"bin": name, "episodes": n, "peeled_fraction": mean(per_episode["peeled_fraction"]),
           "gouged_fraction": mean(per_episode["gouged_fraction"]), "score": mean(per_episode["score"]),
           "max_blade_force": mean(per_episode["max_blade_force"]),
           "seconds": {part: mean(values) for part, values in parts.items()}}
    if heights is not None:
        row["height_median_mm"] = float(np.median(heights[inside]) * 1e3) if n else float("nan")
    return row


def peel_breakdown(result: dict) -> dict:
    """As ``breakdown`` for a peel evaluation: outcomes with their stroke seconds, and grasp-height bins."""
    per_episode = result["per_episode"]
    diagnostics = result.get("per_episode_diagnostics") or {}
    parts = stroke_seconds(diagnostics)
    classes = peel_outcome_classes(per_episode, parts)
    out = {"checkpoint": result.get("checkpoint"), "policy": result.get("policy"), "task": "peel",
           "train_step": result.get("train_step"), "episodes": int(classes.size),
           "outcomes": {name: int((classes == i).sum()) for i, name in enumerate(PEEL_OUTCOMES)},
           "by_outcome": [_peel_row(name, classes == i, per_episode, parts) for i, name in enumerate(PEEL_OUTCOMES)],
           "grasp_height": None}
    if "grasp_height" in diagnostics:
        heights = _heights(diagnostics)
        lifted = np.asarray(per_episode["asr_grasp"]) > 0.5
        out["grasp_height"] = [_peel_row(name, lifted & np.isfinite(heights) & (heights >= low) & (heights < high),
                                         per_episode, parts, heights) for name, low, high in PEEL_HEIGHT_BINS]
    return out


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


def format_peel_markdown(name: str, b: dict) -> str:
    n = b["episodes"]
    parts = list(b["by_outcome"][0]["seconds"]) if b["by_outcome"] else []
    head = "| {} | episodes | peeled | gouged | score | max blade force | " + " | ".join(f"{p} s" for p in parts) + " |"
    rule = "|---" * (6 + len(parts)) + "|"

    def cells(r):
        return (f"| {r['bin']} | {r['episodes']} | {r['peeled_fraction']:.3f} | {r['gouged_fraction']:.3f} | "
                f"{r['score']:.3f} | {r['max_blade_force']:.1f} N | " + " | ".join(f"{r['seconds'][p]:.2f}" for p in parts)
                + " |")
    lines = [f"### {name}: {b['policy']} step {b['train_step']}, {n} episodes", "", head.format("outcome"), rule]
    lines += [cells(r) for r in b["by_outcome"]]
    if b["grasp_height"] is not None:
        lines += ["", head.format("grasp height (lifted)"), rule] + [cells(r) for r in b["grasp_height"]]
    return "\n".join(lines)


def format_markdown(name: str, b: dict) -> str:
    if b.get("task") == "peel":
        return format_peel_markdown(name, b)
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
            if result.get("task") not in TASKS:
                raise ValueError(f"task {result.get('task')!r}, this breakdown is for {', '.join(TASKS)}")
            results[path] = peel_breakdown(result) if result["task"] == "peel" else breakdown(result)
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
