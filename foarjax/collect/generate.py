"""Expert demonstrations as a library call: ``generate_demos(DemoRequest(task="wipe", num=8, out=...))``.

Episodes are generated in vmapped batches (one jitted rollout per batch, compiled once; a short last batch
is padded with extra keys and trimmed), streamed into the dataset writer, then the dataset is validated.
``python -m foarjax.demos`` and the trainer (a missing dataset) both call ``generate_demos``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Optional

from foarjax.common.atomic_io import folder_bytes
from foarjax.common.disturbances import disturbance_name

TASKS = ("wipe", "wipe_general", "peel", "chop")  # the built-in ones (``sim.TASK_NAMES``, without importing MuJoCo)
# what the scripted expert knows of the grasp offset (every built-in expert's ``grasp_knowledge``)
EXPERTS = ("true", "nominal", "ft")
# how the wipe F/T expert puts the eraser down (the wipe expert's ``ExpertConfig.put_down``)
PUT_DOWNS = ("memory", "feel")


@dataclasses.dataclass(frozen=True)
class DemoRequest:
    """What to generate. ``out`` defaults to ``data/<task>``, ``batch`` to ``min(num, 8)`` episodes per vmapped
    rollout; ``render=False`` skips RGB-D (enough for state observations); ``camera`` is (width, height);
    ``max_steps`` caps the episode in 10 Hz control steps; ``steps_per_call`` splits the jitted loop;
    ``expert`` is the expert's ``grasp_knowledge``: "true" (it knows the grasp offset), "nominal" (it assumes
    the nominal grasp) or "ft" (it finds contact with the wrist F/T and regulates the force: every decision
    from what a force-aware policy can observe too, except on wipe the put-down height unless
    ``put_down="feel"``; docs/decisions/data.md). ``contact_noise`` (m): std of a
    perturbation of the executed target's height during contact work, the recorded actions staying the
    expert's (``foarjax.sim.rollout``; 0 = none); ``contact_noise_xy`` (m) the same sideways, in world x and y;
    ``approach_noise_xy`` (m) sideways during approach and grasp (expert phase 0).
    ``put_down`` ("memory" | "feel", wipe tasks with
    ``expert="ft"`` only): the F/T expert puts the eraser down at the height corrected by the grasp error it
    measured on the board, or lowers it until the F/T feels the table (``ExpertConfig.put_down``).
    ``task_config``: ``"field=value"`` changes to the task's config (``foarjax.common.config.apply_overrides``,
    dotted for nested fields, e.g. ``"progress_blocks=(4, 5)"``); the dataset records the config, so training
    and evaluation rebuild the same task. ``expert_config``: ``"field=value"`` changes to the task expert's
    ``ExpertConfig`` (e.g. ``"wipe_end=path"``), applied after ``expert`` and ``put_down``; the dataset records
    them."""
    task: str = "wipe"
    num: int = 8
    out: Optional[str] = None
    seed: int = 0
    batch: Optional[int] = None
    render: bool = True
    disturbance: str = "none"
    max_steps: Optional[int] = None
    camera: Optional[tuple[int, int]] = None
    overwrite: bool = False
    steps_per_call: Optional[int] = None
    expert: str = "true"
    contact_noise: float = 0.0
    contact_noise_xy: float = 0.0
    approach_noise_xy: float = 0.0
    put_down: str = "memory"
    task_config: tuple[str, ...] = ()
    expert_config: tuple[str, ...] = ()
    progress: bool = True

    def checked(self) -> "DemoRequest":
        """The request with its defaults filled in; ValueError naming the first bad field otherwise."""
        if self.task not in TASKS:  # a task added with sim.register_task, or a typo
            from foarjax import sim

            sim.check_task_name(self.task)
        for name in ("num", "batch", "steps_per_call", "max_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        disturbance_name(self.disturbance)  # ValueError naming the choices
        if self.expert not in EXPERTS:
            raise ValueError(f"--expert must be one of {', '.join(EXPERTS)}, got {self.expert!r}")
        for flag, value in (("--contact-noise-mm", self.contact_noise), ("--contact-noise-xy-mm", self.contact_noise_xy),
                            ("--approach-noise-xy-mm", self.approach_noise_xy)):
            if not 0.0 <= value <= 0.02:
                raise ValueError(f"{flag} must be between 0 and 20 mm, got {value * 1e3:g}")
        if self.put_down not in PUT_DOWNS:
            raise ValueError(f"--put-down must be one of {', '.join(PUT_DOWNS)}, got {self.put_down!r}")
        if self.put_down == "feel" and (self.expert != "ft" or self.task not in ("wipe", "wipe_general")):
            raise ValueError(f"--put-down feel needs --expert ft on wipe or wipe_general, got --expert "
                             f"{self.expert} on {self.task}")
        if self.disturbance != "none" and self.task != "wipe_general":
            raise ValueError(f"--disturbance {self.disturbance} applies to wipe_general only, not {self.task}")
        for flag, items, example in (("--task-config", self.task_config, "progress_blocks=(4, 5)"),
                                     ("--expert-config", self.expert_config, "wipe_end=path")):
            for item in items:
                if "=" not in item:
                    raise ValueError(f"{flag} expects FIELD=VALUE, e.g. '{example}'; got {item!r}")
        if self.camera is not None and (len(self.camera) != 2 or min(self.camera) < 1):
            raise ValueError(f"camera must be (width, height) with positive integers, got {self.camera}")
        return dataclasses.replace(self, out=self.out or os.path.join("data", self.task),
                                   batch=min(self.batch or 8, self.num))


def build_task(request: "DemoRequest"):
    """The task object with the request's changes to its config (``task_config``, camera, disturbance) applied;
    ValueError naming a bad field or value."""
    from foarjax import sim
    from foarjax.common.config import apply_overrides

    task = sim.make(request.task)
    changes = {}
    if request.task_config:
        try:
            cfg = apply_overrides(task.cfg, list(request.task_config))
        except (ValueError, TypeError) as err:
            raise ValueError(f"--task-config: {err}") from None
        changes = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
                   if getattr(cfg, f.name) != getattr(task.cfg, f.name)}
    if request.camera is not None:
        width, height = request.camera
        changes["camera"] = dataclasses.replace(changes.get("camera", task.cfg.camera), width=width, height=height)
    if request.disturbance != "none":
        changes["disturbance"] = disturbance_name(request.disturbance)
    if not changes:
        return task
    try:
        return sim.make(request.task, **changes)
    except (ValueError, TypeError) as err:  # a value the task itself rejects
        raise ValueError(f"the task's config: {err}") from None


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


def generate_demos(request: DemoRequest) -> dict:
    """Run the expert batches for ``request``, write and validate the dataset at ``request.out``; returns the
    summary numbers (ValueError for a bad request, FileExistsError for an existing dataset without
    ``overwrite``)."""
    request = request.checked()
    import jax

    from foarjax.common.config import to_dict
    from foarjax.data import DatasetWriter, validate_dataset
    from foarjax.sim.rollout import make_collector
    from foarjax.sim.scene import SUBSTEPS

    start = time.perf_counter()
    task = build_task(request)
    overrides = expert_overrides(request)
    generator_config = {
        "command": "python -m foarjax.demos", "task": request.task, "num": request.num, "seed": request.seed,
        "batch": request.batch, "render": request.render, "disturbance": request.disturbance,
        "max_steps": request.max_steps, "steps_per_call": request.steps_per_call, "expert": request.expert,
        "task_config": to_dict(task.cfg), "versions": versions(),
    }
    if request.contact_noise > 0:  # datasets without it stay what they were
        generator_config["contact_noise"] = request.contact_noise
    if request.contact_noise_xy > 0:
        generator_config["contact_noise_xy"] = request.contact_noise_xy
    if request.approach_noise_xy > 0:
        generator_config["approach_noise_xy"] = request.approach_noise_xy
    if request.put_down != "memory":
        generator_config["put_down"] = request.put_down
    if request.expert_config:
        generator_config["expert_config"] = list(request.expert_config)
    with DatasetWriter(request.out, task=request.task, generator_config=generator_config,
                       overwrite=request.overwrite) as writer:
        steps = min(request.max_steps or task.cfg.episode_steps, task.cfg.episode_steps)
        rollout = make_collector(task, render=request.render, expert_overrides=overrides, steps=steps,
                                 steps_per_call=request.steps_per_call, contact_noise=request.contact_noise,
                                 contact_noise_xy=request.contact_noise_xy,
                                 approach_noise_xy=request.approach_noise_xy)
        setup_s = time.perf_counter() - start
        run = stream_batches(rollout, episode_seeds(request.seed, request.num), request.batch, writer,
                             progress=request.progress, desc=f"{request.task} demos")
        close_start = time.perf_counter()
    validate_start = time.perf_counter()
    close_s = validate_start - close_start  # checksums, meta.json, the atomic move into place
    meta = validate_dataset(request.out, expected_task=request.task)
    validate_s = time.perf_counter() - validate_start
    return {
        "task": request.task, "episodes": request.num, "expert": request.expert,
        "expert_asr": float(run["success"].mean()),
        "mean_score": float(run["score"].mean()), "std_score": float(run["score"].std()),
        "steps": meta["num_steps"], "demos_per_s": request.num / run["run_s"],
        "physics_steps_per_s": run["lane_steps"] * SUBSTEPS / run["run_s"],
        "compile_s": run["compile_s"], "run_s": run["run_s"], "out": os.path.abspath(request.out),
        "dataset_mb": folder_bytes(request.out) / 2**20, "device": str(jax.devices()[0].device_kind),
        "task_metrics_mean": run["metrics"],
        # where the command's time went (s); import/start-up of the interpreter is not included
        "parts_s": {"setup": setup_s, "compile": run["compile_s"], "rollout": run["run_s"],
                    "write": run["write_s"] + close_s, "validate": validate_s},
    }


def expert_overrides(request: "DemoRequest") -> dict | None:
    """The changes to the task expert's default config that ``request`` asks for (``None``: the default
    expert, whose datasets stay what they were before ``expert``); ValueError naming a bad field or value."""
    from foarjax.common.config import apply_overrides
    from foarjax.sim.experts import get_expert

    overrides = {} if request.expert == "true" else {"grasp_knowledge": request.expert}
    if request.put_down != "memory":
        overrides["put_down"] = request.put_down
    if request.expert_config:
        default = get_expert(request.task).default_expert_config()
        try:
            cfg = apply_overrides(dataclasses.replace(default, **overrides), list(request.expert_config))
        except (ValueError, TypeError) as err:
            raise ValueError(f"--expert-config: {err}") from None
        overrides = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
                     if getattr(cfg, f.name) != getattr(default, f.name)}
    return overrides or None


def versions() -> dict:
    """The versions a dataset's generator config records."""
    import jax
    import mujoco

    from foarjax import __version__

    return {"foarjax": __version__, "jax": jax.__version__, "mujoco": mujoco.__version__}


def format_summary(summary: dict) -> str:
    """A two-column table of the run's numbers."""
    rows = [
        ("task", summary["task"]), ("expert", summary["expert"]), ("episodes", summary["episodes"]),
        ("control steps", summary["steps"]),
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
