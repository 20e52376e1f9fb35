"""``python -m foarjax.openloop``: how close a trained policy's chunks come to demonstrated ones, no simulator.

    python -m foarjax.openloop --ckpt runs/wipe-foar-...                 # its training demonstrations
    python -m foarjax.demos --task wipe --num 10 --seed 1000 --out data/wipe_heldout
    python -m foarjax.openloop --ckpt runs/wipe-foar-... --data data/wipe_heldout --frames 1024 --batch 128

For ``--frames`` dataset steps spread evenly over the demonstrations (each episode's last step left out,
as in training) it builds the observation exactly as training does, without augmentation. It samples
one chunk per step (20 DDIM steps, seeded) and compares it with the demonstrated chunk in the camera
frame:
  - position error (mm): of the first action and averaged over the chunk; and the first action's signed
    height error in the world frame (mm, predicted minus demonstrated: negative = too low), whose mean is
    the policy's vertical bias (a grasp or a press that comes down too low shows here);
  - rotation error (deg): the angle between the predicted and demonstrated orientations, averaged;
  - gripper-width error (mm), averaged;
  - for policies with a learned contact predictor: φ against the future-contact label (accuracy at
    φ >= 0.5 and binary cross-entropy).
Every error is also given per phase of the expert. A policy whose chunks are far from the demonstrations
here will not do the task closed loop; small errors are necessary, not sufficient. Writes
``openloop.json`` (atomically) and prints a table. Library: ``foarjax.evaluation.open_loop`` (``open_loop_errors``, ``chunk_errors``).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from foarjax import _xla_env


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m foarjax.openloop",
                                     description="Open-loop chunk errors of a trained policy on demonstrations.")
    parser.add_argument("--ckpt", default=None, help="run folder, its checkpoints/ or one ckpt_<step> folder "
                        "(default: the run named in runs/LATEST)")
    parser.add_argument("--data", default=None, help="dataset of the same task (default: the run's training data)")
    parser.add_argument("--frames", type=int, default=256, help="dataset steps to evaluate (default 256)")
    parser.add_argument("--batch", type=int, default=32, help="steps per jitted batch (default 32)")
    parser.add_argument("--seed", type=int, default=0, help="sampler noise seed (default 0)")
    parser.add_argument("--out", default=None, help="output JSON (default <run>/openloop.json)")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.batch < 1:
        parser.error(f"--frames and --batch must be >= 1, got {args.frames} and {args.batch}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    _xla_env.enable_compilation_cache()
    from foarjax.runs import artifacts
    from foarjax.common.atomic_io import write_json_atomic
    from foarjax.data import DatasetError, open_dataset
    from foarjax.evaluation.open_loop import format_table, open_loop_errors, summarize

    try:
        ckpt = args.ckpt or artifacts.latest_run()
        trained = artifacts.load_trained_policy(ckpt)
        data_dir = args.data or trained.config["dataset"]["path"]
        dataset = open_dataset(data_dir, expected_task=trained.task)
    except (ValueError, DatasetError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    per_frame = open_loop_errors(trained, dataset, frames=args.frames, batch=args.batch, seed=args.seed)
    summary = summarize(per_frame)
    same = os.path.abspath(data_dir) == trained.config["dataset"].get("path")
    result = {"policy": trained.policy.name, "task": trained.task, "train_step": int(trained.step),
              "checkpoint": trained.checkpoint, "dataset": os.path.abspath(data_dir), "training_dataset": same,
              "seed": args.seed, **summary,
              "per_frame": {k: np.asarray(v).tolist() for k, v in per_frame.items()}}
    out = args.out or os.path.join(artifacts.run_folder_of(ckpt), "openloop.json")
    write_json_atomic(out, result)
    which = "its training demonstrations" if same else "other demonstrations"
    print(f"{trained.policy.name} on {trained.task}, step {trained.step}, {summary['all']['frames']} steps of {which}")
    print(format_table(summary))
    print(f"wrote {out}")
    note = artifacts.short_run_note(int(trained.step), "position errors of many centimetres")
    if note:
        print(note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
