"""Plot one wipe expert episode's wrist F/T as the policy sees it: bias, noise, gripper + tool load,
contact spikes, and the future-contact labels derived from it.

    python experiments/ft_realism.py --seed 0 --out ft_realism.png    # a CPU: a few minutes (compile)

Writes the figure (and ``<out>.json`` with per-phase statistics of |F| and |tau|, and the future-contact
labels of ``--label-episodes`` expert episodes, seeds seed, seed+1, ..., from the raw and the tared reading).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax.numpy as jnp
import numpy as np

from foarjax.common.atomic_io import save_figure_atomic, write_json_atomic
from foarjax.data.labels import contact_mask, frame_ft_indices, static_load
from foarjax.data.pipeline import PipelineConfig, contact_labels
from foarjax.sim import make
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds
from foarjax.sim.scene import CONTROL_DT, FT_PER_CONTROL

PHASES = ("approach/grasp", "contact work", "put down", "done")


def phase_statistics(ft: np.ndarray, ft_phase: np.ndarray) -> dict:
    """Mean and std of |F| (N) and |tau| (N m) per expert phase."""
    force, torque = np.linalg.norm(ft[:, :3], axis=1), np.linalg.norm(ft[:, 3:], axis=1)
    stats = {}
    for pid, name in enumerate(PHASES):
        sel = ft_phase == pid
        if sel.any():
            stats[name] = {"samples": int(sel.sum()), "force_mean": float(force[sel].mean()),
                           "force_std": float(force[sel].std()), "torque_mean": float(torque[sel].mean()),
                           "torque_std": float(torque[sel].std())}
    return stats


def _label_config(thresholds: dict, tare: bool, tare_s: float) -> PipelineConfig:
    """The training label rule (``pipeline.contact_labels``) with these thresholds and tare."""
    return dataclasses.replace(PipelineConfig(), contact_force_threshold=thresholds["force_threshold"],
                               contact_torque_threshold=thresholds["torque_threshold"], contact_tare=tare,
                               contact_tare_s=tare_s)


def label_statistics(episodes: list[tuple[np.ndarray, np.ndarray, np.ndarray]], *, tare_s: float,
                     thresholds: dict) -> dict:
    """Raw vs tared future-contact labels over episodes of (ft (T_ft, 6), ft_time (T_ft,), phase (T,)):
    the labelled fraction of steps, the episodes labelled contact at every step, and the labelled
    fraction of approach steps more than 2 s (20 steps) before the first contact-work step."""
    out = {}
    for name, tare in (("raw", False), ("tared", True)):
        cfg = _label_config(thresholds, tare, tare_s)
        labelled = steps = all_contact = early_labelled = early_steps = 0
        for ft, ft_time, phase in episodes:
            index = frame_ft_indices(ft_time, np.arange(len(phase), dtype=np.float32) * CONTROL_DT)
            labels = np.asarray(contact_labels(cfg, jnp.asarray(ft, jnp.float32), index))
            labelled, steps, all_contact = labelled + labels.sum(), steps + len(labels), all_contact + labels.all()
            first_work = int(np.argmax(phase == 1)) if (phase == 1).any() else len(phase)
            early = np.arange(len(phase)) < first_work - 20
            early_labelled, early_steps = early_labelled + labels[early].sum(), early_steps + early.sum()
        out[name] = {"label_fraction": float(labelled / steps), "episodes_all_contact": int(all_contact),
                     "approach_label_fraction": float(early_labelled / max(early_steps, 1))}
    out["episodes"] = len(episodes)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force-threshold", type=float, default=8.0)
    parser.add_argument("--torque-threshold", type=float, default=5.0)
    parser.add_argument("--raw-labels", action="store_true",
                        help="thresholds on the raw reading (default: tared like training, PipelineConfig.contact_tare)")
    parser.add_argument("--label-episodes", type=int, default=20,
                        help="expert episodes (seeds seed, seed+1, ...) for the raw vs tared label statistics")
    parser.add_argument("--out", default="ft_realism.png")
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = make("wipe")
    seeds = [args.seed + i for i in range(max(args.label_episodes, 1))]
    episode = collect_expert_episodes(task, keys_from_seeds(seeds), render=False, seeds=seeds)
    lengths = [int(n) for n in np.asarray(episode["length"])]
    length = lengths[0]
    ft = np.asarray(episode["ft"][0, :length * FT_PER_CONTROL], np.float64)
    ft_time = np.asarray(episode["ft_time"][0, :length * FT_PER_CONTROL])
    phase = np.asarray(episode["phase"][0, :length])
    frame_time = np.arange(length) * CONTROL_DT
    thresholds = dict(force_threshold=args.force_threshold, torque_threshold=args.torque_threshold)
    tare = not args.raw_labels and PipelineConfig().contact_tare
    tare_s = PipelineConfig().contact_tare_s
    labels = np.asarray(contact_labels(_label_config(thresholds, tare, tare_s), jnp.asarray(ft, jnp.float32),
                                       frame_ft_indices(ft_time, frame_time)))
    # What the thresholds see: the reading minus the episode's first tare_s mean (bias + gripper weight).
    judged = ft - np.asarray(static_load(jnp.asarray(ft, jnp.float32), static_window_s=tare_s)) if tare else ft
    exceeds = np.asarray(contact_mask(jnp.asarray(judged), **thresholds))
    ft_phase = np.repeat(phase, FT_PER_CONTROL)

    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for i, name in enumerate(("Fx", "Fy", "Fz")):
        axes[0].plot(ft_time, ft[:, i], lw=0.7, label=name)
    axes[0].plot(ft_time, np.linalg.norm(ft[:, :3], axis=1), "k", lw=0.9, label="|F|")
    if tare:
        axes[0].plot(ft_time, np.linalg.norm(judged[:, :3], axis=1), color="0.5", ls="--", lw=0.9, label="|F| tared")
    axes[0].axhline(args.force_threshold, color="r", ls="--", lw=0.8,
                    label="threshold (on |F| tared)" if tare else "threshold")
    axes[0].set_ylabel("force (N), sensor frame")
    for i, name in enumerate(("Tx", "Ty", "Tz")):
        axes[1].plot(ft_time, ft[:, 3 + i], lw=0.7, label=name)
    axes[1].plot(ft_time, np.linalg.norm(ft[:, 3:], axis=1), "k", lw=0.9, label="|tau|")
    axes[1].set_ylabel("torque (N m)")
    axes[2].step(frame_time, phase, where="post", label="expert phase")
    axes[2].fill_between(ft_time, 0, exceeds * 3.2, color="r", alpha=0.2, step="post", label="|F| or |tau| over threshold")
    axes[2].step(frame_time, labels * 3.5, where="post", color="g", label="future-contact label (x3.5)")
    axes[2].set_yticks(range(4), PHASES)
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    fig.suptitle(f"wipe expert, seed {args.seed}: raw wrist F/T (bias + noise + load), score "
                 f"{float(episode['score'][0]):.2f}")
    fig.tight_layout()
    save_figure_atomic(fig, args.out, dpi=120)

    stats = {"seed": args.seed, "length": length, "score": float(episode["score"][0]),
             "contact_label_fraction": float(labels.mean()), "labels_tared": bool(tare),
             "phases": phase_statistics(ft, ft_phase),
             "labels_over_seeds": label_statistics(
                 [(np.asarray(episode["ft"][i, :n * FT_PER_CONTROL], np.float64),
                   np.asarray(episode["ft_time"][i, :n * FT_PER_CONTROL]), np.asarray(episode["phase"][i, :n]))
                  for i, n in enumerate(lengths)], tare_s=tare_s, thresholds=thresholds)}
    write_json_atomic(os.path.splitext(args.out)[0] + ".json", stats, indent=2)
    print(json.dumps(stats, indent=2))


if __name__ == "__main__":
    main()
