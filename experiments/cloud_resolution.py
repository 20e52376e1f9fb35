"""Which camera resolution, crop, points per cloud and voxel size let a policy find the eraser's handle?

The localization probe (experiments/localization_probe.py) on real renders of the ``wipe`` task: for each
configuration, the task is reset from ``--train-scenes`` training seeds and ``--eval-scenes`` held-out
seeds, rendered with the task's own ray-cast camera at that resolution, and each frame becomes a cloud
through the training pipeline's own cloud steps (``foarjax.data.pipeline.build_observation``: depth to
camera-frame points, workspace crop, ``--points`` drawn at random from the cropped ones, afresh for every
training sample). The target is the centre of the eraser's handle (the nominal grasp point, from the
simulator's geom pose) in the camera frame, normalized as the probe does (0.2 m per unit around the
middle of the eraser's placement range). The point-cloud policy learns it with the probe's train/eval
loop and is scored by the median sideways error of its DDIM first action on the held-out scenes.

    python experiments/cloud_resolution.py --resolutions 128x96,256x192,320x240 --steps 1000 \\
        --batch 16 --out experiments/results/cloud_resolution

Per configuration it reports the error against samples seen, the samples needed to reach ``--target-mm``,
the mean points per cloud and occupied voxels (stride 1), render seconds per scene and train seconds per
step. Prints a markdown table; writes ``cloud_resolution.json`` (after every configuration) and
``cloud_resolution.png`` into ``--out``, atomically. Configurations run one after another.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import itertools
import json
import os
import sys
import time
from pathlib import Path

import foarjax  # noqa: F401  (sets the CPU XLA flags MJX needs before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from foarjax import policy as policy_lib
from foarjax.common.atomic_io import new_figure, save_figure_atomic, write_json_atomic
from foarjax.common.camera import CameraConfig, camera_intrinsics, camera_to_world
from foarjax.common.geometry import invert_transform, transform_points
from foarjax.data.pipeline import PipelineConfig, build_observation
from foarjax.nn.sparse.resnet14 import sparse_site_counts
from foarjax.sim.tasks.wipe import make_wipe


def _load_probe():
    spec = importlib.util.spec_from_file_location("localization_probe", Path(__file__).with_name("localization_probe.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


probe = _load_probe()

# Named workspace crops (world frame, m): the pipeline's default, and a box around the eraser's placement
# range (reset's x 0.42-0.55, y -0.24 to -0.17, turned up to 30 deg, so +-0.07 m more) up to 0.1 m high.
CROPS = {"workspace": (PipelineConfig.crop_min, PipelineConfig.crop_max),
         "eraser": ((0.35, -0.31, 0.006), (0.62, -0.10, 0.1))}
RENDER_CHUNK = 8  # scenes per vmapped render call: bounds the ray caster's (geoms, rays) intermediates
HELD_OUT_SEED_OFFSET = 1_000_000  # held-out scenes use reset seeds from here on, training ones from 0
# flags that must match for ``--resume`` to add configurations to earlier results
TRAINING_FLAGS = ("policy", "preset", "steps", "batch", "train_scenes", "eval_scenes", "lr", "eval_every", "seed",
                  "target_mm")


def parse_resolution(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H), both positive integers; ValueError otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts) or min(int(p) for p in parts) < 1:
        raise ValueError(f"--resolutions: {text!r} is not WIDTHxHEIGHT with positive integers (e.g. 256x192)")
    return int(parts[0]), int(parts[1])


def parse_points(text: str) -> int | None:
    """'N' -> N points per cloud, 'all' -> None (every pixel, the training default); ValueError otherwise."""
    if text == "all":
        return None
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"--points: {text!r} is neither a positive integer nor 'all'")
    return int(text)


def parse_voxel(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 < value < 0.1:
        raise ValueError(f"--voxels: {text!r} is not a voxel size in metres in (0, 0.1)")
    return value


def parse_crop(text: str) -> str:
    if text not in CROPS:
        raise ValueError(f"--crops: unknown crop {text!r}; known: {list(CROPS)}")
    return text


def _split_list(text: str, parse) -> list:
    return [parse(item.strip()) for item in text.split(",") if item.strip()]


def scene_keys(first_seed: int, num: int) -> jnp.ndarray:
    """(num, 2) reset keys ``PRNGKey(first_seed + i)``."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(first_seed, first_seed + num))


def make_renderer(task):
    """-> render(keys (S, 2)) -> (rgb (S, H, W, 3) uint8, depth (S, H, W) m, handle centre (S, 3) world m),
    jitted per chunk of ``RENDER_CHUNK`` scenes: reset from each key, render with the key's noise."""
    def one(key):
        state = task.reset(key)
        rgb, depth = task.render(state, jax.random.fold_in(key, 1))
        return rgb, depth, state.data.geom_xpos[task.handle_geom]

    chunk = jax.jit(jax.vmap(one))

    def render(keys):
        pad = (-keys.shape[0]) % RENDER_CHUNK
        padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
        parts = [chunk(padded[i:i + RENDER_CHUNK]) for i in range(0, padded.shape[0], RENDER_CHUNK)]
        return tuple(jnp.concatenate(p)[:keys.shape[0]] for p in zip(*parts))

    return render


def placement_centre_world(task) -> np.ndarray:
    """(3,) world m: the handle's centre for an eraser in the middle of reset's placement range."""
    c = task.cfg
    return np.array([np.mean(c.eraser_x), np.mean(c.eraser_y),
                     2 * c.pad_half_size[2] + c.handle_half_size[2]])


def cloud_fn(cam_cfg: CameraConfig, pipe_cfg: PipelineConfig):
    """-> clouds(rgb (B, H, W, 3) uint8, depth (B, H, W) m, key) -> {cloud_xyz, cloud_rgb, cloud_mask}: the
    pipeline's observation, its image and F/T left out (this probe's policy sees neither)."""
    intrinsics, cam_to_world = camera_intrinsics(cam_cfg), camera_to_world(cam_cfg)
    no_ft_scale = {"ft_scale": np.ones(6, np.float32)}

    def clouds(rgb, depth, key):
        batch = rgb.shape[0]
        obs = build_observation(rgb, depth, jnp.broadcast_to(intrinsics, (batch, 3, 3)),
                                jnp.broadcast_to(cam_to_world, (batch, 4, 4)), jnp.zeros((batch, 1, 6)),
                                pipe_cfg, no_ft_scale, key)
        return {k: obs[k] for k in ("cloud_xyz", "cloud_rgb", "cloud_mask")}

    return clouds


def rendered_source(config: dict, *, train_scenes: int, eval_scenes: int, batch: int, horizon: int,
                    key) -> tuple[object, dict]:
    """A ``probe.SceneSource`` of rendered wipe scenes for one configuration (keys resolution, crop, points,
    voxel) and its render measurements (seconds per scene after compilation, compile seconds)."""
    width, height = config["resolution"]
    task = make_wipe(camera=CameraConfig(width=width, height=height))
    cam_cfg = task.cfg.camera
    crop_min, crop_max = CROPS[config["crop"]]
    # image_size 8: build_observation always resizes the RGB frame for the contact predictor; RISE has none
    pipe_cfg = PipelineConfig(num_points=config["points"], crop_min=crop_min, crop_max=crop_max, image_size=8)
    render = make_renderer(task)
    t0 = time.perf_counter()
    jax.block_until_ready(render(scene_keys(0, 1)))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rgb, depth, handle_world = jax.block_until_ready(render(scene_keys(0, train_scenes)))
    held_rgb, held_depth, held_world = jax.block_until_ready(render(scene_keys(HELD_OUT_SEED_OFFSET, eval_scenes)))
    render_s = (time.perf_counter() - t0) / (train_scenes + eval_scenes)

    world_to_cam = invert_transform(camera_to_world(cam_cfg))
    centre = np.asarray(transform_points(world_to_cam, jnp.asarray(placement_centre_world(task)[None], jnp.float32)))[0]
    normal = np.asarray(camera_to_world(cam_cfg))[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # world up, camera frame
    target, held_target = transform_points(world_to_cam, handle_world), transform_points(world_to_cam, held_world)
    actions = probe.target_chunk(target, centre, horizon)
    clouds = cloud_fn(cam_cfg, pipe_cfg)

    def draw(k):
        k_pick, k_points = jax.random.split(k)
        idx = jax.random.randint(k_pick, (batch,), 0, train_scenes)
        return clouds(rgb[idx], depth[idx], k_points), actions[idx]

    n_train_eval = min(eval_scenes, train_scenes)
    k_train, k_held = jax.random.split(key)
    source = probe.SceneSource(
        draw=draw, train_obs=clouds(rgb[:n_train_eval], depth[:n_train_eval], k_train),
        train_actions=actions[:n_train_eval], train_target=target[:n_train_eval],
        held_obs=clouds(held_rgb, held_depth, k_held), held_target=held_target, centre=centre, normal=normal)
    return source, {"render_seconds_per_scene": render_s, "render_compile_seconds": compile_s}


def samples_to_reach(rows: list[dict], target_mm: float) -> int | None:
    """Samples seen at the first evaluation whose held-out sideways median is within ``target_mm``."""
    return next((r["samples"] for r in rows if r["held_out_sideways_mm_median"] <= target_mm), None)


def config_label(config: dict) -> str:
    width, height = config["resolution"]
    points = "all" if config["points"] is None else config["points"]
    return f"{width}x{height} {config['crop']} {points} pts {config['voxel'] * 1000:g} mm"


def markdown_table(results: list[dict], target_mm: float) -> str:
    lines = [f"| configuration | points / cloud | voxels (stride 1) | render s / scene | train s / step "
             f"| held-out sideways, last (mm) | best (mm) | samples to <= {target_mm:g} mm |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows, reached = r["rows"], r["samples_to_target"]
        lines.append(f"| {r['label']} | {r['mean_points']:.0f} | {r['mean_voxels']:.0f} "
                     f"| {r['render_seconds_per_scene']:.3f} | {r['train_seconds_per_step']:.2f} "
                     f"| {rows[-1]['held_out_sideways_mm_median']:.1f} "
                     f"| {min(x['held_out_sideways_mm_median'] for x in rows):.1f} "
                     f"| {'not reached' if reached is None else reached} |")
    return "\n".join(lines)


def plot(results: list[dict], target_mm: float, path: str) -> None:
    fig, ax = new_figure(figsize=(6.5, 4))
    for r in results:
        ax.plot([x["samples"] for x in r["rows"]], [x["held_out_sideways_mm_median"] for x in r["rows"]], "o-",
                label=r["label"])
    if results:
        ax.axhline(results[0]["mean_guess_mm_median"], color="grey", ls="--", label="ignoring the cloud")
    ax.axhline(target_mm, color="red", ls=":", label=f"{target_mm:g} mm")
    ax.set_xlabel("training samples seen")
    ax.set_ylabel("held-out first-action error, sideways, median (mm)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def run_config(config: dict, args, pol, base_cfg, log) -> dict:
    """Render, train and score one configuration; -> its result dict."""
    import dataclasses

    cfg = dataclasses.replace(base_cfg, point_encoder=dataclasses.replace(base_cfg.point_encoder,
                                                                          voxel_size=config["voxel"]))
    k_init, k_train, k_clouds = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    source, render = rendered_source(config, train_scenes=args.train_scenes, eval_scenes=args.eval_scenes,
                                     batch=args.batch, horizon=cfg.action_horizon, key=k_clouds)
    counts = sparse_site_counts(cfg.point_encoder, source.held_obs["cloud_xyz"], source.held_obs["cloud_mask"])
    mean_points = float(np.mean(np.asarray(source.held_obs["cloud_mask"]).sum(1)))
    mean_voxels = float(np.mean(np.asarray(counts["stride1"])))
    mean_guess = float(np.median(probe.mean_guess_mm(source.held_target)))
    log(f"[{config_label(config)}] rendered {args.train_scenes} + {args.eval_scenes} scenes at "
        f"{render['render_seconds_per_scene']:.3f} s/scene (compile {render['render_compile_seconds']:.1f} s); "
        f"{mean_points:.0f} points, {mean_voxels:.0f} voxels per cloud; ignoring the cloud misses by "
        f"{mean_guess:.1f} mm")
    rows = probe.train_and_evaluate(pol, cfg, probe.probe_train_config(args), source, eval_every=args.eval_every,
                                    k_init=k_init, k_train=k_train, log=log)
    seconds = [r["seconds_per_step"] for r in rows]
    return {"label": config_label(config), "config": {**config, "resolution": list(config["resolution"])},
            **render, "mean_points": mean_points, "mean_voxels": mean_voxels,
            "max_voxels": int(np.max(np.asarray(counts["stride1"]))),
            "dropped_points": int(np.sum(np.asarray(counts["dropped_points"]))),
            "mean_guess_mm_median": mean_guess,
            # the first chunk includes the train step's compilation
            "train_seconds_per_step": float(np.median(seconds[1:] if len(seconds) > 1 else seconds)),
            "samples_to_target": samples_to_reach(rows, args.target_mm), "rows": rows}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", default="128x96,256x192,320x240", help="comma-separated WIDTHxHEIGHT")
    ap.add_argument("--crops", default="workspace", help=f"comma-separated crop names {list(CROPS)}")
    ap.add_argument("--points", default="2048", help="comma-separated points per cloud ('all': every pixel)")
    ap.add_argument("--voxels", default="0.005", help="comma-separated voxel sizes (m)")
    ap.add_argument("--policy", default="rise")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--train-scenes", type=int, default=200)
    ap.add_argument("--eval-scenes", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--target-mm", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/cloud_resolution")
    ap.add_argument("--resume", action="store_true",
                    help="keep the results already in --out (same training flags) and add the configurations not there")
    return ap


def parse_configs(args) -> list[dict]:
    """The configurations, every combination of the flags' lists; ValueError on a bad flag."""
    lists = (_split_list(args.resolutions, parse_resolution), _split_list(args.crops, parse_crop),
             _split_list(args.points, parse_points), _split_list(args.voxels, parse_voxel))
    if not all(lists):
        raise ValueError("--resolutions, --crops, --points and --voxels each need at least one value")
    for name in ("steps", "batch", "train_scenes", "eval_scenes", "eval_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.steps % args.eval_every:
        raise ValueError(f"--steps {args.steps} must be a multiple of --eval-every {args.eval_every}")
    return [dict(resolution=r, crop=c, points=p, voxel=v) for r, c, p, v in itertools.product(*lists)]


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    try:
        configs = parse_configs(args)
        pol = policy_lib.get(args.policy)
        base_cfg = policy_lib.policy_preset(args.preset, args.policy)
    except ValueError as err:
        sys.exit(f"cloud_resolution: error: {err}")
    log = functools.partial(print, flush=True)
    log(f"{len(configs)} configuration(s); {args.policy} {args.preset}, batch {args.batch}, {args.steps} steps, "
        f"{args.train_scenes} training + {args.eval_scenes} held-out scenes")
    os.makedirs(args.out, exist_ok=True)
    json_path = os.path.join(args.out, "cloud_resolution.json")
    result = {"config": {**vars(args), "device": str(jax.devices()[0].device_kind)}, "results": []}
    if args.resume and os.path.exists(json_path):
        with open(json_path) as f:
            earlier = json.load(f)
        changed = [k for k in TRAINING_FLAGS if earlier["config"].get(k) != getattr(args, k)]
        if changed:
            sys.exit(f"cloud_resolution: error: --resume: {json_path} was trained with other {changed}")
        result["results"] = earlier["results"]
    done = {r["label"] for r in result["results"]}
    for i, config in enumerate(configs):
        if config_label(config) in done:
            log(f"== configuration {i + 1}/{len(configs)}: {config_label(config)}: in {json_path} already")
            continue
        log(f"== configuration {i + 1}/{len(configs)}: {config_label(config)}")
        result["results"].append(run_config(config, args, pol, base_cfg, log))
        write_json_atomic(json_path, result)
        plot(result["results"], args.target_mm, os.path.join(args.out, "cloud_resolution.png"))
    result["table"] = markdown_table(result["results"], args.target_mm)
    write_json_atomic(json_path, result)
    log(result["table"])
    return result


if __name__ == "__main__":
    main()
