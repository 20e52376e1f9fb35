"""Batched expert rollouts: ``lax.scan`` over T_max control steps of all seeds at once (vmapped), jitted as
one call or as chunks of steps (``foarjax.common.chunked_loop``).

Per control step t the episode records the observation *before* the action (RGB-D, TCP pose, width, the
task's state observation ``task.observe_state``), the
action the expert sends at t (converted to the camera frame, as the dataset stores it), the expert phase,
the task progress after the step, and the 10 F/T samples measured *during* step t (times
t·0.1 + 0.01 … t·0.1 + 0.1 s, the sensor's noisy reading: load + bias + noise, sensor frame).
An episode's ``length`` is the step at which the expert reports "done" (phase 3) plus one, or T_max.

``contact_noise`` (m) perturbs what is *executed* during contact work (expert phase 1), never what is
recorded: the executed target's height moves by δ(t), a per-episode Ornstein–Uhlenbeck process of that
standard deviation and ``CONTACT_NOISE_TAU_S`` time constant along world z, while the dataset keeps the
expert's own action. The pressing force then wanders away from what the expert holds, and an expert that
regulates it with the F/T (``--expert ft``) shows its correction in the recorded actions: states a clean
expert never visits, labelled with what it does there (noise injection as in DART, Laskey et al. 2017).
``contact_noise_xy`` (m) does the same sideways: world x and y get independent processes of that std, so
the recorded actions show the expert bringing the pad back onto its path (the rows of wipe's zigzag).
``approach_noise_xy`` (m) perturbs world x and y the same way during approach and grasp (expert phase 0):
the recorded targets, still the expert's plan, lead a TCP pushed off its way to the handle back onto it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.checks import check_array
from foarjax.common.chunked_loop import ChunkedLoop
from foarjax.common.camera import camera_intrinsics, camera_to_world
from foarjax.common.geometry import quat_mul, world_target_to_camera
from foarjax.sim.experts import get_expert
from foarjax.sim.scene import CONTROL_DT, FT_PER_CONTROL

TCP_QUAT_IN_GRIPPER = jnp.array([0.0, 1.0, 0.0, 0.0])  # robot.TCP_IN_GRIPPER as a quaternion
CONTACT_NOISE_TAU_S = 0.5
_CONTACT_NOISE_SALT = 0xC0DE
_CONTACT_NOISE_XY_SALT = 0xC0DF
_APPROACH_NOISE_XY_SALT = 0xC0E0
# the executed-target perturbations: (make_collector's argument, its key salt, the expert phase it acts in,
# the target entries it moves (2: the height, a scalar process; slice(0, 2): world x and y))
PERTURBATIONS = (("contact_noise", _CONTACT_NOISE_SALT, 1, 2),
                 ("contact_noise_xy", _CONTACT_NOISE_XY_SALT, 1, slice(0, 2)),
                 ("approach_noise_xy", _APPROACH_NOISE_XY_SALT, 0, slice(0, 2)))


def contact_noise_step(delta, key, std: float, dt: float = CONTROL_DT, tau: float = CONTACT_NOISE_TAU_S):
    """One exact step of the Ornstein–Uhlenbeck perturbation: stationary std ``std``, time constant ``tau``."""
    a = float(np.exp(-dt / tau))
    return a * delta + float(std * np.sqrt(1.0 - a * a)) * jax.random.normal(key, jnp.shape(delta))


def _expert_config(expert, task_name: str, overrides: dict | None):
    cfg = expert.default_expert_config()
    if overrides:
        names = {f.name for f in dataclasses.fields(cfg)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown expert option(s) {unknown} for {task_name}; known: {sorted(names)}")
        cfg = dataclasses.replace(cfg, **overrides)
    return cfg


def zero_perturbations() -> tuple:
    """The ``PERTURBATIONS`` processes at rest: () for a scalar entry, (2,) for world x and y."""
    return tuple(jnp.zeros(()) if where == 2 else jnp.zeros(2) for *_, where in PERTURBATIONS)


def perturb(executed, deltas, stds: dict, phase, key, t):
    """The executed target (10,) moved by each ``PERTURBATIONS`` process whose std (``stds``, m) is set, and
    the processes' next values (``deltas``, one per entry; a process is 0 outside its phase)."""
    out = []
    for (name, salt, on_phase, where), delta in zip(PERTURBATIONS, deltas):
        if stds[name] > 0.0:
            noise_key = jax.random.fold_in(jax.random.fold_in(key, salt), t)
            delta = jnp.where(phase == on_phase, contact_noise_step(delta, noise_key, stds[name]), 0.0)
            executed = executed.at[where].add(delta)
        out.append(delta)
    return executed, tuple(out)


def make_collector(task, *, render: bool = True, expert_overrides: dict | None = None, steps: int | None = None,
                   steps_per_call: int | None = None, contact_noise: float = 0.0, contact_noise_xy: float = 0.0,
                   approach_noise_xy: float = 0.0) -> ChunkedLoop:
    """The batched expert rollout ``keys (E, 2) -> episodes`` as a ``ChunkedLoop`` (call it; keep it to reuse
    its compilation; ``.compile(keys)`` compiles ahead). steps: T_max (default the task's
    ``episode_steps``); steps_per_call: control steps per jitted call (None: the whole episode in one);
    contact_noise: std (m) of the executed height perturbation during contact work, contact_noise_xy of the
    sideways one in world x and y, approach_noise_xy of the sideways one during approach and grasp (module
    docstring)."""
    stds = {"contact_noise": contact_noise, "contact_noise_xy": contact_noise_xy,
            "approach_noise_xy": approach_noise_xy}
    for name, value in stds.items():
        if not value >= 0.0:
            raise ValueError(f"{name} must be >= 0 (m), got {value}")
    expert = get_expert(task.name)
    expert_cfg = _expert_config(expert, task.name, expert_overrides)
    num_steps = int(steps or task.cfg.episode_steps)
    cam_to_world = camera_to_world(task.cfg.camera)

    def init_one(key):
        reset_key, expert_key, render_key = jax.random.split(key, 3)
        state = task.reset(reset_key)
        es = expert.init_expert(expert_key, task, state, expert_cfg)
        return (state, es, zero_perturbations()), render_key

    def step_one(carry, t, render_key):
        state, es, deltas = carry
        action, es, phase = expert.expert_action(task, es, state, expert_cfg)
        executed, deltas = perturb(action, deltas, stds, phase, render_key, t)
        pos, rot = state.data.site_xpos[task.robot.tcp_site], state.data.xquat[task.robot.gripper_body]
        obs = {"ee_pos": pos, "ee_quat": quat_mul(rot, TCP_QUAT_IN_GRIPPER),
               "gripper_width": state.data.qpos[task.robot.qpos_adr[6]] + state.data.qpos[task.robot.qpos_adr[7]],
               "state": task.observe_state(state)}
        if render:
            rgb, depth = task.render(state, jax.random.fold_in(render_key, t))
            obs["rgb"] = rgb
            obs["depth"] = jnp.round(jnp.clip(depth, 0.0, 65.535) * 1000.0).astype(jnp.uint16)
        state = task.step(state, executed)
        out = dict(obs, action=world_target_to_camera(action, cam_to_world), phase=phase,
                   progress=state.metrics["progress"], ft=task.ft_reading(state), ft_sensor_quat=state.ft_quat)
        return (state, es, deltas), out

    def finish_one(carry, traj):
        state, es = carry[:2]
        done = traj["phase"] == 3
        length = jnp.where(jnp.any(done), jnp.argmax(done) + 1, num_steps).astype(jnp.int32)
        ft_time = ((jnp.arange(num_steps * FT_PER_CONTROL) + 1) * (CONTROL_DT / FT_PER_CONTROL)).astype(jnp.float32)
        episode = {k: v for k, v in traj.items() if k not in ("ft", "ft_sensor_quat")}
        episode.update(
            ft=traj["ft"].reshape(num_steps * FT_PER_CONTROL, 6),
            ft_sensor_quat=traj["ft_sensor_quat"].reshape(num_steps * FT_PER_CONTROL, 4),
            ft_time=ft_time, length=length, intrinsics=camera_intrinsics(task.cfg.camera),
            cam_to_world=cam_to_world)
        final = task.metrics(state)
        episode.update({f"metric_{k}": v for k, v in final.items()})
        episode["score"] = final["score"]
        episode["success"] = final["success"] > 0.5
        episode["grasp_kind"] = es.get("grasp_kind", jnp.int32(-1))
        episode["grasp_error"] = es.get("grasp_error", jnp.zeros(3, jnp.float32))
        return episode

    def init(keys):
        return jax.vmap(init_one)(keys)

    def body(carry, t, render_keys):
        return jax.vmap(step_one, in_axes=(0, None, 0))(carry, t, render_keys)

    def finish(carry, outputs, render_keys, keys):
        return jax.vmap(finish_one)(carry, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outputs))

    return ChunkedLoop(init, body, finish, num_steps=num_steps, steps_per_call=steps_per_call)


def collect_expert_episodes(task, keys, *, render: bool = True, expert_overrides: dict | None = None,
                            seeds=None, steps: int | None = None, collector=None) -> dict:
    """Run the task's expert on E environments at once.

    keys: (E, 2) uint32 PRNG keys (``jax.random.PRNGKey(seed)`` each). seeds: optional (E,) ints stored
    as ``seed`` (int64); default -1. steps: T_max (default the task's ``episode_steps``). collector: a
    ``make_collector`` result to reuse (then render/expert_overrides/steps are its own).
    Returns the docs/reference/dataset.md episode fields stacked (E, T_max, ...) and (E, 10·T_max, ...), plus
    ``length``, ``seed``, ``score``, ``success``, ``intrinsics``, ``cam_to_world`` and the final task
    metrics as ``metric_<name>``.
    """
    keys = jnp.asarray(keys)
    check_array("keys", keys, (None, 2))
    if keys.shape[0] == 0:
        raise ValueError("keys: need at least one episode")
    if collector is None:
        collector = make_collector(task, render=render, expert_overrides=expert_overrides, steps=steps)
    episodes = collector(keys)
    num = keys.shape[0]
    if seeds is None:
        seed = np.full((num,), -1, np.int64)
    else:
        seed = np.asarray(seeds, np.int64)
        if seed.shape != (num,):
            raise ValueError(f"seeds: expected shape ({num},), got {seed.shape}")
    return dict(episodes, seed=seed)


def keys_from_seeds(seeds) -> jnp.ndarray:
    """(E,) integer seeds -> (E, 2) PRNG keys."""
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))
