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
``openloop.json`` (atomically) and prints a table. Library: ``open_loop_errors``, ``chunk_errors``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

from foarjax import _xla_env

ERROR_NAMES = ("pos_first_mm", "pos_mean_mm", "rot_mean_deg", "width_mean_mm", "height_first_mm")


def chunk_errors(pred, true, up=None) -> dict:
    """Errors of predicted chunks (B, T_a, 10) against demonstrated ones, both camera frame, m and 6-D
    rotation: {"pos_first_mm", "pos_mean_mm", "rot_mean_deg", "width_mean_mm"}, each (B,) float32; with
    ``up`` (B, 3), the world's up axis in the camera frame, also "height_first_mm" (signed)."""
    import jax.numpy as jnp

    from foarjax.geometry import rotation_6d_to_matrix

    pos = jnp.linalg.norm(pred[..., :3] - true[..., :3], axis=-1) * 1e3  # (B, T_a) mm
    relative = jnp.swapaxes(rotation_6d_to_matrix(pred[..., 3:9]), -1, -2) @ rotation_6d_to_matrix(true[..., 3:9])
    cos = (jnp.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    angle = jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))
    width = jnp.abs(pred[..., 9] - true[..., 9]) * 1e3
    out = {"pos_first_mm": pos[:, 0], "pos_mean_mm": pos.mean(axis=1), "rot_mean_deg": angle.mean(axis=1),
           "width_mean_mm": width.mean(axis=1)}
    if up is not None:
        out["height_first_mm"] = jnp.sum((pred[:, 0, :3] - true[:, 0, :3]) * up, axis=-1) * 1e3
    return out


def evaluation_pipeline(pipeline_cfg):
    """The training pipeline with augmentation off (observations as the policy sees them closed loop)."""
    aug = dataclasses.replace(pipeline_cfg.augment, spatial=False, color=False)
    return dataclasses.replace(pipeline_cfg, augment=aug)


def spread_frames(valid_frames: np.ndarray, count: int) -> np.ndarray:
    """``count`` (at most all) of the valid global step indices, evenly spaced, in dataset order."""
    valid = np.asarray(valid_frames)
    if valid.size == 0:
        raise ValueError("the dataset has no step with a following step to learn from")
    count = min(count, valid.size)
    return valid[np.unique(np.round(np.linspace(0, valid.size - 1, count)).astype(np.int64))]


def open_loop_errors(trained, dataset, *, frames: int = 256, batch: int = 32, seed: int = 0) -> dict:
    """Per-frame errors of ``trained`` (``run_artifacts.TrainedPolicy``) on an open ``dataset`` of its task.

    -> {"frame_index": (K,), "phase": (K,), every ``ERROR_NAMES`` entry (K,), and with a learned predictor
    "phi" and "contact" (K,)}, numpy. Frames go through one jitted program in batches of ``batch``
    (the last batch padded with repeats of its last frame, dropped from the result).
    """
    import jax
    import jax.numpy as jnp

    from foarjax.data import load_to_device
    from foarjax.data.normalize import unnormalize_actions
    from foarjax.data.pipeline import make_batch_sampler
    from foarjax.policy.validate import has_learned_predictor

    if frames < 1 or batch < 1:
        raise ValueError(f"frames and batch must be >= 1, got {frames} and {batch}")
    from foarjax.train_inputs import LOOP_FIELDS, STATE_LOOP_FIELDS

    wanted = STATE_LOOP_FIELDS if trained.pipeline_cfg.obs == "state" else LOOP_FIELDS
    fields = [f for f in dataset.fields if f in wanted]
    sampler = make_batch_sampler(load_to_device(dataset, fields), evaluation_pipeline(trained.pipeline_cfg),
                                 trained.norm_stats)
    chosen = spread_frames(jax.device_get(sampler.valid_frames), frames)
    sample = trained.policy.sample_fn(trained.policy_cfg)
    norm = trained.norm_stats

    @jax.jit
    def sample_and_compare(params, state, obs, up, key):
        phi, chunk = sample(params, state, {k: v for k, v in obs.items() if k not in ("action", "contact")}, key)
        errors = chunk_errors(unnormalize_actions(chunk, norm), unnormalize_actions(obs["action"], norm), up)
        return dict(errors, phi=phi, contact=obs["contact"])

    def one_batch(frame_index, up, key):
        # the sampler's own jitted gather (the dataset is its argument, not a constant of this program);
        # with augmentation off its key is unused
        obs, _ = sampler.gather(jax.random.PRNGKey(0), frame_index)
        return jax.device_get(sample_and_compare(trained.params, trained.model_state, obs, up, key))

    padded = np.concatenate([chosen, np.repeat(chosen[-1:], (-chosen.size) % batch)])
    # world z in each frame's camera frame: row 2 of its episode's camera-to-world rotation
    episode = np.searchsorted(np.asarray(dataset.episode_ends), padded, side="right")
    up = np.asarray(dataset["cam_to_world"], np.float32)[episode, 2, :3]
    keys = jax.random.split(jax.random.PRNGKey(seed), padded.size // batch)
    parts = [one_batch(jnp.asarray(padded[i:i + batch]), jnp.asarray(up[i:i + batch]), keys[i // batch])
             for i in range(0, padded.size, batch)]
    out = {name: np.concatenate([p[name] for p in parts])[:chosen.size] for name in parts[0]}
    if not has_learned_predictor(trained.policy_cfg):
        out.pop("phi"), out.pop("contact")
    out["frame_index"] = chosen
    phase = dataset["phase"] if "phase" in dataset.fields else None
    out["phase"] = np.asarray(phase[chosen]) if phase is not None else np.zeros(chosen.size, np.int32)
    return out


def summarize(per_frame: dict) -> dict:
    """Aggregates of ``open_loop_errors``: mean / median / 90th percentile of every error, overall and per
    expert phase, and the predictor's accuracy and BCE where present."""
    def stats(mask):
        row = {"frames": int(mask.sum())}
        for name in ERROR_NAMES:
            values = per_frame[name][mask]
            row[name] = {"mean": float(values.mean()), "median": float(np.median(values)),
                         "p90": float(np.percentile(values, 90))}
        if "phi" in per_frame:
            phi = np.clip(per_frame["phi"][mask].astype(np.float64), 1e-7, 1 - 1e-7)
            label = per_frame["contact"][mask] > 0.5
            row["contact_accuracy"] = float(np.mean((phi >= 0.5) == label))
            row["contact_bce"] = float(-np.mean(np.where(label, np.log(phi), np.log1p(-phi))))
            row["contact_positive_fraction"] = float(label.mean())
        return row

    everything = np.ones(per_frame["frame_index"].size, bool)
    phases = {str(int(p)): stats(per_frame["phase"] == p) for p in np.unique(per_frame["phase"])}
    return {"all": stats(everything), "by_phase": phases}


def format_table(summary: dict) -> str:
    rows = [("all", summary["all"])] + [(f"phase {p}", row) for p, row in summary["by_phase"].items()]
    has_contact = "contact_accuracy" in summary["all"]
    head = f"{'frames':<10s}{'n':>6s}{'pos0 mm':>10s}{'pos mm':>10s}{'rot deg':>10s}{'width mm':>10s}{'dz0 mm':>9s}"
    lines = [head + (f"{'φ acc':>8s}{'BCE':>8s}" if has_contact else "")]
    for name, row in rows:
        line = (f"{name:<10s}{row['frames']:>6d}{row['pos_first_mm']['mean']:>10.1f}{row['pos_mean_mm']['mean']:>10.1f}"
                f"{row['rot_mean_deg']['mean']:>10.1f}{row['width_mean_mm']['mean']:>10.1f}"
                f"{row['height_first_mm']['mean']:>+9.1f}")
        if has_contact:
            line += f"{row['contact_accuracy']:>8.2f}{row['contact_bce']:>8.3f}"
        lines.append(line)
    return "\n".join(lines) + ("\n(means; dz0: the first action's signed world-height error, its mean the bias; "
                               "openloop.json also has medians and 90th percentiles)")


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
    from foarjax import run_artifacts as artifacts
    from foarjax.atomic_io import write_json_atomic
    from foarjax.data import DatasetError, open_dataset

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
    return 0


if __name__ == "__main__":
    sys.exit(main())
