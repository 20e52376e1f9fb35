"""Policy benchmark: train-step throughput, batch-1 DDIM sampling latency, sparse-encoder fwd+bwd.

    python experiments/bench/policy.py --out policy.json                         # paper FoAR, batch 240
    python experiments/bench/policy.py --dtype bfloat16 --out policy_bf16.json
    python experiments/bench/policy.py --preset tiny --batch 4 --points 512 --sparse-points 512 --out /tmp/p.json

Synthetic batches (points on a few planes in front of the camera, noisy F/T, 224x224 images; see
``foarjax.policy.synthetic``). Every timed function is jitted; each timing is the median of
``--repeats`` calls after warm-up, with ``block_until_ready``. Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import statistics
import sys
import time

import jax

from foarjax.common.atomic_io import write_json_atomic
from foarjax import policy
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training.step import TrainConfig, init_train_state, make_train_step


def median_ms(fn, repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(first call seconds incl. compile, median ms of ``repeats`` calls); ``fn()`` returns arrays."""
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    for _ in range(warmup - 1):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append((time.perf_counter() - start) * 1e3)
    return first, statistics.median(times)


def flops_of(compiled) -> float | None:
    """Model FLOPs from XLA's cost analysis, when the backend reports them."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # not every backend implements cost analysis
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    return float(cost["flops"]) if cost and "flops" in cost else None


def bench_train(cfg, batch_size: int, num_points: int, repeats: int, flat_update: bool = False) -> dict:
    pol = policy.get(cfg.name)
    train_cfg = TrainConfig(batch_size=batch_size, warmup_steps=10, total_steps=1000, flat_update=flat_update)
    state = init_train_state(pol, cfg, train_cfg)
    batch = synthetic_batch(jax.random.PRNGKey(1), cfg, batch_size, num_points)
    step = jax.jit(make_train_step(pol, cfg, train_cfg), donate_argnums=0)
    compiled = step.lower(state, batch).compile()
    flops = flops_of(compiled)
    holder = {"state": state}

    def one_step():
        holder["state"], metrics = compiled(holder["state"], batch)
        return metrics["loss"]

    first, ms = median_ms(one_step, repeats)
    return {"batch": batch_size, "points": num_points, "flat_update": flat_update, "first_call_s": first, "step_ms": ms,
            "samples_per_s": batch_size / (ms / 1e3), "flops_per_sample": None if flops is None else flops / batch_size}


def bench_sample(cfg, num_points: int, repeats: int) -> dict:
    pol = policy.get(cfg.name)
    params, state = pol.init(jax.random.PRNGKey(0), cfg)
    obs = synthetic_batch(jax.random.PRNGKey(2), cfg, 1, num_points, training=False)
    sample = jax.jit(pol.sample_fn(cfg))
    key = jax.random.PRNGKey(3)
    first, ms = median_ms(lambda: sample(params, state, obs, key), repeats, warmup=3)
    return {"batch": 1, "points": num_points, "ddim_steps": cfg.diffusion.num_inference_steps,
            "first_call_s": first, "latency_ms": ms}


def _load_sparse_bench():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sparse.py")
    if not os.path.exists(path):
        return None
    spec = importlib.util.spec_from_file_location("foarjax_bench_sparse", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench_sparse(cfg, points: list[int], batch: int, repeats: int) -> list[dict]:
    sparse = _load_sparse_bench()
    if sparse is None:
        raise SystemExit("experiments/bench/sparse.py is missing; it provides the sparse-encoder benchmark")
    return [sparse.bench_encoder(cfg.point_encoder, batch, n, repeats) for n in points]

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="foar", choices=policy.POLICY_NAMES)
    parser.add_argument("--preset", default="paper", choices=sorted(policy.PRESETS))
    parser.add_argument("--batch", type=int, default=240, help="train-step batch size")
    parser.add_argument("--points", type=int, default=20_000, help="points per cloud in the training batch")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--sample-repeats", type=int, default=100, help="0 skips the sampling latency")
    parser.add_argument("--sparse-points", type=int, nargs="*", default=[10_000, 50_000, 100_000])
    parser.add_argument("--sparse-batch", type=int, default=1)
    parser.add_argument("--flat-update", action="store_true",
                        help="the train step in the flat state layout (TrainConfig.flat_update)")
    parser.add_argument("--state-task", default="wipe", help="the task whose state size a state preset takes")
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)

    cfg = dataclasses.replace(policy.policy_preset(args.preset, args.policy), compute_dtype=args.dtype)
    if cfg.obs == "state":  # state observations: the task's state size, no cloud (no sparse-encoder rows)
        from foarjax import sim
        cfg = dataclasses.replace(cfg, state_dim=sim.make(args.state_task).state_dim)
        args.sparse_points = []
    result = {"policy": args.policy, "preset": args.preset, "dtype": args.dtype,
              "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
              "jax": jax.__version__}
    result["train"] = bench_train(cfg, args.batch, args.points, args.repeats, args.flat_update)
    write_json_atomic(args.out, result)  # the train figure survives a later stage cut off by a time limit
    print(f"train step: {result['train']['step_ms']:.2f} ms, first call {result['train']['first_call_s']:.1f} s", flush=True)
    result["sample"] = bench_sample(cfg, args.points, args.sample_repeats) if args.sample_repeats > 0 else None
    needs_points = args.policy != "dp"
    result["sparse_encoder"] = (bench_sparse(cfg, args.sparse_points, args.sparse_batch, args.repeats)
                                if needs_points and args.sparse_points else [])
    write_json_atomic(args.out, result)

    t, s = result["train"], result["sample"]
    print(f"{args.policy} / {args.preset} / {args.dtype} on {result['device']} ({result['backend']})")
    print(f"{'measure':<34s}{'value':>14s}")
    print(f"{'train step ms (batch %d)' % t['batch']:<34s}{t['step_ms']:>14.2f}")
    print(f"{'train samples/s':<34s}{t['samples_per_s']:>14.1f}")
    if t["flops_per_sample"] is not None:
        print(f"{'train GFLOP/sample':<34s}{t['flops_per_sample'] / 1e9:>14.2f}")
    if s is not None:
        print(f"{'sample latency ms (batch 1)':<34s}{s['latency_ms']:>14.2f}")
    for row in result["sparse_encoder"]:
        print(f"{'sparse fwd+bwd ms (%d pts, B=%d)' % (row['points'], row['batch']):<34s}{row['fwd_bwd_ms']:>14.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
