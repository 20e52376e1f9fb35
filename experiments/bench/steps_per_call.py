"""The expert collector (RGB-D on) run as one jitted call per episode vs chunks of K control steps.

    python experiments/bench/steps_per_call.py --task wipe --envs 1 --steps 10 --modes whole,1,5 --out spc.json

Each mode is compiled ahead (``ChunkedLoop.compile``), called once untimed, then timed over one call.
Prints a table (ms per control step) and writes JSON (atomically).
"""

from __future__ import annotations

import argparse
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import numpy as np

import foarjax.sim as sim
from foarjax.common.atomic_io import write_json_atomic
from foarjax.sim.rollout import keys_from_seeds, make_collector


def bench_mode(task, envs: int, steps: int, steps_per_call) -> dict:
    keys = keys_from_seeds(np.arange(envs))
    loop = make_collector(task, render=True, steps=steps, steps_per_call=steps_per_call)
    t0 = time.perf_counter()
    run = loop.compile(keys)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(run(keys))
    t0 = time.perf_counter()
    jax.block_until_ready(run(keys))
    seconds = time.perf_counter() - t0
    return {"task": task.name, "envs": envs, "steps": steps, "steps_per_call": steps_per_call or steps,
            "compile_s": round(compile_s, 2), "ms_per_control_step": 1e3 * seconds / steps,
            "device": str(jax.devices()[0].device_kind)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="wipe")
    parser.add_argument("--envs", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10, help="control steps per episode")
    parser.add_argument("--modes", default="whole,1,5", help="comma-separated: 'whole' or K steps per call")
    parser.add_argument("--out", default=None, help="JSON output path")
    args = parser.parse_args(argv)
    task = sim.make(args.task)
    rows = [bench_mode(task, args.envs, args.steps, None if m == "whole" else int(m))
            for m in args.modes.split(",")]
    print(f"{'task':<14}{'envs':>6}{'steps/call':>12}{'compile s':>11}{'ms/control step':>17}")
    for r in rows:
        print(f"{r['task']:<14}{r['envs']:>6}{r['steps_per_call']:>12}{r['compile_s']:>11.1f}"
              f"{r['ms_per_control_step']:>17.2f}")
    if args.out:
        write_json_atomic(args.out, rows)


if __name__ == "__main__":
    main()
