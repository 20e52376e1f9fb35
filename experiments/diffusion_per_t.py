"""Where does a well-fit diffusion head still miss? Per-timestep noise-prediction error of an overfit model.

Trains the overfit setup of ``tests/policy/test_overfit.py`` (``foar_3dcls``, tiny preset with a wider
head, one fixed synthetic batch of 4, cosine decay over ``--steps``), then, for each DDIM timestep t
(95, 90, ..., 0), measures the noise-prediction RMS error over ``--draws`` noise draws and the error it
implies in the one-step estimate of x0: x0_hat - x0 = -sqrt((1 - abar_t) / abar_t) (eps_hat - eps).
Also reports the 20-step DDIM sample's mean absolute error against the targets and, along the sampler's
own chain, the x0 estimate's error and how far eps_hat is from the noise that would keep x_t on the
target's forward path.

    python experiments/diffusion_per_t.py --steps 3000 --out runs/diffusion_per_t

Prints a table; writes ``per_t.json`` and ``per_t.png`` into ``--out`` (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.policy import diffusion
from foarjax import policy as policy_lib
from foarjax.common.atomic_io import save_figure_atomic, write_json_atomic
from foarjax.policy.core import cast_floats
from foarjax.policy.head import denoiser
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training.step import TrainConfig, init_train_state, make_train_step


def train_overfit(steps: int, seed: int):
    name = "foar_3dcls"
    cfg = dataclasses.replace(policy_lib.policy_preset("tiny", name), head_down_dims=(64, 128), head_step_embed_dim=32)
    pol = policy_lib.get(name)
    batch = synthetic_batch(jax.random.PRNGKey(seed), cfg, 4, 256)
    batch["contact"] = jnp.asarray([1.0, 0.0, 1.0, 0.0])
    train_cfg = TrainConfig(lr=1e-3, warmup_steps=0, total_steps=steps, batch_size=4)
    state = jax.jit(lambda: init_train_state(pol, cfg, train_cfg))()
    step = jax.jit(make_train_step(pol, cfg, train_cfg))

    def run(state, _):
        state, metrics = step(state, batch)
        return state, metrics["loss"]

    state, losses = jax.jit(lambda s: jax.lax.scan(run, s, None, length=steps))(state)
    return pol, cfg, state, batch, np.asarray(losses)


def _head_and_targets(pol, cfg, state, batch):
    """(eps_hat(x_t, t) of the trained head for the batch's observations, target chunks (B, T_a, D))."""
    obs = {k: v for k, v in batch.items() if k not in ("action", "contact")}
    params = cast_floats(state.params, cfg.compute_dtype)
    enc = pol.encode(params, state.model_state, cfg, obs, None, False)
    return denoiser(params["action_head"], cfg, enc.cond), batch["action"].astype(jnp.float32)


def per_t_errors(pol, cfg, state, batch, draws: int, key) -> dict:
    """For each DDIM timestep: eps RMS error and the implied x0 RMS error, over ``draws`` noise draws."""
    eps_of, x0 = _head_and_targets(pol, cfg, state, batch)
    abar = jnp.asarray(diffusion.alphas_cumprod(cfg.diffusion), jnp.float32)
    timesteps = diffusion.inference_timesteps(cfg.diffusion)

    @jax.jit
    def one(t, key):
        noise = jax.random.normal(key, x0.shape, jnp.float32)
        tt = jnp.full((x0.shape[0],), t, jnp.int32)
        eps_hat = eps_of(diffusion.add_noise(cfg.diffusion, x0, noise, tt), tt).astype(jnp.float32)
        return jnp.mean(jnp.square(eps_hat - noise))

    rows = []
    for t in timesteps:
        mse = np.mean([float(one(int(t), k)) for k in jax.random.split(jax.random.fold_in(key, int(t)), draws)])
        factor = float(np.sqrt((1.0 - abar[t]) / abar[t]))
        rows.append({"t": int(t), "abar": float(abar[t]), "eps_rms": float(np.sqrt(mse)), "x0_factor": factor,
                     "x0_rms_implied": factor * float(np.sqrt(mse))})
    return rows


def sampler_path(pol, cfg, state, batch, samples: int, key) -> list[dict]:
    """Along the 20-step DDIM chain (``diffusion.ddim_step``, as ``ddim_sample`` runs it), per step: the
    MAE of the chain's x0 estimate to the target, and the RMS gap between eps_hat and the noise that would
    put x_t exactly on the target's forward path, eps* = (x_t - sqrt(abar) x0) / sqrt(1 - abar)."""
    eps_of, x0 = _head_and_targets(pol, cfg, state, batch)
    abar = diffusion.alphas_cumprod(cfg.diffusion)
    timesteps = diffusion.inference_timesteps(cfg.diffusion)
    ratio = cfg.diffusion.num_train_steps // cfg.diffusion.num_inference_steps

    @jax.jit
    def step(x, t, a_t, a_prev):
        tt = jnp.full((x.shape[0],), t, jnp.int32)
        eps_hat = eps_of(x, tt).astype(jnp.float32)
        x0_hat = jnp.clip((x - jnp.sqrt(1.0 - a_t) * eps_hat) / jnp.sqrt(a_t), -1.0, 1.0)
        eps_star = (x - jnp.sqrt(a_t) * x0) / jnp.sqrt(1.0 - a_t)
        return (diffusion.ddim_step(cfg.diffusion, x, eps_hat, a_t, a_prev), jnp.mean(jnp.abs(x0_hat - x0)),
                jnp.sqrt(jnp.mean(jnp.square(eps_hat - eps_star))))

    per_step = {int(t): ([], []) for t in timesteps}
    for k in jax.random.split(key, samples):
        x = jax.random.normal(k, x0.shape, jnp.float32)
        for t in timesteps:
            a_prev = abar[t - ratio] if t - ratio >= 0 else 1.0
            x, mae, gap = step(x, int(t), jnp.float32(abar[t]), jnp.float32(a_prev))
            per_step[int(t)][0].append(float(mae))
            per_step[int(t)][1].append(float(gap))
    return [{"t": t, "x0_hat_mae": float(np.mean(m)), "eps_gap_rms": float(np.mean(g))}
            for t, (m, g) in per_step.items()]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--draws", type=int, default=32, help="noise draws per timestep")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/diffusion_per_t")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    pol, cfg, state, batch, losses = train_overfit(args.steps, args.seed)
    train_s = time.perf_counter() - start
    rows = per_t_errors(pol, cfg, state, batch, args.draws, jax.random.PRNGKey(args.seed + 7))
    obs = {k: v for k, v in batch.items() if k not in ("action", "contact")}
    _, sample = pol.sample(state.params, state.model_state, cfg, obs, jax.random.PRNGKey(5))
    sample_mae = float(np.abs(np.asarray(sample) - np.asarray(batch["action"])).mean())
    print(f"trained {args.steps} steps in {train_s:.0f} s: loss {losses[:20].mean():.4f} -> {losses[-100:].mean():.4f}")
    print(f"{'t':>4}{'abar':>9}{'eps rms':>10}{'factor':>9}{'x0 rms (implied)':>18}")
    for r in rows:
        print(f"{r['t']:>4}{r['abar']:>9.4f}{r['eps_rms']:>10.4f}{r['x0_factor']:>9.3f}{r['x0_rms_implied']:>18.4f}")
    print(f"20-step DDIM sample: mean |sample - target| = {sample_mae:.4f}")
    path = sampler_path(pol, cfg, state, batch, args.draws, jax.random.PRNGKey(args.seed + 11))
    print("along the DDIM chain:")
    print(f"{'t':>4}{'x0_hat MAE':>12}{'|eps_hat - eps*| rms':>22}")
    for r in path:
        print(f"{r['t']:>4}{r['x0_hat_mae']:>12.4f}{r['eps_gap_rms']:>22.4f}")
    os.makedirs(args.out, exist_ok=True)
    write_json_atomic(os.path.join(args.out, "per_t.json"), {
        "steps": args.steps, "seed": args.seed, "draws": args.draws, "train_s": train_s,
        "loss_first20": float(losses[:20].mean()), "loss_last100": float(losses[-100:].mean()),
        "sample_mae": sample_mae, "per_t": rows, "sampler_path": path, "device": str(jax.devices()[0].device_kind)})

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    t = [r["t"] for r in rows]
    ax.semilogy(t, [r["eps_rms"] for r in rows], "o-", label="ε RMS error")
    ax.semilogy(t, [r["x0_rms_implied"] for r in rows], "s-", label="implied x₀ RMS error (x_t from q)")
    ax.semilogy(t, [r["x0_hat_mae"] for r in path], "^-", label="x₀ estimate MAE along the DDIM chain")
    ax.set_xlabel("diffusion timestep t")
    ax.legend()
    ax.set_title(f"overfit foar_3dcls, {args.steps} steps; one DDIM sample (key 5): MAE {sample_mae:.3f}", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, os.path.join(args.out, "per_t.png"))


if __name__ == "__main__":
    main()
