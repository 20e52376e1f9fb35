"""Where batch-1 sampling time goes: observation encoding, the 20-step DDIM chain, one denoising step.

    python experiments/bench/sample_latency.py --out latency.json                        # paper FoAR
    python experiments/bench/sample_latency.py --unroll 1 4 20 --dtype bfloat16 --out l.json
    XLA_FLAGS=--xla_gpu_enable_command_buffer=... python experiments/bench/sample_latency.py --out l.json
    python experiments/bench/sample_latency.py --preset tiny --points 512 --repeats 5 --out /tmp/l.json  # CPU

Each row is its own jitted program, timed with ``block_until_ready`` (median of ``--repeats`` calls after
warm-up) on a synthetic observation (``foarjax.policy.synthetic``):
  - ``sample``: the policy's whole sampler (encoder + contact predictor + chain), per ``--unroll``;
  - ``encode``: the observation encoder alone (it runs once per sample);
  - ``chain``: the action head's DDIM chain for a fixed condition, per ``--unroll``;
  - ``chain_plain``: the same chain running the whole UNet at every step (FiLM layers and step encoder
    included), as a textbook sampler does; the gap to ``chain`` is what precomputing the FiLM terms saves;
  - ``denoise_step``: one UNet convolutional path with precomputed FiLM (the chain's per-step work).
The XLA flags in effect are recorded, so runs under different flags can be compared. Prints a table and
writes JSON atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys

import jax
import jax.numpy as jnp

from foarjax import policy

from foarjax.policy import diffusion
from foarjax.common.atomic_io import write_json_atomic
from foarjax.nn.unet1d import unet1d, unet1d_apply, unet1d_film_parts
from foarjax.policy.core import cast_floats
from foarjax.policy.head import sample_actions
from foarjax.policy.synthetic import synthetic_batch


def _load_policy_bench():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "policy.py")
    spec = importlib.util.spec_from_file_location("foarjax_bench_policy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


median_ms = _load_policy_bench().median_ms  # (first call s incl. compile, median ms of the repeats)


def with_unroll(cfg, unroll: int):
    return dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, sampler_unroll=unroll))


def plain_chain(head_params, cfg, cond, key):
    """The DDIM chain with the whole UNet at every step (no precomputed FiLM terms)."""
    unet_cfg = cfg.head_config(cond.shape[-1])
    dtype = jnp.dtype(cfg.compute_dtype)
    x_T = jax.random.normal(key, (cond.shape[0], cfg.action_horizon, cfg.action_dim), jnp.float32)
    denoise = lambda x, t: unet1d(head_params, unet_cfg, x.astype(dtype), t, cond.astype(dtype))
    return diffusion.ddim_sample(cfg.diffusion, denoise, x_T)


def run(args) -> dict:
    cfg = dataclasses.replace(policy.policy_preset(args.preset, args.policy), compute_dtype=args.dtype)
    pol = policy.get(cfg.name)
    params, state = pol.init(jax.random.PRNGKey(0), cfg)
    obs = synthetic_batch(jax.random.PRNGKey(2), cfg, 1, args.points, training=False)
    obs = {k: v for k, v in obs.items() if k not in ("action", "contact")}
    key = jax.random.PRNGKey(3)
    compute = jax.jit(lambda p: cast_floats(p, cfg.compute_dtype))(params)
    head = compute["action_head"]
    encode = jax.jit(lambda p, s, o: pol.encode(p, s, cfg, o, None, False).cond)
    cond = encode(compute, state, obs)
    rows = []

    def timed(name, fn, unroll=None):
        first, ms = median_ms(fn, args.repeats, warmup=3)
        rows.append({"name": name, "unroll": unroll, "first_call_s": first, "ms": ms})
        print(f"  {name:<14s} unroll={unroll!s:<5s} {ms:9.3f} ms   (first call {first:6.1f} s)", flush=True)

    timed("encode", lambda: encode(compute, state, obs))
    unet_cfg = cfg.head_config(cond.shape[-1])
    steps = jnp.asarray(diffusion.inference_timesteps(cfg.diffusion))
    step_film, cond_film = jax.jit(lambda p, c: unet1d_film_parts(p, unet_cfg, steps, c))(head, cond)
    film0 = {name: cond_film[name] + step_film[name][:1] for name in cond_film}
    x = jax.random.normal(key, (1, cfg.action_horizon, cfg.action_dim), jnp.dtype(cfg.compute_dtype))
    step_fn = jax.jit(lambda p, x, f: unet1d_apply(p, unet_cfg, x, f))
    timed("denoise_step", lambda: step_fn(head, x, film0))
    plain = jax.jit(lambda p, c, k: plain_chain(p, cfg, c, k))
    timed("chain_plain", lambda: plain(head, cond, key), 1)
    for unroll in args.unroll:
        run_cfg = with_unroll(cfg, unroll)
        chain = jax.jit(lambda p, c, k, run_cfg=run_cfg: sample_actions(p, run_cfg, c, k))
        timed("chain", lambda: chain(head, cond, key), unroll)
        sample = jax.jit(pol.sample_fn(run_cfg))
        timed("sample", lambda: sample(params, state, obs, key), unroll)
    return {"policy": args.policy, "preset": args.preset, "dtype": args.dtype, "points": args.points,
            "ddim_steps": cfg.diffusion.num_inference_steps, "device": str(jax.devices()[0].device_kind),
            "backend": jax.default_backend(), "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="foar", choices=policy.POLICY_NAMES)
    parser.add_argument("--preset", default="paper", choices=sorted(policy.PRESETS))
    parser.add_argument("--points", type=int, default=20_000, help="points in the observed cloud")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--unroll", type=int, nargs="+", default=[1, 20], help="DDIM steps per loop iteration")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)
    print(f"{args.policy} / {args.preset} / {args.dtype}, batch 1, {args.points} points on "
          f"{jax.devices()[0].device_kind}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    result = run(args)
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
