"""Simulation components timed separately: one control step (50 physics steps), one RGB-D frame, one
expert decision, each jitted and vmapped over envs, plus MuJoCo C (``mujoco.rollout``) on the same scene.

    python experiments/bench/sim_components.py --tasks wipe --envs 1,1024,8192 --out sim_components.json
    python experiments/bench/sim_components.py --tasks wipe --envs 1 --threads 2          # CPU smoke run

Each timing is the mean of ``--reps`` calls after a first (compiling) call. Rendering and the expert are
timed up to ``--max-render-envs`` envs. Prints one line per measurement and writes JSON (atomically).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import numpy as np

import foarjax.sim as sim
from foarjax.common.atomic_io import write_json_atomic
from foarjax.sim.experts import get_expert
from foarjax.sim.rollout import keys_from_seeds
from foarjax.sim.scene import SUBSTEPS

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sim import bench_mujoco_c  # noqa: E402  (the MuJoCo C anchor of the full benchmark)


def _time(fn, *args, reps: int) -> tuple[float, float]:
    """-> (seconds per call, seconds of the first call including compilation)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(reps):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / reps, first


def bench_task(name: str, envs: list[int], reps: int, max_render_envs: int, threads: int) -> list[dict]:
    task = sim.make(name)
    expert = get_expert(name)
    expert_cfg = expert.default_expert_config()
    rows = []
    for n in envs:
        keys = keys_from_seeds(np.arange(n))
        states = jax.jit(jax.vmap(task.reset))(keys)
        hold = jax.vmap(lambda s: s.prev_target)(states)
        seconds, first = _time(jax.jit(jax.vmap(task.step)), states, hold, reps=reps)
        rows.append({"task": name, "envs": n, "what": "task.step (50 physics steps)", "ms": 1e3 * seconds,
                     "compile_s": first, "physics_steps_per_s": n * SUBSTEPS / seconds})
        if n <= max_render_envs:
            seconds, first = _time(jax.jit(jax.vmap(lambda s: task.render(s, s.key))), states, reps=reps)
            rows.append({"task": name, "envs": n, "what": "render RGB-D", "ms": 1e3 * seconds, "compile_s": first,
                         "frames_per_s": n / seconds})
            expert_states = jax.jit(jax.vmap(lambda k, s: expert.init_expert(k, task, s, expert_cfg)))(keys, states)
            act = jax.jit(jax.vmap(lambda e, s: expert.expert_action(task, e, s, expert_cfg)[0]))
            seconds, first = _time(act, expert_states, states, reps=reps)
            rows.append({"task": name, "envs": n, "what": "expert_action", "ms": 1e3 * seconds, "compile_s": first})
        for row in rows[-3:] if n <= max_render_envs else rows[-1:]:
            print(row, flush=True)
    if threads:
        rows.append(bench_mujoco_c(task, min(max(envs), 1024), 4, threads))
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="wipe")
    parser.add_argument("--envs", default="1,1024,8192")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--max-render-envs", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="MuJoCo C threads (0 skips it)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    envs = [int(e) for e in args.envs.split(",")]
    rows = [r for name in args.tasks.split(",") for r in bench_task(name, envs, args.reps, args.max_render_envs,
                                                                    args.threads)]
    if args.out:
        write_json_atomic(args.out, {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "rows": rows})


if __name__ == "__main__":
    main()
