"""How far may a reach miss the eraser's handle and still grasp it? A measured tolerance map for ``wipe``.

The wiping expert (true grasp knowledge, so everything after the grasp is as in the demonstrations) reaches
for a grasp point displaced by a per-episode error drawn uniformly from the box ``--error`` (half-widths in
m, eraser frame: x along the handle, y across it, z up). For each axis the episodes are binned by that
axis' error and the table gives, per bin, the rates of grasping, of a protective stop before any grasp, and
of full success, with Wilson 95 % intervals. A learned policy's reach errors (``python -m foarjax.openloop``)
can be read against these margins.

    python experiments/grasp_tolerance.py --episodes 512 --batch 128 --out tol.json --plot tol.png
    python experiments/grasp_tolerance.py --episodes 8 --batch 8 --steps 60 --out /tmp/t.json   # CPU smoke

Prints a table, writes JSON (atomically) and, with ``--plot``, a PNG of outcome against the y/z errors.
"""

from __future__ import annotations

import argparse
import sys
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import numpy as np

import foarjax.sim as sim
from foarjax.common.atomic_io import save_figure_atomic, write_json_atomic
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds, make_collector
from foarjax.evaluation.stats import wilson_interval

AXES = ("x along handle", "y across handle", "z up")
OUTCOMES = ("grasp", "stop_before_grasp", "success")


def run_episodes(task_name: str, error: tuple[float, float, float], episodes: int, batch: int,
                 steps: int | None, first_seed: int) -> dict:
    """Per-episode ``grasp_error`` (E, 3) m, ``grasp_kind`` (E,), and the OUTCOMES as bool arrays (E,)."""
    task = sim.make(task_name)
    collector = make_collector(task, render=False, expert_overrides={"reach_error": tuple(error)}, steps=steps)
    seeds = np.arange(first_seed, first_seed + episodes)
    parts = []
    for start in range(0, episodes, batch):
        chunk = seeds[start:start + batch]
        out = collect_expert_episodes(task, keys_from_seeds(chunk), seeds=chunk, collector=collector)
        parts.append({k: np.asarray(out[k]) for k in ("grasp_error", "grasp_kind", "metric_asr_grasp",
                                                       "metric_protective_stop", "metric_success")})
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    grasped = merged["metric_asr_grasp"] > 0.5
    return {"grasp_error": merged["grasp_error"], "grasp_kind": merged["grasp_kind"], "grasp": grasped,
            "stop_before_grasp": (merged["metric_protective_stop"] > 0.5) & ~grasped,
            "success": merged["metric_success"] > 0.5}


def bin_rates(per_episode: dict, error: tuple[float, float, float], bins: int) -> list[dict]:
    """Per axis with a nonzero half-width: ``bins`` equal bins of its signed error, each with OUTCOMES rates."""
    rows = []
    for axis, half in enumerate(error):
        if half <= 0:
            continue
        values = per_episode["grasp_error"][:, axis]
        edges = np.linspace(-half, half, bins + 1)
        which = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, bins - 1)
        for b in range(bins):
            mask = which == b
            row = {"axis": AXES[axis], "low_mm": float(edges[b] * 1e3), "high_mm": float(edges[b + 1] * 1e3),
                   "episodes": int(mask.sum())}
            for name in OUTCOMES:
                hits = int(per_episode[name][mask].sum())
                row[name] = hits / max(int(mask.sum()), 1)
                row[name + "_ci95"] = wilson_interval(hits, int(mask.sum())) if mask.any() else (0.0, 1.0)
            rows.append(row)
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'axis':<17s}{'error mm':>16s}{'n':>6s}{'grasp':>8s}{'stop<grasp':>12s}{'success':>9s}"]
    for r in rows:
        span = f"[{r['low_mm']:+.1f}, {r['high_mm']:+.1f})"
        lines.append(f"{r['axis']:<17s}{span:>16s}{r['episodes']:>6d}{r['grasp']:>8.2f}"
                     f"{r['stop_before_grasp']:>12.2f}{r['success']:>9.2f}")
    return "\n".join(lines)


def plot(path: str, per_episode: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    err = per_episode["grasp_error"] * 1e3
    outcome = np.where(per_episode["success"], 0, np.where(per_episode["grasp"], 1,
                                                           np.where(per_episode["stop_before_grasp"], 2, 3)))
    labels = ("success", "grasped, then failed", "protective stop before grasp", "no grasp, no stop")
    colours = ("tab:green", "tab:olive", "tab:red", "tab:grey")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, (i, j) in zip(axes, ((1, 2), (0, 2))):
        for k in range(4):
            sel = outcome == k
            ax.scatter(err[sel, i], err[sel, j], s=10, c=colours[k], label=f"{labels[k]} ({sel.sum()})")
        ax.set_xlabel(f"reach error, {AXES[i]} (mm)")
        ax.set_ylabel(f"reach error, {AXES[j]} (mm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("wipe: outcome of the expert's grasp against its reach error")
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="wipe", choices=("wipe", "wipe_general"))
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--batch", type=int, default=64, help="episodes per vmapped call")
    parser.add_argument("--error", default="0.02,0.02,0.015", help="half-widths x,y,z in m (eraser frame)")
    parser.add_argument("--bins", type=int, default=6)
    parser.add_argument("--steps", type=int, default=None, help="control steps per episode (default the task's)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="JSON output path")
    parser.add_argument("--plot", default=None, help="PNG output path")
    args = parser.parse_args(argv)
    error = tuple(float(v) for v in args.error.split(","))
    if len(error) != 3 or min(error) < 0:
        parser.error(f"--error needs three non-negative half-widths, got {args.error!r}")
    if args.episodes < 1 or args.batch < 1 or args.bins < 1:
        parser.error("--episodes, --batch and --bins must be >= 1")
    start = time.perf_counter()
    per_episode = run_episodes(args.task, error, args.episodes, args.batch, args.steps, args.first_seed)
    seconds = time.perf_counter() - start
    rows = bin_rates(per_episode, error, args.bins)
    result = {"task": args.task, "episodes": args.episodes, "error_half_widths_m": error, "steps": args.steps,
              "device": str(jax.devices()[0].device_kind), "seconds": round(seconds, 1),
              "overall": {name: float(per_episode[name].mean()) for name in OUTCOMES}, "bins": rows,
              "per_episode": {k: np.asarray(v).tolist() for k, v in per_episode.items()}}
    write_json_atomic(args.out, result)
    print(format_table(rows))
    print("overall: " + ", ".join(f"{k} {v:.3f}" for k, v in result["overall"].items()) +
          f"  ({args.episodes} episodes, {seconds:.0f} s on {result['device']})")
    if args.plot:
        plot(args.plot, per_episode)
        print(f"wrote {args.plot}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
