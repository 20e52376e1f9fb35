"""Benchmark: ray-cast RGB-D frames per second vs number of environments.

Renders a stand-in of a task scene (table plane, board, tool, a gripper of boxes and a capsule: 8
primitives, what a task camera's static geom list holds) at the camera config's resolution (default
96x128), jitted and vmapped over environments. Prints a table and writes JSON with ``--out``.

    python experiments/bench/render.py --envs 1 4 16            # a CPU, minutes
    python experiments/bench/render.py --envs 64 256 1024 4096 --out render_gpu.json   # one GPU
"""

from __future__ import annotations

import argparse
import platform
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from foarjax.common.atomic_io import write_json_atomic
from foarjax.sim.camera import CameraConfig, renderable_geom_ids, render_rgbd

STAND_IN = """<mujoco><asset><material name="m" rgba="0.8 0.8 0.8 1"/></asset>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom type="plane" size="1 1 0.01" material="m"/>
    <geom type="box" pos="0.5 0 0.01" size="0.2 0.15 0.01" rgba="0.9 0.9 0.95 1"/>
    <body pos="0.45 0.05 0.05"><freejoint/><geom type="box" size="0.04 0.02 0.015" rgba="0.2 0.3 0.9 1"/></body>
    <body pos="0.5 0 0.3"><freejoint/><geom type="box" size="0.025 0.05 0.02" rgba="0.2 0.2 0.2 1"/>
      <geom type="box" pos="0 0.03 -0.1" size="0.012 0.005 0.012"/><geom type="box" pos="0 -0.03 -0.1" size="0.012 0.005 0.012"/>
      <geom type="capsule" pos="0 0 0.1" size="0.02 0.08"/></body>
  </worldbody></mujoco>"""


def scene(cfg: CameraConfig):
    """(mjx model, one mjx data, geom ids, scene name)."""
    m = mujoco.MjModel.from_xml_string(STAND_IN)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return mjx.put_model(m), mjx.put_data(m, d), renderable_geom_ids(m, cfg), "stand-in (plane, 6 boxes, capsule)"


def bench(num_envs: int, cfg: CameraConfig, repeats: int) -> dict:
    mx, dx, geom_ids, name = scene(cfg)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_envs,) + jnp.shape(x)), dx)
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    render = jax.jit(jax.vmap(lambda data, key: render_rgbd(mx, data, cfg, key, geom_ids=geom_ids)))
    start = time.perf_counter()
    jax.block_until_ready(render(batch, keys))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(repeats):
        out = render(batch, keys)
    jax.block_until_ready(out)
    per_call = (time.perf_counter() - start) / repeats
    return {"envs": num_envs, "geoms": len(geom_ids), "scene": name, "compile_s": compile_s,
            "ms_per_batch": 1e3 * per_call, "frames_per_s": num_envs / per_call}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None, help="write results as JSON here")
    args = parser.parse_args()
    cfg = CameraConfig(width=args.width, height=args.height)
    rows = []
    print(f"device: {jax.devices()[0].device_kind}  resolution {args.height}x{args.width}")
    print(f"{'envs':>6} {'compile s':>10} {'ms/batch':>10} {'frames/s':>12}")
    for n in args.envs:
        row = bench(n, cfg, args.repeats)
        rows.append(row)
        print(f"{n:>6} {row['compile_s']:>10.2f} {row['ms_per_batch']:>10.2f} {row['frames_per_s']:>12.1f}", flush=True)
    if args.out:
        result = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
                  "jax": jax.__version__, "host": platform.processor() or platform.machine(),
                  "height": args.height, "width": args.width, "rows": rows}
        write_json_atomic(args.out, result, indent=2)


if __name__ == "__main__":
    main()
