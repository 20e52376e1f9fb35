"""Open-loop chunk errors: a trained policy's chunks against demonstrated ones on dataset steps, no simulator
(``python -m foarjax.openloop`` prints and writes them; its docstring says what each error means)."""

from __future__ import annotations

import dataclasses

import numpy as np

ERROR_NAMES = ("pos_first_mm", "pos_mean_mm", "rot_mean_deg", "width_mean_mm", "height_first_mm")


def chunk_errors(pred, true, up=None) -> dict:
    """Errors of predicted chunks (B, T_a, 10) against demonstrated ones, both camera frame, m and 6-D
    rotation: {"pos_first_mm", "pos_mean_mm", "rot_mean_deg", "width_mean_mm"}, each (B,) float32; with
    ``up`` (B, 3), the world's up axis in the camera frame, also "height_first_mm" (signed)."""
    import jax.numpy as jnp

    from foarjax.common.geometry import rotation_6d_to_matrix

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
    aug = dataclasses.replace(pipeline_cfg.augment, spatial=False, color=False, state_translation=0.0,
                              state_yaw_deg=0.0)
    return dataclasses.replace(pipeline_cfg, augment=aug)


def frame_sampler(trained, dataset):
    """The batch sampler over an open ``dataset`` that feeds ``trained`` its observations as in the closed
    loop: the fields its observation mode reads (``LOOP_FIELDS`` or ``STATE_LOOP_FIELDS``), augmentation off."""
    from foarjax.data import load_to_device
    from foarjax.data.pipeline import make_batch_sampler
    from foarjax.training.inputs import loop_fields

    return make_batch_sampler(load_to_device(dataset, loop_fields(trained.pipeline_cfg.obs, dataset.fields)),
                              evaluation_pipeline(trained.pipeline_cfg), trained.norm_stats)


def world_up(dataset, frames: np.ndarray) -> np.ndarray:
    """(K, 3) float32: the world's up axis in the camera frame of each global step in ``frames`` (row 2 of
    its episode's camera-to-world rotation)."""
    episode = np.searchsorted(np.asarray(dataset.episode_ends), frames, side="right")
    return np.asarray(dataset["cam_to_world"], np.float32)[episode, 2, :3]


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

    from foarjax.data.normalize import unnormalize_actions
    from foarjax.policy.validate import has_learned_predictor

    if frames < 1 or batch < 1:
        raise ValueError(f"frames and batch must be >= 1, got {frames} and {batch}")
    sampler = frame_sampler(trained, dataset)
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
    up = world_up(dataset, padded)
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
