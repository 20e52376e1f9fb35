"""Can a policy find an object in its point cloud to the precision a grasp needs?

A synthetic probe of the point-cloud policies, apart from the simulator and the expert: each scene
is a tilted table (camera frame, ~7 mm between points as from the 128x96 wipe camera) with an
eraser-like box (100 x 60 x 30 mm, blue) and a 30 mm-wide handle on top, placed uniformly over
130 x 70 mm of the table as wipe's reset does. The target chunk is the handle's centre (20 equal
steps, identity rotation, half-open width), normalized with 0.2 m per unit as a demonstration-sized
action range would be. The policy trains on ``--scenes`` fixed scenes (0: a fresh draw every step)
and is scored by the DDIM sample's first-action position error on held-out scenes (and on its
training scenes), against the error of ignoring the cloud (predicting the mean position).

The grasp fails beyond ~16 mm of sideways error (experiments/results/task_measurements.md), so the question
is whether the error gets below that, and after how many samples.

    python experiments/localization_probe.py --policy rise --preset small --steps 2000 --batch 16 \
        --scenes 50 --out runs/localization_probe

Prints a table per evaluation; writes ``probe.json`` and ``probe.png`` into ``--out`` (atomically).
The train/eval loop (``train_and_evaluate`` over a ``SceneSource``) also scores rendered wipe scenes in
experiments/cloud_resolution.py.
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foarjax import policy as policy_lib
from foarjax.common.atomic_io import new_figure, save_figure_atomic, write_json_atomic
from foarjax.training.step import TrainConfig, init_train_state, make_train_step

TABLE_CENTRE = np.array([0.0, 0.12, 0.78])  # m, camera frame
TABLE_U = np.array([1.0, 0.0, 0.0])  # along the table, camera x
TABLE_V = np.array([0.0, -0.5, 0.866])  # along the table, away from the camera
TABLE_N = np.cross(TABLE_U, TABLE_V)  # table normal, towards the camera (camera -y, -z)
PLACE_HALF = np.array([0.065, 0.035])  # m, uniform placement half-widths along U and V
METRES_PER_UNIT = 0.2  # normalized action unit


def _box_surface(key, n, centre_uv, half, height, lift):
    """(n, 3) points on the top and four sides of a box on the table; half (hu, hv) m, height m."""
    k_face, k_a, k_b = jax.random.split(key, 3)
    face = jax.random.randint(k_face, (n,), 0, 5)  # 0 top, 1/2 +-U side, 3/4 +-V side
    a = jax.random.uniform(k_a, (n,), minval=-1.0, maxval=1.0)
    b = jax.random.uniform(k_b, (n,), minval=0.0, maxval=1.0)
    u = jnp.where(face == 0, a * half[0], jnp.where(face == 1, half[0], jnp.where(face == 2, -half[0], a * half[0])))
    v = jnp.where(face == 0, (2 * b - 1) * half[1],
                  jnp.where(face <= 2, a * half[1], jnp.where(face == 3, half[1], -half[1])))
    h = jnp.where(face == 0, height, b * height) + lift
    uv = centre_uv + jnp.stack([u, v], -1)
    return (jnp.asarray(TABLE_CENTRE) + uv[:, :1] * jnp.asarray(TABLE_U) + uv[:, 1:] * jnp.asarray(TABLE_V)
            + h[:, None] * jnp.asarray(TABLE_N))


def target_chunk(target: jnp.ndarray, centre, horizon: int) -> jnp.ndarray:
    """(B, horizon, 10) float32 normalized action chunk that goes to ``target`` (B, 3) m and stays: xyz
    (target - centre) / ``METRES_PER_UNIT`` at every step, identity rotation, half-open width (0)."""
    xyz_norm = (target - jnp.asarray(centre, jnp.float32)) / METRES_PER_UNIT
    rest = jnp.broadcast_to(jnp.asarray([1.0, 0, 0, 0, 1.0, 0, 0.0]), (target.shape[0], 7))
    step = jnp.concatenate([xyz_norm, rest], -1)
    return jnp.broadcast_to(step[:, None], (target.shape[0], horizon, 10)).astype(jnp.float32)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def scenes(key, batch: int, num_points: int, horizon: int):
    """-> (obs dict with cloud_xyz/rgb/mask (B, N, .), actions (B, horizon, 10), handle xyz (B, 3) m)."""
    n_box, n_handle = num_points // 10, num_points // 25
    n_table = num_points - n_box - n_handle

    def one(k):
        k_place, k_table, k_box, k_handle, k_noise, k_col = jax.random.split(k, 6)
        place = jax.random.uniform(k_place, (2,), minval=-1.0, maxval=1.0) * jnp.asarray(PLACE_HALF)
        uv = jax.random.uniform(k_table, (n_table, 2), minval=-1.0, maxval=1.0) * jnp.asarray([0.33, 0.28])
        table = jnp.asarray(TABLE_CENTRE) + uv[:, :1] * jnp.asarray(TABLE_U) + uv[:, 1:] * jnp.asarray(TABLE_V)
        inside = jnp.all(jnp.abs(uv - place) < jnp.asarray([0.05, 0.03]), axis=-1)  # hidden under the box
        box = _box_surface(k_box, n_box, place, jnp.asarray([0.05, 0.03]), 0.03, 0.0)
        handle = _box_surface(k_handle, n_handle, place, jnp.asarray([0.03, 0.015]), 0.02, 0.03)
        xyz = jnp.concatenate([table, box, handle]) + 0.002 * jax.random.normal(k_noise, (num_points, 3))
        colour = jnp.concatenate([jnp.broadcast_to(jnp.asarray([0.55, 0.5, 0.45]), (n_table, 3)),
                                  jnp.broadcast_to(jnp.asarray([0.2, 0.3, 0.8]), (n_box, 3)),
                                  jnp.broadcast_to(jnp.asarray([0.15, 0.15, 0.15]), (n_handle, 3))])
        rgb = jnp.clip(colour + 0.04 * jax.random.normal(k_col, colour.shape), 0.0, 1.0)
        mask = jnp.concatenate([~inside, jnp.ones((n_box + n_handle,), bool)])
        target = (jnp.asarray(TABLE_CENTRE) + place[0] * jnp.asarray(TABLE_U) + place[1] * jnp.asarray(TABLE_V)
                  + 0.04 * jnp.asarray(TABLE_N))
        return xyz, rgb, mask, target

    xyz, rgb, mask, target = jax.vmap(one)(jax.random.split(key, batch))
    obs = {"cloud_xyz": xyz.astype(jnp.float32), "cloud_rgb": rgb.astype(jnp.float32), "cloud_mask": mask}
    return obs, target_chunk(target, TABLE_CENTRE, horizon), target


class SceneSource(NamedTuple):
    """What the train/eval loop needs from a scene generator (synthetic here, rendered in
    experiments/cloud_resolution.py). Camera frame, m; clouds as the policy's obs dict.

    draw(key) -> (obs, actions (B, T_a, 10)): one training batch, jittable; train_obs / train_actions /
    train_target (S, 3): training scenes scored as they train; held_obs / held_target (E, 3): held-out
    scenes; centre (3,): the point the actions are normalized around (``target_chunk``); normal (3,): the
    table's unit normal, the direction the sideways error leaves out."""

    draw: Callable
    train_obs: dict
    train_actions: jnp.ndarray
    train_target: jnp.ndarray
    held_obs: dict
    held_target: jnp.ndarray
    centre: np.ndarray
    normal: np.ndarray


def mean_guess_mm(target) -> np.ndarray:
    """(E,) mm: the miss of ignoring the cloud, i.e. predicting the mean of the targets (E, 3) m."""
    target = np.asarray(target)
    return np.linalg.norm(target - target.mean(0), axis=-1) * 1000


def train_and_evaluate(pol, cfg, train_cfg: TrainConfig, source: SceneSource, *, eval_every: int,
                       k_init, k_train, log: Callable = print) -> list[dict]:
    """Train ``pol`` on ``source.draw`` for ``train_cfg.total_steps`` steps; every ``eval_every`` steps score
    the EMA params' DDIM first action on the held-out and the training scenes. -> one row per evaluation
    (step, samples, loss, held-out and training first-action errors in mm, BatchNorm check, seconds per
    step); each row is also logged as a table line."""
    state = jax.jit(lambda: init_train_state(pol, cfg, train_cfg, k_init))()
    step = make_train_step(pol, cfg, train_cfg)
    centre, normal = jnp.asarray(source.centre, jnp.float32), jnp.asarray(source.normal, jnp.float32)

    @jax.jit
    def train_chunk(state, k):
        def body(state, k):
            obs, actions = source.draw(k)
            batch = {**obs, "action": actions, "contact": jnp.zeros((actions.shape[0],), jnp.float32)}
            state, metrics = step(state, batch)
            return state, metrics["loss"]
        return jax.lax.scan(body, state, jax.random.split(k, eval_every))

    sample = pol.sample_fn(cfg)

    @jax.jit
    def first_action_error_mm(params, model_state, obs, target, k):
        _, chunk = sample(params, model_state, obs, k)
        err = chunk[:, 0, :3] * METRES_PER_UNIT + centre - target
        sideways = err - jnp.sum(err * normal, -1, keepdims=True) * normal
        return 1000 * jnp.linalg.norm(err, axis=-1), 1000 * jnp.linalg.norm(sideways, axis=-1)

    @functools.partial(jax.jit, static_argnames="train")
    def denoising_loss(params, model_state, obs, actions, k, train):
        batch = {**obs, "action": actions, "contact": jnp.zeros((actions.shape[0],), jnp.float32)}
        return pol.loss(params, model_state, cfg, batch, k, train=train)[0]

    log(f"{'step':>6} {'samples':>8} {'loss':>8} {'held-out mm':>12} {'sideways':>9} {'<=15 mm':>8} "
        f"{'train mm':>9} {'loss bn-batch':>13} {'bn-running':>10} {'s/step':>7}")
    rows, done = [], 0
    while done < train_cfg.total_steps:
        t0 = time.perf_counter()
        state, losses = train_chunk(state, jax.random.fold_in(k_train, done))
        losses = np.asarray(losses)
        dt = (time.perf_counter() - t0) / eval_every
        done += eval_every
        params = state.ema_params
        held, held_side = (np.asarray(a) for a in first_action_error_mm(
            params, state.model_state, source.held_obs, source.held_target, jax.random.PRNGKey(7)))
        train, _ = (np.asarray(a) for a in first_action_error_mm(
            params, state.model_state, source.train_obs, source.train_target, jax.random.PRNGKey(8)))
        # BatchNorm check: the loss of the same noise draws with batch statistics and with running ones
        loss_args = (params, state.model_state, source.train_obs, source.train_actions, jax.random.PRNGKey(9))
        loss_batch_stats = float(denoising_loss(*loss_args, train=True))
        loss_running_stats = float(denoising_loss(*loss_args, train=False))
        row = {"step": done, "samples": done * train_cfg.batch_size, "loss": float(losses[-50:].mean()),
               "train_scene_loss_batch_stats": loss_batch_stats,
               "train_scene_loss_running_stats": loss_running_stats,
               "held_out_mm_median": float(np.median(held)),
               "held_out_sideways_mm_median": float(np.median(held_side)),
               "held_out_within_15mm": float(np.mean(held_side <= 15.0)),
               "train_mm_median": float(np.median(train)), "seconds_per_step": dt}
        rows.append(row)
        log(f"{done:>6} {row['samples']:>8} {row['loss']:>8.4f} {row['held_out_mm_median']:>12.1f} "
            f"{row['held_out_sideways_mm_median']:>9.1f} {row['held_out_within_15mm']:>8.2f} "
            f"{row['train_mm_median']:>9.1f} {loss_batch_stats:>13.4f} {loss_running_stats:>10.4f} {dt:>7.3f}")
    return rows


def synthetic_source(args, horizon: int, k_eval, k_pool) -> SceneSource:
    """The synthetic scenes as a ``SceneSource``: ``args.scenes`` fixed training scenes (0: fresh draws)."""
    pool = scenes(k_pool, max(args.scenes, 1), args.points, horizon)

    def draw(k):
        if args.scenes == 0:
            obs, actions, _ = scenes(k, args.batch, args.points, horizon)
            return obs, actions
        idx = jax.random.randint(k, (args.batch,), 0, args.scenes)
        return jax.tree_util.tree_map(lambda a: a[idx], pool[0]), pool[1][idx]

    held_obs, _, held_target = scenes(k_eval, args.eval_scenes, args.points, horizon)
    n_train_eval = min(args.eval_scenes, max(args.scenes, 1))
    return SceneSource(draw=draw, train_obs=jax.tree_util.tree_map(lambda a: a[:n_train_eval], pool[0]),
                       train_actions=pool[1][:n_train_eval], train_target=pool[2][:n_train_eval],
                       held_obs=held_obs, held_target=held_target, centre=TABLE_CENTRE,
                       normal=TABLE_N / np.linalg.norm(TABLE_N))


def probe_train_config(args) -> TrainConfig:
    """The probe's optimizer: AdamW at ``args.lr``, warm-up a tenth of the run (at most 500), EMA on."""
    return TrainConfig(lr=args.lr, warmup_steps=min(500, args.steps // 10), total_steps=args.steps,
                       batch_size=args.batch, ema=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="rise")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--points", type=int, default=1536)
    ap.add_argument("--scenes", type=int, default=50, help="fixed training scenes; 0 = a fresh draw every step")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--eval-scenes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/localization_probe")
    args = ap.parse_args(argv)
    if args.steps % args.eval_every:
        ap.error(f"--steps {args.steps} must be a multiple of --eval-every {args.eval_every}")

    pol = policy_lib.get(args.policy)
    cfg = policy_lib.policy_preset(args.preset, args.policy)
    key = jax.random.PRNGKey(args.seed)
    k_init, k_train, k_eval, k_pool = jax.random.split(key, 4)
    source = synthetic_source(args, cfg.action_horizon, k_eval, k_pool)
    mean_guess = mean_guess_mm(source.held_target)
    print(f"{args.policy} {args.preset}: batch {args.batch}, {args.points} points, "
          f"{args.scenes or 'fresh'} training scenes; ignoring the cloud misses by "
          f"{np.median(mean_guess):.1f} mm (median)")
    rows = train_and_evaluate(pol, cfg, probe_train_config(args), source, eval_every=args.eval_every,
                              k_init=k_init, k_train=k_train, log=functools.partial(print, flush=True))

    result = {"config": {**vars(args), "device": str(jax.devices()[0].device_kind)},
              "mean_guess_mm_median": float(np.median(mean_guess)), "rows": rows}
    os.makedirs(args.out, exist_ok=True)
    write_json_atomic(os.path.join(args.out, "probe.json"), result)
    fig, ax = new_figure(figsize=(6, 3.5))
    steps = [r["step"] for r in rows]
    ax.plot(steps, [r["held_out_sideways_mm_median"] for r in rows], "o-", label="held-out, sideways")
    ax.plot(steps, [r["train_mm_median"] for r in rows], "s-", label="training scenes")
    ax.axhline(result["mean_guess_mm_median"], color="grey", ls="--", label="ignoring the cloud")
    ax.axhline(15.0, color="red", ls=":", label="grasp tolerance")
    ax.set_xlabel("train step")
    ax.set_ylabel("first-action error, median (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, os.path.join(args.out, "probe.png"))
    return result


if __name__ == "__main__":
    main()
