"""Does a trained policy act on the force it reads? Its chunks on demonstration frames, sampled again with the
F/T window changed and the same DDIM noise, against the unchanged ones.

For each frame of the chosen expert phase (default 1, contact work), the F/T window the policy sees gets
``v`` newtons more pressing force over the whole window ("press +v": the window's force along the world's up
axis moved by ``-v``; while the pad presses on the board the wrist sensor's up component falls by the
pressing force, and the script prints that drop, measured on the dataset, as a check), over its newest
quarter only ("rise +v": the force has just risen; a constant offset of the whole window looks like the
sensor's per-episode bias, which a policy may rightly ignore), or has its force scaled by ``s``. Reported per group of
frames: the mean change of the chunk's world height (mm) at its first, mean and last action, and of φ.
Groups: frames where the demonstrated chunk descends by more than 10 mm ("descending": the expert is
looking for the board) and frames where it stays within 3 mm ("holding": pressing while wiping). A policy
that regulates its force moves up when it reads more force; one that ignores the F/T does not move.

    python experiments/ft_sensitivity.py --ckpt runs/wipe-foar-state-ft --data data/wipe-heldout-ft --out ft_sensitivity.json
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

OFFSETS_N = (-5.0, 5.0, 10.0, 20.0)
SCALES = (0.0, 2.0)
DESCENT_MM, HOLD_MM = 10.0, 3.0


def changed_ft(ft, up, force_scale: float, kind: str, value: float):
    """ft (B, T, 6) normalized camera frame, up (B, 3) world up in the camera frame -> the changed window:
    kind "press": ``value`` N more pressing force in every sample (the force along up lowered by ``value``);
    "rise": the same in the newest ``max(1, T // 4)`` samples only; "scale": the force part multiplied by
    ``value``. Torques are left as they are."""
    if kind == "scale":
        return ft.at[..., :3].multiply(value)
    if kind in ("press", "rise"):
        first = 0 if kind == "press" else ft.shape[1] - max(1, ft.shape[1] // 4)
        return ft.at[:, first:, :3].add((-value / force_scale) * up[:, None, :])
    raise ValueError(f"kind must be 'press', 'rise' or 'scale', got {kind!r}")


def heights_mm(xyz, up):
    """(B, T, >=3) camera-frame vectors (m) -> (B, T) their components along world up ``up`` (B, 3), in mm."""
    import jax.numpy as jnp

    return jnp.einsum("btc,bc->bt", xyz[..., :3], up) * 1e3


def height_changes(chunk, base, up) -> dict:
    """Chunks (B, T_a, >=3) world-unnormalized, camera frame -> first/mean/last height change (B,) in mm."""
    dz = heights_mm(chunk[..., :3] - base[..., :3], up)
    return {"first": dz[:, 0], "mean": dz.mean(axis=1), "last": dz[:, -1]}


def frame_groups(true_chunk, up) -> dict:
    """The demonstrated chunks' world-height drop over the horizon -> boolean masks per group."""
    import jax.numpy as jnp

    height = heights_mm(true_chunk, up)
    drop = height[:, -1] - height[:, 0]
    return {"descending": drop < -DESCENT_MM, "holding": jnp.abs(drop) < HOLD_MM}, drop


def sensitivity(sample, params, state, obs: dict, up, norm: dict, *, repeats: int = 3, seed: int = 100) -> dict:
    """The whole measurement on one batch of frames (``obs`` as the training sampler gathers it, with
    "action"); ``sample`` a policy's sample function. -> {group: {"frames", "demo_drop_mm", "policy_drop_mm",
    "changes": {"press +10": {"first", "mean", "last", "phi"}, ...}}}, means over frames and ``repeats``
    noise keys."""
    import jax

    from foarjax.data.normalize import unnormalize_actions

    inputs = {k: v for k, v in obs.items() if k not in ("action", "contact")}
    force_scale = float(np.asarray(norm["ft_scale"])[0])

    @jax.jit
    def run(ft, key):
        phi, chunk = sample(params, state, dict(inputs, ft=ft), key)
        return phi, unnormalize_actions(chunk, norm)

    groups, drop = frame_groups(unnormalize_actions(obs["action"], norm), up)
    variants = [(kind, v) for kind in ("press", "rise") for v in OFFSETS_N] + [("scale", s) for s in SCALES]
    sums = {g: {"policy_drop_mm": [], "changes": {f"{k} {v:+g}": {"first": [], "mean": [], "last": [], "phi": []}
                                                  for k, v in variants}} for g in groups}
    for rep in range(repeats):
        key = jax.random.PRNGKey(seed + rep)
        phi0, base = run(obs["ft"], key)
        policy = heights_mm(base, up)
        for g, mask in groups.items():
            sums[g]["policy_drop_mm"].append(policy[:, -1] - policy[:, 0])
        for kind, value in variants:
            phi, chunk = run(changed_ft(obs["ft"], up, force_scale, kind, value), key)
            dz = height_changes(chunk, base, up)
            for g, mask in groups.items():
                row = sums[g]["changes"][f"{kind} {value:+g}"]
                for name in ("first", "mean", "last"):
                    row[name].append(dz[name])
                row["phi"].append(phi - phi0)

    def mean_over(values, mask):
        if not bool(mask.any()):
            return float("nan")
        return float(np.mean([np.asarray(v)[np.asarray(mask)].mean() for v in values]))

    out = {}
    for g, mask in groups.items():
        out[g] = {"frames": int(mask.sum()), "demo_drop_mm": mean_over([drop], mask),
                  "policy_drop_mm": mean_over(sums[g]["policy_drop_mm"], mask),
                  "changes": {name: {k: mean_over(v, mask) for k, v in row.items()}
                              for name, row in sums[g]["changes"].items()}}
    return out


def format_table(result: dict) -> str:
    lines = [f"{'group':<12s}{'change':<12s}{'dz first':>10s}{'dz mean':>10s}{'dz last':>10s}{'dφ':>8s}"]
    for g, row in result.items():
        if g.startswith("_"):
            continue
        lines.append(f"{g:<12s}{'frames':<12s}{row['frames']:>10d}   demo drop {row['demo_drop_mm']:+.1f} mm, "
                     f"policy {row['policy_drop_mm']:+.1f} mm")
        for name, c in row["changes"].items():
            lines.append(f"{'':<12s}{name:<12s}{c['first']:>+10.2f}{c['mean']:>+10.2f}{c['last']:>+10.2f}"
                         f"{c['phi']:>+8.3f}")
    return "\n".join(lines) + ("\n(mm of world height; press +v: v N more pressing force in the whole F/T window, "
                               "rise +v: in its newest quarter)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", required=True, help="a state-observation run folder, checkpoint or export")
    parser.add_argument("--data", required=True, help="a dataset of the policy's task with state observations")
    parser.add_argument("--frames", type=int, default=512, help="frames of the phase, evenly spread (default 512)")
    parser.add_argument("--phase", type=int, default=1, help="expert phase id (default 1: contact work)")
    parser.add_argument("--repeats", type=int, default=3, help="DDIM noise keys per frame (default 3)")
    parser.add_argument("--out", default="ft_sensitivity.json")
    args = parser.parse_args(argv)

    import foarjax  # noqa: F401  (XLA flags)
    import jax
    import jax.numpy as jnp

    from foarjax.common.atomic_io import write_json_atomic
    from foarjax.data import open_dataset
    from foarjax.evaluation.open_loop import frame_sampler, spread_frames, world_up
    from foarjax.runs.artifacts import load_trained_policy

    trained = load_trained_policy(args.ckpt)
    if trained.pipeline_cfg.obs != "state":
        print(f"error: {args.ckpt} is a point-cloud policy; this measurement needs state observations", file=sys.stderr)
        return 2
    dataset = open_dataset(args.data, expected_task=trained.task)
    sampler = frame_sampler(trained, dataset)
    valid = np.asarray(jax.device_get(sampler.valid_frames))
    in_phase = valid[np.asarray(dataset["phase"])[valid] == args.phase]
    if in_phase.size == 0:
        print(f"error: {args.data} has no frame of phase {args.phase}; pick another --phase", file=sys.stderr)
        return 2
    frames = spread_frames(in_phase, args.frames)
    up = jnp.asarray(world_up(dataset, frames))
    obs, _ = sampler.gather(jax.random.PRNGKey(0), jnp.asarray(frames))
    result = sensitivity(trained.policy.sample_fn(trained.policy_cfg), trained.params, trained.model_state,
                         dict(obs), up, trained.norm_stats, repeats=args.repeats)
    force_scale = float(trained.norm_stats["ft_scale"][0])
    force_up = np.asarray(jnp.einsum("btc,bc->bt", obs["ft"][..., :3], up))[:, -1] * force_scale
    contact = np.asarray(obs["contact"]) > 0.5 if "contact" in obs else np.zeros(frames.size, bool)
    result["_check"] = {"force_up_newest_N_mean": float(force_up.mean()),
                        "force_up_contact_labelled_N": float(force_up[contact].mean()) if contact.any() else None,
                        "force_up_not_labelled_N": float(force_up[~contact].mean()) if (~contact).any() else None}
    result["_meta"] = {"ckpt": args.ckpt, "data": args.data, "step": trained.step, "phase": args.phase,
                       "frames": int(frames.size), "repeats": args.repeats}
    print(f"{trained.policy_cfg.name} step {trained.step}, {frames.size} frames of phase {args.phase}; wrist force "
          f"along up (newest sample): {result['_check']}")
    print(format_table(result))
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
