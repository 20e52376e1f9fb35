"""``python -m foarjax.demos``: scripted-expert demonstrations on MJX -> a dataset on disk.

    python -m foarjax.demos --task wipe --num 8 --out data/wipe          # CPU-sized default, minutes
    python -m foarjax.demos --task peel --num 1000 --batch 1000          # one GPU

Episodes are generated in vmapped batches (one jitted rollout per batch, compiled once; a short last
batch is padded with extra keys and trimmed), streamed into the dataset writer, then the dataset is
validated. For the first episode it writes previews into ``<out>/preview/``: a contact sheet of RGB
frames, a plot of the F/T trace with the future-contact labels shaded, and a ``.ply`` point cloud
back-projected from depth (camera frame).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from foarjax.atomic_io import folder_bytes, save_figure_atomic
from foarjax import _xla_env

TASKS = ("wipe", "wipe_general", "peel", "chop")
DISTURBANCES = ("none", "rewrite", "move", "both")


def parse_resolution(text: str) -> tuple[int, int]:
    """'64x48' -> (64, 48): a camera resolution WxH in positive integers."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        width = height = 0
    if width < 1 or height < 1:
        raise ValueError(f"expected WxH with positive integers, e.g. 64x48; got {text!r}")
    return width, height


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m foarjax.demos",
        description="Scripted-expert demonstrations on MJX (vmapped batches) -> a validated dataset on disk, "
                    "with previews of the first episode in <out>/preview/.")
    parser.add_argument("--task", default="wipe", help=f"one of {', '.join(TASKS)} (default wipe)")
    parser.add_argument("--num", type=int, default=8, help="number of episodes (default 8)")
    parser.add_argument("--out", default=None, help="dataset folder (default data/<task>)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed + i (default 0)")
    parser.add_argument("--batch", type=int, default=None,
                        help="episodes per vmapped rollout (default: min(num, 8); GPUs like 1024+)")
    parser.add_argument("--no-render", action="store_true", help="skip RGB-D rendering (no rgb/depth fields)")
    parser.add_argument("--disturbance", default="none", choices=DISTURBANCES,
                        help="robustness disturbance for wipe_general: new ink, board moved, or both (default none)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="cap the episode length in control steps at 10 Hz (default: the task's)")
    parser.add_argument("--camera", default=None, metavar="WxH", help="camera resolution, e.g. 64x48 (default: the task's, 128x96)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    parser.add_argument("--no-preview", action="store_true", help="skip the PNG/PLY previews")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--steps-per-call", type=int, default=None, metavar="K",
                        help="control steps per jitted call (default: the whole episode in one call; "
                             "docs/performance.md says when chunks are faster)")
    args = parser.parse_args(argv)
    if args.task not in TASKS:
        parser.error(f"unknown task {args.task!r}; choose one of {', '.join(TASKS)}")
    if args.num < 1:
        parser.error(f"--num must be >= 1, got {args.num}")
    if args.steps_per_call is not None and args.steps_per_call < 1:
        parser.error(f"--steps-per-call must be >= 1, got {args.steps_per_call}")
    if args.batch is not None and args.batch < 1:
        parser.error(f"--batch must be >= 1, got {args.batch}")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.disturbance != "none" and args.task != "wipe_general":
        parser.error(f"--disturbance {args.disturbance} applies to wipe_general only, not {args.task}")
    if args.camera is not None:
        try:
            args.camera = parse_resolution(args.camera)
        except ValueError:
            parser.error(f"--camera expects WxH with positive integers, e.g. 64x48; got {args.camera!r}")
    args.out = args.out or os.path.join("data", args.task)
    args.batch = min(args.batch or 8, args.num)
    return args


def build_task(args):
    """The task object with the command-line changes to its config applied."""
    from foarjax import sim

    task = sim.make(args.task)
    changes = {}
    if args.camera is not None:
        width, height = args.camera
        changes["camera"] = dataclasses.replace(task.cfg.camera, width=width, height=height)
    if args.disturbance != "none":
        changes["disturbance"] = "rewrite+move" if args.disturbance == "both" else args.disturbance
    return sim.make(args.task, **changes) if changes else task


def episode_seeds(seed: int, num: int):
    """(num,) int64 per-episode seeds ``seed, seed + 1, ...``: episode i does not depend on the batch
    size, and ``keys_from_seeds([s])`` regenerates any single episode on its own."""
    import numpy as np

    return np.arange(seed, seed + num, dtype=np.int64)


def stream_batches(rollout, seeds, batch: int, writer, *, progress: bool = True, desc: str = "demos") -> dict:
    """Compile ``rollout`` once for ``batch`` episodes, run it for all ``seeds`` (N,) and stream the
    episodes (with their ``seed``) into ``writer``; returns timing, per-episode ``success``/``score``
    and the number of env-steps run (``lane_steps``, padding included).

    ``rollout``: a ``make_collector`` loop or any jittable ``keys (B, 2) -> dict of stacked episode
    arrays``; the key of seed s is ``foarjax.sim.rollout.keys_from_seeds([s])``.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from foarjax.sim.rollout import keys_from_seeds

    seeds = np.asarray(seeds, np.int64)
    keys, num = keys_from_seeds(seeds), seeds.shape[0]
    start = time.perf_counter()
    if hasattr(rollout, "compile"):  # a ChunkedLoop compiles its own pieces
        compiled = rollout.compile(keys[:batch])
    else:
        compiled = jax.jit(rollout).lower(keys[:batch]).compile()
    compile_s = time.perf_counter() - start
    successes, scores, metrics, run_s, write_s, lane_steps = [], [], {}, 0.0, 0.0, 0
    with tqdm(total=num, unit="demo", disable=not progress, desc=desc) as bar:
        for first in range(0, num, batch):
            batch_keys = keys[first:first + batch]
            real = batch_keys.shape[0]
            if real < batch:  # pad to the compiled batch size rather than compile again
                batch_keys = jnp.concatenate([batch_keys, keys[:batch - real]])
            t0 = time.perf_counter()
            episodes = jax.device_get(compiled(batch_keys))
            run_s += time.perf_counter() - t0
            episodes = {k: np.asarray(v)[:real] for k, v in episodes.items()}
            episodes["seed"] = seeds[first:first + real]
            t0 = time.perf_counter()
            writer.add_episodes(episodes)
            write_s += time.perf_counter() - t0
            successes.append(episodes["success"])
            scores.append(episodes["score"])
            for name, value in episodes.items():
                if name.startswith("metric_") and value.ndim == 1:
                    metrics.setdefault(name[len("metric_"):], []).append(value)
            lane_steps += batch * episodes["ee_pos"].shape[1]
            bar.update(real)
    return {"compile_s": compile_s, "run_s": run_s, "write_s": write_s, "success": np.concatenate(successes),
            "score": np.concatenate(scores), "lane_steps": lane_steps,
            "metrics": {k: float(np.mean(np.concatenate(v))) for k, v in metrics.items()}}


def generate(args) -> dict:
    """Run the expert batches, write and validate the dataset; returns the summary numbers."""
    import jax

    from foarjax.config import to_dict
    from foarjax.data import DatasetWriter, validate_dataset
    from foarjax.sim.rollout import make_collector
    from foarjax.sim.scene import SUBSTEPS

    start = time.perf_counter()
    task = build_task(args)
    generator_config = {
        "command": "python -m foarjax.demos", "task": args.task, "num": args.num, "seed": args.seed,
        "batch": args.batch, "render": not args.no_render, "disturbance": args.disturbance,
        "max_steps": args.max_steps, "steps_per_call": args.steps_per_call, "task_config": to_dict(task.cfg),
        "versions": _versions(),
    }
    with DatasetWriter(args.out, task=args.task, generator_config=generator_config,
                       overwrite=args.overwrite) as writer:
        steps = min(args.max_steps or task.cfg.episode_steps, task.cfg.episode_steps)
        rollout = make_collector(task, render=not args.no_render, steps=steps, steps_per_call=args.steps_per_call)
        setup_s = time.perf_counter() - start
        run = stream_batches(rollout, episode_seeds(args.seed, args.num), args.batch, writer,
                             progress=not args.quiet, desc=f"{args.task} demos")
        close_start = time.perf_counter()
    validate_start = time.perf_counter()
    close_s = validate_start - close_start  # checksums, meta.json, the atomic move into place
    meta = validate_dataset(args.out, expected_task=args.task)
    validate_s = time.perf_counter() - validate_start
    return {
        "task": args.task, "episodes": args.num, "expert_asr": float(run["success"].mean()),
        "mean_score": float(run["score"].mean()), "std_score": float(run["score"].std()),
        "steps": meta["num_steps"], "demos_per_s": args.num / run["run_s"],
        "physics_steps_per_s": run["lane_steps"] * SUBSTEPS / run["run_s"],
        "compile_s": run["compile_s"], "run_s": run["run_s"], "out": os.path.abspath(args.out),
        "dataset_mb": folder_bytes(args.out) / 2**20, "device": str(jax.devices()[0].device_kind),
        "task_metrics_mean": run["metrics"],
        # where the command's time went (s); import/start-up of the interpreter is not included
        "parts_s": {"setup": setup_s, "compile": run["compile_s"], "rollout": run["run_s"],
                    "write": run["write_s"] + close_s, "validate": validate_s},
    }


def _versions() -> dict:
    import jax
    import mujoco

    from foarjax import __version__

    return {"foarjax": __version__, "jax": jax.__version__, "mujoco": mujoco.__version__}


def format_summary(summary: dict) -> str:
    """A two-column table of the run's numbers."""
    rows = [
        ("task", summary["task"]), ("episodes", summary["episodes"]), ("control steps", summary["steps"]),
        ("expert ASR", f"{summary['expert_asr']:.3f}"),
        ("mean score", f"{summary['mean_score']:.3f} ± {summary['std_score']:.3f}"),
        ("demos/s", f"{summary['demos_per_s']:.2f}"),
        ("physics steps/s", f"{summary['physics_steps_per_s']:,.0f}"),
        *((f"mean {k}", f"{v:.3f}") for k, v in sorted(summary.get("task_metrics_mean", {}).items())),
        ("compile (s)", f"{summary['compile_s']:.1f}"),
        *((("time parts (s)", ", ".join(f"{k} {v:.1f}" for k, v in summary["parts_s"].items())),)
          if "parts_s" in summary else ()),
        ("device", summary["device"]),
        ("dataset", f"{summary['out']} ({summary['dataset_mb']:.1f} MB)"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def contact_sheet(path: str, rgb, fps: int, max_frames: int = 12) -> None:
    """PNG grid of up to ``max_frames`` evenly spaced RGB frames (T, H, W, 3) uint8, titled by time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    frames = np.unique(np.linspace(0, len(rgb) - 1, min(max_frames, len(rgb))).round().astype(int))
    cols = min(4, len(frames))
    rows = -(-len(frames) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, t in zip(axes.flat, frames):
        ax.imshow(rgb[t])
        ax.set_title(f"t = {t / fps:.1f} s", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def ft_plot(path: str, episode: dict, fps: int, ft_rate: int) -> None:
    """PNG: force (3 axes + |F|), torque (3 axes + |τ|), progress and phase over time, with the
    future-contact labels shaded as training computes them (default thresholds, ±2 s window, tared)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from foarjax.data import frame_ft_indices
    from foarjax.data.pipeline import PipelineConfig, contact_labels

    ft, ft_time = episode["ft"], episode["ft_time"]
    frame_time = np.arange(len(episode["progress"])) / fps
    labels = np.asarray(contact_labels(PipelineConfig(ft_rate=float(ft_rate)), ft,
                                       frame_ft_indices(ft_time, frame_time)))
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for ax, offset, unit, name in ((axes[0], 0, "N", "F"), (axes[1], 3, "N·m", "τ")):
        for i, axis in enumerate("xyz"):
            ax.plot(ft_time, ft[:, offset + i], lw=0.8, label=f"{name}{axis}")
        ax.plot(ft_time, np.linalg.norm(ft[:, offset:offset + 3], axis=1), "k", lw=1.2, label=f"|{name}|")
        ax.set_ylabel(f"raw {name} ({unit}, sensor frame)")
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[2].plot(frame_time + 1.0 / fps, episode["progress"], label="progress (after each step)")
    axes[2].step(frame_time, episode["phase"] / 3.0, where="post", label="phase / 3")
    axes[2].set_ylabel("progress")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper left", fontsize=7)
    for ax in axes:
        for t in np.flatnonzero(labels):
            ax.axvspan(t / fps, (t + 1) / fps, color="tab:red", alpha=0.12, lw=0)
    axes[0].set_title("first episode; shaded: future-contact label (|F| > 8 N or |τ| > 5 N·m within ±2 s)")
    fig.tight_layout()
    save_figure_atomic(fig, path)


def write_point_cloud_ply(path: str, points, colours) -> str:
    """Write (N, 3) float points (m) with (N, 3) uint8 colours as a ``.ply``; returns the writer used.

    open3d writes it when it can be imported; otherwise an ASCII PLY is written by hand.
    """
    import numpy as np

    tmp = f"{path}.partial.ply"
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        cloud = o3d.geometry.PointCloud()
        cloud.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, np.float64) / 255.0)
        if not o3d.io.write_point_cloud(tmp, cloud):
            raise OSError(f"open3d could not write {tmp}")
        writer = "open3d"
    else:
        header = ("ply\nformat ascii 1.0\n"
                  f"element vertex {len(points)}\n"
                  "property float x\nproperty float y\nproperty float z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
        with open(tmp, "w") as f:
            f.write(header)
            for (x, y, z), (r, g, b) in zip(np.asarray(points), np.asarray(colours)):
                f.write(f"{x:.5f} {y:.5f} {z:.5f} {r} {g} {b}\n")
        writer = "ascii (open3d not importable)"
    os.replace(tmp, path)
    return writer


def write_previews(directory: str) -> dict:
    """Previews of the dataset's first episode into ``<directory>/preview/``; returns name -> path."""
    import numpy as np

    from foarjax.data import open_dataset
    from foarjax.sim.camera import depth_to_points

    dataset = open_dataset(directory)
    episode = dataset.episode(0)
    fps, ft_rate = dataset.meta["fps"], dataset.meta["ft_rate"]
    out_dir = os.path.join(directory, "preview")
    os.makedirs(out_dir, exist_ok=True)
    paths = {"ft": os.path.join(out_dir, "episode0_ft.png")}
    ft_plot(paths["ft"], episode, fps, ft_rate)
    if "rgb" in episode:
        paths["frames"] = os.path.join(out_dir, "episode0_frames.png")
        contact_sheet(paths["frames"], episode["rgb"], fps)
        middle = len(episode["rgb"]) // 2
        depth_m = episode["depth"][middle].astype(np.float32) / 1000.0
        points, valid = depth_to_points(depth_m, episode["intrinsics"])
        points, valid = np.asarray(points), np.asarray(valid)
        paths["cloud"] = os.path.join(out_dir, f"episode0_step{middle}_cloud_camera_frame.ply")
        writer = write_point_cloud_ply(paths["cloud"], points[valid], episode["rgb"][middle].reshape(-1, 3)[valid])
        paths["cloud_written_by"] = writer
    return paths


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    _xla_env.enable_compilation_cache()
    from foarjax.common.interrupts import Interrupted, exit_code, raise_on_signals

    try:
        with raise_on_signals():
            return _generate_and_report(args)
    except (FileExistsError, ValueError) as err:
        print(f"foarjax.demos: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        from foarjax.data.writer import META_FILE

        if os.path.exists(os.path.join(args.out, META_FILE)):  # stopped while writing the previews
            kept = f"the dataset in {args.out} is complete (its previews may be missing)"
        else:
            kept = f"no dataset written to {args.out} (the partial one was removed)"
        print(f"foarjax.demos: {err}: {kept}", file=sys.stderr)
        return exit_code(err.signum)


def _generate_and_report(args) -> int:
    start = time.perf_counter()
    summary = generate(args)
    if not args.no_preview:
        preview_start = time.perf_counter()
        summary["preview"] = write_previews(args.out)
        summary["parts_s"]["preview"] = time.perf_counter() - preview_start
    summary["parts_s"]["total"] = time.perf_counter() - start
    print(format_summary(summary))
    for name, path in summary.get("preview", {}).items():
        print(f"{'preview ' + name:<15}  {path}")
    with open(os.path.join(args.out, "demos_summary.json.partial"), "w") as f:
        json.dump(summary, f, indent=1)
    os.replace(os.path.join(args.out, "demos_summary.json.partial"), os.path.join(args.out, "demos_summary.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
