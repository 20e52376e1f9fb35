"""Data-parallel training scaling over 1, 2, 4, 8 devices of one host (jax.sharding, foarjax.training.parallel).

For each device count D: the FoAR train step is jitted with a replicated state and a batch split over a
1-D data mesh; the same seed, the same initial params and the same sequence of synthetic batches are
used for every D, so the loss curves must agree up to float summation order. Strong scaling keeps the
global batch fixed (240); weak scaling keeps the per-device batch fixed (240 per device).

    python experiments/bench/scaling.py --preset paper --devices 1,2,4,8 --out scaling.json        # GPUs
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \
        python experiments/bench/scaling.py --preset tiny --devices 1,2,4 --batch 8 --curve-steps 5 --time-steps 3

Prints a table; writes JSON (timings, efficiencies, loss curves and their largest deviation from D = 1).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import foarjax  # noqa: F401  (sets the CPU XLA flags before jax is imported)
import jax
import jax.numpy as jnp
import numpy as np

from foarjax import policy as policy_lib
from foarjax.common.atomic_io import write_json_atomic

from foarjax.training import parallel
from foarjax.policy.config import policy_preset
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training.step import TrainConfig, init_train_state_on_host, make_train_step


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", default="foar")
    p.add_argument("--preset", default="paper")
    p.add_argument("--devices", default="1,2,4,8", help="device counts to try (those above the host's are skipped)")
    p.add_argument("--batch", type=int, default=240, help="global batch (strong) / per-device batch (weak)")
    p.add_argument("--num-points", type=int, default=20000, help="points per synthetic cloud")
    p.add_argument("--curve-steps", type=int, default=200, help="steps of the loss curve compared with D = 1")
    p.add_argument("--time-steps", type=int, default=20, help="timed steps (median) per configuration")
    p.add_argument("--no-weak", action="store_true", help="skip weak scaling")
    p.add_argument("--out", default=None, help="JSON output path")
    return p.parse_args()


def _make_runner(args, num_devices: int, global_batch: int):
    """-> (init_state, step(state, step_index) -> (state, loss)) on the first ``num_devices`` devices."""
    mesh = parallel.make_data_mesh(jax.devices()[:num_devices])
    parallel.check_batch_divisible(global_batch, mesh)
    pol = policy_lib.get(args.policy)
    pcfg = policy_preset(args.preset, args.policy)
    tcfg = TrainConfig(batch_size=global_batch, warmup_steps=10, total_steps=max(args.curve_steps, 1) * 10)
    train_step = parallel.shard_train_step(make_train_step(pol, pcfg, tcfg), mesh)
    make_batch = jax.jit(lambda i: synthetic_batch(jax.random.fold_in(jax.random.PRNGKey(7), i), pcfg, global_batch,
                                                   args.num_points),
                         out_shardings=parallel.batch_sharded(mesh))
    state = parallel.put_replicated(init_train_state_on_host(pol, pcfg, tcfg), mesh)

    def step(state, index):
        state, metrics = train_step(state, make_batch(jnp.int32(index)))
        return state, metrics["loss"]

    return state, step


def _measure(args, num_devices: int, global_batch: int, curve_steps: int) -> dict:
    state, step = _make_runner(args, num_devices, global_batch)
    t0 = time.perf_counter()
    state, loss = step(state, 0)
    loss.block_until_ready()
    compile_s = time.perf_counter() - t0
    losses = [float(loss)]
    for i in range(1, curve_steps):
        state, loss = step(state, i)
        losses.append(loss)
    losses = [float(x) for x in jax.device_get(losses)]
    times = []
    for i in range(args.time_steps):
        t0 = time.perf_counter()
        state, loss = step(state, curve_steps + i)
        loss.block_until_ready()
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    return {"devices": num_devices, "global_batch": global_batch, "compile_s": compile_s, "step_s": step_s,
            "samples_per_s": global_batch / step_s, "losses": losses}


def main() -> None:
    args = _parse()
    available = jax.device_count()
    counts = [int(c) for c in args.devices.split(",") if int(c) <= available]
    skipped = [int(c) for c in args.devices.split(",") if int(c) > available]
    rows = {"strong": [], "weak": []}
    for n in counts:
        rows["strong"].append(_measure(args, n, args.batch, args.curve_steps))
        if not args.no_weak and n > 1:
            rows["weak"].append(_measure(args, n, args.batch * n, 1))
    base = rows["strong"][0]
    for r in rows["strong"]:
        r["efficiency"] = base["step_s"] / (r["step_s"] * r["devices"] / base["devices"])
        ref, got = np.asarray(base["losses"]), np.asarray(r["losses"])
        r["loss_max_abs_dev"] = float(np.max(np.abs(got - ref)))
        r["loss_max_rel_dev"] = float(np.max(np.abs(got - ref) / np.maximum(np.abs(ref), 1e-12)))
    for r in rows["weak"]:
        r["efficiency"] = base["step_s"] / r["step_s"]
    result = {"policy": args.policy, "preset": args.preset, "device_kind": jax.devices()[0].device_kind,
              "backend": jax.default_backend(), "jax": jax.__version__, "num_points": args.num_points,
              "curve_steps": args.curve_steps, "skipped_device_counts": skipped, **rows}
    print(f"\n{args.policy}/{args.preset} on {result['device_kind']} ({result['backend']}), "
          f"{args.num_points} points/cloud")
    print(f"{'mode':6s} {'devs':>4s} {'batch':>6s} {'step ms':>9s} {'samples/s':>10s} {'eff.':>6s} "
          f"{'loss dev (rel)':>15s} {'compile s':>9s}")
    for mode in ("strong", "weak"):
        for r in rows[mode]:
            dev = f"{r['loss_max_rel_dev']:.2e}" if "loss_max_rel_dev" in r else "-"
            print(f"{mode:6s} {r['devices']:4d} {r['global_batch']:6d} {1e3 * r['step_s']:9.2f} "
                  f"{r['samples_per_s']:10.1f} {r['efficiency']:6.2f} {dev:>15s} {r['compile_s']:9.1f}")
    if skipped:
        print(f"skipped device counts (host has {available}): {skipped}")
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    sys.exit(main())
