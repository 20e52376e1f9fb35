"""Simulation throughput: MJX physics and control steps/s vs number of envs, with and without RGB-D
rendering, for the full task scenes driven by their experts, plus MuJoCo C (``mujoco.rollout``, all host
threads) on the same scene as the anchor, and the time to collect demonstrations (compile included).

The timed steps start ``--start-step`` expert control steps into the episodes (0: from reset, the reach
phase; e.g. 90 for wipe: tool grasped, pad pressed on the board). MuJoCo C starts from the same MJX
states (weld pose and switch included) and holds their servo setpoints, so both run the same contacts.

    python experiments/bench/sim.py --envs 1,8,64,512,1024,4096,8192 --steps 10 --out sim_bench.json
    python experiments/bench/sim.py --envs 1,8192 --steps 10 --start-step 90 --out sim_contact.json
    python experiments/bench/sim.py --envs 1,8 --steps 2 --demos 2 --demo-steps 3   # CPU smoke run

Prints a table and writes JSON (``--out``, written atomically).
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import foarjax.sim as sim
from foarjax.common.atomic_io import write_json_atomic
from foarjax.sim.experts import get_expert
from foarjax.sim.rollout import collect_expert_episodes, keys_from_seeds, make_collector
from foarjax.sim.scene import SUBSTEPS


def _control_loop(task, steps: int, render: bool):
    """jit(vmap): (states, expert states) -> after ``steps`` expert-driven control steps (+ renders)."""
    expert = get_expert(task.name)
    cfg = expert.default_expert_config()

    def one_env(state, es):
        def body(carry, t):
            state, es = carry
            action, es, _ = expert.expert_action(task, es, state, cfg)
            state = task.step(state, action)
            out = jnp.zeros((), jnp.float32)
            if render:
                rgb, depth = task.render(state, jax.random.fold_in(state.key, t))
                out = jnp.mean(depth) + jnp.mean(rgb[..., 0].astype(jnp.float32))  # keep the frame live
            return (state, es), out

        (state, es), outs = jax.lax.scan(body, (state, es), jnp.arange(steps))
        return state, es, outs

    return jax.jit(jax.vmap(one_env))


def expert_states(task, num_envs: int, start_step: int):
    """(states, expert states) of ``num_envs`` seeds after ``start_step`` untimed expert control steps."""
    expert = get_expert(task.name)
    cfg = expert.default_expert_config()
    keys = keys_from_seeds(np.arange(num_envs))
    reset_keys, expert_keys = jax.vmap(lambda k: jax.random.split(k))(keys).transpose(1, 0, 2)
    states = jax.jit(jax.vmap(task.reset))(reset_keys)
    es = jax.jit(jax.vmap(lambda k, s: expert.init_expert(k, task, s, cfg)))(expert_keys, states)
    if start_step > 0:  # e.g. into the contact phase, so the timed steps are contact-rich
        states, es, _ = _control_loop(task, start_step, render=False)(states, es)
    return states, es


def bench_mjx(task, num_envs: int, steps: int, render: bool, reps: int, start: tuple) -> dict:
    states, es = start
    loop = _control_loop(task, steps, render)
    t0 = time.perf_counter()
    states, es, outs = loop(states, es)
    jax.block_until_ready(outs)
    compile_s = time.perf_counter() - t0
    # one untimed call: if any carried leaf changed its (weak) type the loop retraces here, not below
    states, es, outs = loop(states, es)
    jax.block_until_ready(outs)
    t0 = time.perf_counter()
    for _ in range(reps):
        states, es, outs = loop(states, es)
    jax.block_until_ready(outs)
    seconds = (time.perf_counter() - t0) / reps
    control = num_envs * steps / seconds
    return {"what": "mjx" + (" + rgbd" if render else ""), "task": task.name, "envs": num_envs,
            "compile_s": round(compile_s, 1), "control_steps_per_s": control,
            "physics_steps_per_s": control * SUBSTEPS,
            "nan": bool(jnp.isnan(states.data.qpos).any())}


def mujoco_c_start(task, states, max_distinct: int = 64):
    """MuJoCo C's copies of the first envs of an MJX batch: (models, initial states, controls).

    Each env gets its own MjModel with its weld pose, its full physics state, and as control its
    servo setpoints and weld switch held from that state (control spec CTRL | EQ_ACTIVE)."""
    host = jax.device_get(states)
    count = min(max_distinct, host.data.qpos.shape[0])
    kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    control_spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_EQ_ACTIVE
    models, initial, control = [], [], []
    for i in range(count):
        model = copy.deepcopy(task.mj_model)
        model.eq_data[task.weld_id] = np.asarray(task.weld_eq_row(host.info["grasp_pos"][i], host.info["grasp_quat"][i]))
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:], data.ctrl[:] = host.data.qpos[i], host.data.qvel[i], host.data.ctrl[i]
        data.mocap_pos[:], data.mocap_quat[:] = host.data.mocap_pos[i], host.data.mocap_quat[i]
        data.eq_active[:] = host.data.eq_active[i]
        mujoco.mj_forward(model, data)
        state = np.zeros(mujoco.mj_stateSize(model, kind))
        mujoco.mj_getState(model, data, state, kind)
        ctrl = np.zeros(mujoco.mj_stateSize(model, control_spec))
        mujoco.mj_getState(model, data, ctrl, control_spec)
        models.append(model)
        initial.append(state)
        control.append(ctrl)
    return models, np.stack(initial), np.stack(control), control_spec


def bench_mujoco_c(task, num_envs: int, steps: int, threads: int, states) -> dict:
    """MuJoCo C on the same scene and the same start states as MJX: ``mujoco.rollout`` over ``threads``
    threads, servos holding the start state's setpoints (at most 64 distinct envs, tiled)."""
    from mujoco import rollout

    models, initial, control, control_spec = mujoco_c_start(task, states)
    pick = np.arange(num_envs) % len(models)
    models = [models[i] for i in pick]
    initial = initial[pick]
    control = np.repeat(control[pick][:, None, :], steps * SUBSTEPS, axis=1)
    datas = [mujoco.MjData(models[0]) for _ in range(threads)]
    run = lambda: rollout.rollout(models, datas, initial, control, control_spec=control_spec)
    run()  # warm-up
    t0 = time.perf_counter()
    run()
    seconds = time.perf_counter() - t0
    physics = num_envs * steps * SUBSTEPS / seconds
    return {"what": f"mujoco C rollout, {threads} threads", "task": task.name, "envs": num_envs,
            "compile_s": 0.0, "control_steps_per_s": physics / SUBSTEPS, "physics_steps_per_s": physics,
            "nan": False}


def bench_demos(task, num: int, steps: int | None) -> dict:
    t0 = time.perf_counter()
    episodes = collect_expert_episodes(task, keys_from_seeds(np.arange(num)), render=True,
                                       collector=make_collector(task, render=True, steps=steps))
    jax.block_until_ready(episodes["rgb"])
    seconds = time.perf_counter() - t0
    return {"what": "demos with rgbd (compile included)", "task": task.name, "envs": num,
            "steps": int(episodes["phase"].shape[1]), "seconds": round(seconds, 1),
            "success_rate": float(np.mean(episodes["success"]))}

def _guarded(run, what: str, task_name: str, num_envs: int) -> dict:
    """One table row; a failure (e.g. out of device memory at 8192 envs) becomes a row with its error."""
    try:
        return run()
    except Exception as err:  # noqa: BLE001 -- the table should keep the rows that did run
        return {"what": what, "task": task_name, "envs": num_envs, "error": f"{type(err).__name__}: {err}"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="wipe", help="comma-separated task names (e.g. wipe,wipe_general,peel,chop)")
    parser.add_argument("--envs", default="1,8,64,512,1024,4096,8192")
    parser.add_argument("--steps", type=int, default=10, help="control steps (x50 physics steps) per timed call")
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--render", choices=["both", "on", "off"], default="both")
    parser.add_argument("--start-step", type=int, default=0,
                        help="untimed expert control steps before timing (e.g. 90 puts wipe in its contact phase)")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="MuJoCo C threads (0 skips it)")
    parser.add_argument("--demos", type=int, default=0, help="also time collecting this many demos with RGB-D")
    parser.add_argument("--demo-steps", type=int, default=None, help="T_max for --demos (default the task's)")
    parser.add_argument("--out", default=None, help="JSON output path")
    args = parser.parse_args()
    envs = [int(e) for e in args.envs.split(",") if e]
    if not envs or min(envs) < 1:
        raise ValueError(f"--envs must be positive integers, got {args.envs!r}")
    renders = {"both": [False, True], "on": [True], "off": [False]}[args.render]
    result = {"jax": jax.__version__, "mujoco": mujoco.__version__, "devices": [str(d) for d in jax.devices()],
              "host": platform.node(), "cpu_count": os.cpu_count(), "steps": args.steps,
              "start_step": args.start_step, "rows": []}
    print(f"{'what':<34} {'task':<13} {'envs':>6} {'compile s':>9} {'control/s':>11} {'physics/s':>12}")
    for name in args.tasks.split(","):
        task = sim.make(name)
        for num_envs in envs:
            start = expert_states(task, num_envs, args.start_step)
            runs = [(f"mjx{' + rgbd' if r else ''}",
                     lambda r=r: bench_mjx(task, num_envs, args.steps, r, args.reps, start)) for r in renders]
            if args.threads > 0:
                runs.append((f"mujoco C rollout, {args.threads} threads",
                             lambda: bench_mujoco_c(task, num_envs, args.steps, args.threads, start[0])))
            for what, run in runs:
                row = _guarded(run, what, name, num_envs)
                if "error" in row:
                    print(f"{what:<34} {name:<13} {num_envs:>6}  failed: {row['error'][:80]}", flush=True)
                else:
                    print(f"{row['what']:<34} {row['task']:<13} {row['envs']:>6} {row['compile_s']:>9.1f} "
                          f"{row['control_steps_per_s']:>11.1f} {row['physics_steps_per_s']:>12.0f}", flush=True)
                result["rows"].append(row)
                if args.out:  # after every row: a run cut off by a time limit keeps what it measured
                    write_json_atomic(args.out, result)
        if args.demos:
            row = bench_demos(task, args.demos, args.demo_steps)
            print(f"{row['what']:<34} {row['task']:<13} {row['envs']:>6} {row['seconds']:>9.1f} s "
                  f"({row['steps']} steps, success {row['success_rate']:.2f})", flush=True)
            result["rows"].append(row)
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()
