"""What a training run reports: metric lines and the loss plot, warnings about the first batch and the
learning-rate schedule, the tally of sparse-encoder overflows over all steps, and the end-of-run summary
table (used by ``foarjax.training.loop``)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.atomic_io import new_figure, save_figure_atomic
from foarjax.policy import PolicyConfig


def read_metrics(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_losses(metrics_path: str, out_path: str) -> None:
    """PNG of loss, action loss and BCE (log scale) and the learning rate over steps."""
    rows = read_metrics(metrics_path)
    steps = [r["step"] for r in rows]
    fig, ax = new_figure(figsize=(7, 4))
    for key in ("loss", "action_loss", "bce"):
        if rows and key in rows[0] and any(r[key] > 0 for r in rows):
            ax.plot(steps, [r[key] for r in rows], label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(loc="upper left")
    if rows and "lr" in rows[0]:
        twin = ax.twinx()
        twin.plot(steps, [r["lr"] for r in rows], "k:", lw=1, label="lr")
        twin.set_ylabel("learning rate")
    fig.tight_layout()
    save_figure_atomic(fig, out_path)


def check_sparse_capacity(policy_cfg: PolicyConfig, batch: dict, log=print) -> list[str]:
    """Occupied sites of the batch's clouds at every sparse-encoder level against the static capacities.
    Logs and returns one warning line per overflowing level (it is thinned: the encoder sees a sparser
    scene than the capacity was meant for); [] when everything fits or the policy reads no point cloud."""
    from foarjax.nn.sparse import capacity_overflows, sparse_site_counts
    from foarjax.policy.validate import required_obs_keys

    if "cloud_xyz" not in required_obs_keys(policy_cfg):
        return []
    encoder = policy_cfg.point_encoder
    counts = jax.jit(lambda xyz, mask: sparse_site_counts(encoder, xyz, mask))(batch["cloud_xyz"], batch["cloud_mask"])
    lines = capacity_overflows(jax.device_get(counts))
    for line in lines:
        log(f"WARNING: sparse encoder capacity overflow, {line}: the level is thinned to fit, so the policy "
            "sees a sparser scene; crop the cloud tighter (pipeline.crop_min/crop_max) or raise "
            "policy.point_encoder.capacity")
    return lines


_TALLY_LEVELS = 16  # bits of ``sparse_overflow_levels`` a tally keeps (an encoder has len(planes) + 2 levels)


@jax.jit
def _add_overflow(tally: jax.Array, bits: jax.Array) -> jax.Array:
    bits = bits.astype(jnp.int32)
    per_level = (bits >> jnp.arange(_TALLY_LEVELS, dtype=jnp.int32)) & 1
    return tally + jnp.concatenate([jnp.ones((1,), jnp.int32), (bits > 0)[None].astype(jnp.int32), per_level])


def tally_sparse_overflow(tally, metrics: dict):
    """Add one step's ``sparse_overflow_levels`` (``foarjax.training.step.sparse_overflow_metrics``) to a
    tally kept on the device: (2 + 16,) int32 [steps tallied, steps with an overflow, steps per level...];
    start from None. One small asynchronous dispatch per step, no host round trip; metrics without the
    key (a policy that reads no cloud) leave the tally as it is."""
    if "sparse_overflow_levels" not in metrics:
        return tally
    if tally is None:
        tally = jnp.zeros((2 + _TALLY_LEVELS,), jnp.int32)
    return _add_overflow(tally, metrics["sparse_overflow_levels"])


def sparse_overflow_summary(policy_cfg: PolicyConfig, tally) -> str | None:
    """The end-of-training line of a ``tally_sparse_overflow`` tally: in how many of the steps some cloud
    overflowed the sparse encoder's capacity, and at which levels; None when none did (or no tally)."""
    if tally is None:
        return None
    counts = np.asarray(jax.device_get(tally))
    if counts[1] == 0:
        return None
    strides = policy_cfg.point_encoder.strides
    levels = ", ".join(f"stride {s} in {int(counts[2 + i])}" for i, s in enumerate(strides) if counts[2 + i])
    return (f"sparse encoder capacity overflow in {int(counts[1])} of {int(counts[0])} steps ({levels}): "
            "those batches' clouds were thinned to fit; crop the cloud tighter (pipeline.crop_min/crop_max) or "
            "raise policy.point_encoder.capacity")


def check_empty_clouds(policy_cfg: PolicyConfig, batch: dict, log=print) -> list[str]:
    """One warning line if some of the batch's clouds have no point left after cropping (the policy then sees
    only padding; usually the workspace box does not match the camera or the scene), else []."""
    from foarjax.policy.validate import required_obs_keys

    if "cloud_mask" not in required_obs_keys(policy_cfg):
        return []
    points = np.asarray(jax.device_get(jnp.sum(batch["cloud_mask"], axis=1)))
    if not np.any(points == 0):
        return []
    line = (f"{int(np.sum(points == 0))} of {points.size} clouds are empty after cropping (mean "
            f"{points.mean():.0f} points per cloud)")
    log(f"WARNING: {line}; check pipeline.crop_min/crop_max (world frame by default: the tabletop workspace "
        "of docs/decisions/data_pipeline.md) against your camera and scene")
    return [line]


def schedule_forecast_note(step: int, steps_per_s: float, seconds_left: float, total_steps: int) -> str | None:
    """A warning, early in a time-limited run, when the steps that fit the time left (at the measured rate)
    fall short of the learning-rate schedule's length, so the cosine decay would not happen; else None."""
    reachable = step + max(int(steps_per_s * seconds_left), 0)
    if reachable >= 0.9 * total_steps:
        return None
    return (f"note: at {steps_per_s:.1f} steps/s about {reachable} steps fit the time limit, but the "
            f"learning-rate schedule (warm-up + cosine) runs over {total_steps} steps and would barely decay; "
            f"pass --steps {reachable} (or a longer --time-limit) for a schedule that finishes")


def summary_table(summary: dict) -> str:
    final = summary["final"]
    steps = f"{summary['first_step']} -> {summary['steps']}"
    if summary.get("planned_steps", summary["steps"]) != summary["steps"]:
        steps += f" (of {summary['planned_steps']}: time limit"
        if "schedule_done" in summary:
            steps += f"; lr schedule {100 * summary['schedule_done']:.0f} % done"
        steps += ")"
    rows = [("run", summary["run_dir"]), ("steps", steps),
            ("final loss", f"{final.get('loss', float('nan')):.4f}"),
            ("samples/s", f"{final.get('samples_per_s', float('nan')):.1f} (last log window)"),
            ("setup (s)", f"{summary['setup_s']:.1f}"), ("total (s)", f"{summary['total_s']:.1f}"),
            ("devices", f"{summary['devices']} x {summary['device']}"), ("dataset", summary["dataset"])]
    phases = summary.get("phases_s") or {}
    if phases:
        rows.insert(5, ("setup parts (s)", ", ".join(f"{k[:-2]} {v:.1f}" for k, v in phases.items()
                                                     if k != "first_step_s")))
    if "first_step_s" in phases:
        rows.insert(6, ("first step (s)", f"{phases['first_step_s']:.1f} (compilation included)"))
    if summary.get("fit"):
        fit = summary["fit"]
        text = f"{fit['steps']} steps for {fit['seconds_left']:.0f} s at {fit['steps_per_s']:.1f} steps/s (trial)"
        if summary.get("refit"):
            refit = summary["refit"]
            text += (f"; at step {refit['at_step']} refitted to {refit['steps']} steps at "
                     f"{refit['steps_per_s']:.1f} steps/s (the loop's own)")
        rows.insert(2, ("fitted schedule", text))
    if summary.get("sparse_overflow"):
        rows.append(("sparse overflow", summary["sparse_overflow"]))
    if summary.get("steady_samples_per_s"):
        rows.insert(4, ("steady samples/s", f"{summary['steady_samples_per_s']:.1f} (after the first step)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
