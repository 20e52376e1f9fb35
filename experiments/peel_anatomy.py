"""Where a `peel` policy's stroke goes wrong, step by step: while the wrist feels the blade press (tared force
above --press-force N with the TCP over the cucumber's length), does the commanded target move along the
cucumber, and does the TCP follow it? And how far below the TCP is the target (the arm's 3 000 N/m turns
each millimetre into 3 N)?

    python experiments/peel_anatomy.py --ckpt exports/peel/foar-state-ft-cn2 --episodes 64 --reactive on \
        --inference-every 4 --out peel_anatomy.json

The episodes are those of `python -m foarjax.rollout --episodes E --seed S` (the same keys, the same
evaluation code). Each pressing control step (0.1 s) is ``moving`` (target and TCP both move along the
cucumber at 1 cm/s or more, the speed a cell needs to peel), ``target_still`` (the commanded target moves
slower: the policy holds the blade where it is) or ``tcp_stuck`` (the target moves, the TCP does not: the
blade is held back). Prints a markdown table, per outcome (nothing peeled, some, at least half), and writes
everything as JSON (atomically).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
from policy_episodes import add_eval_arguments, run_episodes  # noqa: E402

MOTIONS = ("moving", "target_still", "tcp_stuck")


def axial(points: np.ndarray, origin: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(E, T) coordinate of ``points`` (E, T, 3) along each episode's ``axis`` (E, 3) from ``origin`` (E, 3)."""
    return np.einsum("etk,ek->et", points - origin[:, None], axis)


def stroke_motion(target_along: np.ndarray, tcp_along: np.ndarray, pressing: np.ndarray, min_speed: float = 0.01,
                  dt: float = 0.1) -> dict:
    """{motion: (E,) seconds} over the pressing steps (``pressing`` (E, T) bool; step 0 never counts) of how the
    target's and the TCP's coordinates along the cucumber (E, T) moved since the step before (MOTIONS)."""
    step = min_speed * dt
    target_moves = np.abs(np.diff(target_along, axis=1)) >= step
    tcp_moves = np.abs(np.diff(tcp_along, axis=1)) >= step
    press = np.asarray(pressing)[:, 1:]
    classes = {"moving": target_moves & tcp_moves, "target_still": ~target_moves,
               "tcp_stuck": target_moves & ~tcp_moves}
    return {name: (press & mask).sum(axis=1) * dt for name, mask in classes.items()}


def by_outcome(peeled: np.ndarray, motion: dict, depth_mm: np.ndarray) -> list[dict]:
    """Rows (nothing peeled, some, at least half) of episodes, mean seconds per motion and the median target
    depth below the TCP while pressing (``depth_mm`` (E,), NaN without a pressing step)."""
    rows = []
    for name, sel in (("nothing_peeled", peeled <= 0.0), ("peeled_some", (peeled > 0.0) & (peeled < 0.5)),
                      ("peeled_half", peeled >= 0.5)):
        n = int(sel.sum())
        finite = sel & np.isfinite(depth_mm)
        rows.append({"outcome": name, "episodes": n,
                     "seconds": {m: float(motion[m][sel].mean()) if n else float("nan") for m in MOTIONS},
                     "target_below_tcp_mm_median": float(np.median(depth_mm[finite])) if finite.any() else None})
    return rows


def format_table(result: dict) -> str:
    lines = [f"### {result['meta']['ckpt']} (step {result['meta']['step']}), {result['meta']['episodes']} episodes", "",
             "| outcome | episodes | " + " | ".join(f"{m} s" for m in MOTIONS) + " | target below the TCP while pressing, median |",
             "|---" * (3 + len(MOTIONS)) + "|"]
    for row in result["by_outcome"]:
        depth = row["target_below_tcp_mm_median"]
        lines.append(f"| {row['outcome']} | {row['episodes']} | " + " | ".join(f"{row['seconds'][m]:.2f}" for m in MOTIONS)
                     + f" | {'–' if depth is None else f'{depth:.1f} mm'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_eval_arguments(parser, "peel")
    parser.add_argument("--press-force", type=float, default=2.0, help="N, tared wrist force of a pressing step")
    parser.add_argument("--out", default="peel_anatomy.json")
    args = parser.parse_args(argv)

    from foarjax.common.atomic_io import write_json_atomic
    from foarjax.common.geometry import rotation_6d_to_matrix
    from foarjax.data.augment import state_part

    run = run_episodes(args, "peel")
    if run is None:
        return 2
    trained, task, cfg, traj, metrics = (run[k] for k in ("trained", "task", "cfg", "trajectory", "metrics"))
    raw, layout = run["reset_state"], run["layout"]
    centre = state_part(raw, layout, "object_pos")[:, :3]  # the cucumber: the first mocap body
    axis = np.asarray(rotation_6d_to_matrix(state_part(raw, layout, "object_rot6d")[:, :6]))[:, :, 0]
    tcp, target = np.asarray(traj["tcp_pos"], np.float64), np.asarray(traj["action"], np.float64)[..., :3]
    tcp_along, target_along = axial(tcp, centre, axis), axial(target, centre, axis)
    half = task.cfg.progress.cucumber_half_length
    pressing = (np.asarray(traj["force_norm"]) > args.press_force) & (np.abs(tcp_along) <= half + 0.02)
    motion = stroke_motion(target_along, tcp_along, pressing)
    depth = np.where(pressing, (tcp[..., 2] - target[..., 2]) * 1e3, np.nan)
    depth_mm = np.array([np.nanmedian(d) if np.isfinite(d).any() else np.nan for d in depth])
    peeled = np.asarray(metrics["peeled_fraction"], np.float64)
    result = {"meta": {"ckpt": args.ckpt, "step": trained.step, "episodes": args.episodes, "seed": args.seed,
                       "reactive": args.reactive, "inference_every": cfg.reactive.inference_every,
                       "press_force_N": args.press_force},
              "aggregate": {k: float(np.mean(v)) for k, v in metrics.items()},
              "by_outcome": by_outcome(peeled, motion, depth_mm),
              "per_episode": {"peeled_fraction": peeled.tolist(), **{m: motion[m].tolist() for m in MOTIONS},
                              "target_below_tcp_mm": [None if np.isnan(x) else float(x) for x in depth_mm]}}
    print(format_table(result))
    write_json_atomic(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
