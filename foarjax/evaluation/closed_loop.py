"""Batched closed-loop evaluation of a trained policy with FoAR's reactive control (paper Algorithm 1).

    task = make_eval_task(trained, eval_cfg)
    run = make_closed_loop(task, trained, eval_cfg)
    out = run(episode_keys(eval_cfg.seed, eval_cfg.episodes)[:eval_cfg.batch])
    out["metrics"]["score"]          # (B,) the task's score per episode

One compiled loop per batch shape: a ``lax.scan`` over control steps (10 Hz), as one jitted call or as
chunks of steps (``EvalConfig.steps_per_call``), whose body works on all environments at once (``vmap``
of the task). At every ``inference_every``-th step a ``lax.cond`` on the scalar step counter renders
RGB-D, builds the observation, samples the policy and feeds Algorithm 1 (``foarjax.control.on_inference``);
the other steps skip all of that. A state-observation policy (``policy_cfg.obs == "state"``) renders
nothing: its observation is ``task.observe_state`` with the F/T history, and no video frames are kept.
Every step pops the ensemble
buffers (``control_tick``), holds the previous target where no chunk covers the step, runs 50 MJX
physics substeps (``task.step``) and pushes the 10 new F/T samples into the history ring.

F/T. The policy sees what it was trained on: the sensor's reading (load + per-episode bias + noise,
``task.ft_reading``), each sample rotated by its own sensor orientation into the camera frame
(``foarjax.common.geometry.ft_sensor_to_camera``), the last ``policy_cfg.ft_history`` samples oldest first, normalized by
``build_observation``. Algorithm 1's thresholds use the latest sample with the reading at reset
subtracted (``tare_thresholds``), as the authors tare their sensor at evaluation start. Non-finite F/T
samples are replaced by the last finite one (a zero wrench at reset) and flag the episode ``ft_fault``;
a non-finite action chunk is not added to the buffers and flags ``action_fault``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.chunked_loop import ChunkedLoop
from foarjax.control import Controller, ReactiveConfig, control_tick, init_controller, on_inference, should_infer
from foarjax.data.normalize import unnormalize_actions
from foarjax.data.pipeline import build_observation, build_state_observation
from foarjax.common.camera import camera_intrinsics, camera_to_world
from foarjax.common.geometry import camera_target_to_world, ft_sensor_to_camera, world_target_to_camera

REACTIVE_SWITCHES = {"on": "reactive", "off": "no_reactive", "phi1": "force_phi_one", "detect": "detect"}
DISTURBANCES = ("none", "rewrite", "move", "rewrite+move")
_POLICY_KEY_SALT = 0x51A7


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Static settings of a closed-loop evaluation.

    episodes: total episodes (run in batches of ``batch`` environments; the last batch is padded).
    max_steps: control steps per episode (None: the task's ``episode_steps``). reactive: Algorithm 1's
    constants and ablation mode. disturbance: "none" or a ``wipe_general`` disturbance. seed: episode i
    uses key i of ``split(PRNGKey(seed), episodes)``. video_episodes: environments of each batch whose
    RGB frames (at inference steps, what the policy saw) are returned. inference_dtype: the policy's
    compute dtype at evaluation (None: the trained one). tare_thresholds: subtract the reset reading
    before Algorithm 1's force/torque thresholds. record_ft: also return every camera-frame F/T sample.
    steps_per_call: control steps per jitted call (None: the whole episode in one call).
    """

    episodes: int = 4
    batch: int = 4
    max_steps: Optional[int] = None
    reactive: ReactiveConfig = ReactiveConfig()
    disturbance: Literal["none", "rewrite", "move", "rewrite+move"] = "none"
    seed: int = 0
    video_episodes: int = 1
    inference_dtype: Optional[Literal["float32", "bfloat16"]] = None
    tare_thresholds: bool = True
    record_ft: bool = False
    steps_per_call: Optional[int] = None

    def __post_init__(self):
        if self.episodes < 1 or self.batch < 1:
            raise ValueError(f"EvalConfig: episodes and batch must be >= 1, got {self.episodes}, {self.batch}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"EvalConfig.max_steps must be >= 1 or None, got {self.max_steps}")
        if self.disturbance not in DISTURBANCES:
            raise ValueError(f"EvalConfig.disturbance: unknown {self.disturbance!r}; known: {list(DISTURBANCES)}")
        if self.steps_per_call is not None and self.steps_per_call < 1:
            raise ValueError(f"EvalConfig.steps_per_call must be >= 1 or None, got {self.steps_per_call}")
        if self.video_episodes < 0:
            raise ValueError(f"EvalConfig.video_episodes must be >= 0, got {self.video_episodes}")
        if self.inference_dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"EvalConfig.inference_dtype must be None, 'float32' or 'bfloat16', "
                             f"got {self.inference_dtype!r}")


def reactive_config(switch: str, **overrides) -> ReactiveConfig:
    """The ``ReactiveConfig`` of a CLI switch ("on", "off", "phi1", "detect")."""
    if switch not in REACTIVE_SWITCHES:
        raise ValueError(f"unknown reactive switch {switch!r}; known: {list(REACTIVE_SWITCHES)}")
    return ReactiveConfig(mode=REACTIVE_SWITCHES[switch], **overrides)


def episode_keys(seed: int, episodes: int) -> jnp.ndarray:
    """(episodes, 2) uint32: key i of ``split(PRNGKey(seed), episodes)``."""
    return jax.random.split(jax.random.PRNGKey(seed), episodes)


def make_eval_task(trained, eval_cfg: EvalConfig):
    """The task the policy was trained on (its dataset's config overrides) with the chosen disturbance."""
    from foarjax import sim

    overrides = dict(trained.task_overrides)
    if eval_cfg.disturbance != "none":
        if trained.task != "wipe_general":
            raise ValueError(f"disturbance {eval_cfg.disturbance!r} is defined for wipe_general only; "
                             f"this policy was trained on {trained.task!r}")
        overrides["disturbance"] = eval_cfg.disturbance
    return sim.make(trained.task, **overrides)


def chunk_to_world(chunk_normalized: jnp.ndarray, norm_stats: dict, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """(..., T_a, 10) normalized camera-frame chunk -> world frame, m (6-D rotation re-orthonormalized)."""
    return camera_target_to_world(unnormalize_actions(chunk_normalized, norm_stats), cam_to_world)


def world_to_chunk(chunk_world: jnp.ndarray, norm_stats: dict, cam_to_world: jnp.ndarray) -> jnp.ndarray:
    """Inverse of ``chunk_to_world`` (for tests and for feeding expert targets to the controller)."""
    from foarjax.data.normalize import normalize_actions

    return normalize_actions(world_target_to_camera(chunk_world, cam_to_world), norm_stats)


def push_ft_history(history: jnp.ndarray, samples: jnp.ndarray) -> jnp.ndarray:
    """Append ``samples`` (B, S, 6) to the history (B, T_o, 6), dropping the oldest; oldest first."""
    return jnp.concatenate([history, samples], axis=1)[:, samples.shape[1]:]


def init_ft_history(samples: jnp.ndarray, length: int) -> jnp.ndarray:
    """History (B, length, 6) ending with ``samples`` (B, S, 6), left-padded by repeating the first sample
    (the training pipeline pads an episode's start the same way)."""
    padded = jnp.concatenate([jnp.repeat(samples[:, :1], length, axis=1), samples], axis=1)
    return padded[:, -length:]


def fill_nonfinite(samples: jnp.ndarray, previous: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Replace non-finite samples (B, S, 6) by the last finite one before them (``previous`` (B, 6) for
    the first). Returns (filled samples, (B,) bool: some sample was non-finite)."""
    finite = jnp.all(jnp.isfinite(samples), axis=-1)  # (B, S)
    stacked = jnp.concatenate([previous[:, None], samples], axis=1)
    index = jnp.where(jnp.concatenate([jnp.ones_like(finite[:, :1]), finite], axis=1),
                      jnp.arange(stacked.shape[1])[None], 0)
    source = jax.lax.cummax(index, axis=1)[:, 1:]
    return jnp.take_along_axis(stacked, source[..., None], axis=1), ~jnp.all(finite, axis=1)


class LoopCarry(NamedTuple):
    """The scan carry. states: batched task ``State``; ctrl: Algorithm 1's state; ft_history (B, T_o, 6)
    camera frame, N and N·m (unnormalized); ft_last (B, 6) newest finite reading, sensor frame; ft_tare
    (B, 6) subtracted before the thresholds; phi_pred (B,) newest raw prediction; ft_fault, action_fault
    (B,) bool, sticky; frames (F, V, H, W, 3) uint8 RGB at inference steps; inferences () int32."""

    states: object
    ctrl: Controller
    ft_history: jnp.ndarray
    ft_last: jnp.ndarray
    ft_tare: jnp.ndarray
    phi_pred: jnp.ndarray
    ft_fault: jnp.ndarray
    action_fault: jnp.ndarray
    frames: jnp.ndarray
    inferences: jnp.ndarray


def _check_compatible(task, trained, reactive: ReactiveConfig) -> None:
    cfg = trained.policy_cfg
    if trained.task != task.name:
        raise ValueError(f"the policy was trained on task {trained.task!r}, but the evaluation task is {task.name!r}")
    if trained.policy.name != cfg.name:
        raise ValueError(f"policy {trained.policy.name!r} was given a config for {cfg.name!r}")
    if trained.pipeline_cfg.image_size != cfg.image_size or trained.pipeline_cfg.ft_history != cfg.ft_history:
        raise ValueError(f"pipeline sizes (image {trained.pipeline_cfg.image_size}, F/T history "
                         f"{trained.pipeline_cfg.ft_history}) do not match the policy's ({cfg.image_size}, "
                         f"{cfg.ft_history})")
    if cfg.action_dim != 10:
        raise ValueError(f"closed-loop evaluation needs 10-D actions (xyz + 6-D rotation + width), "
                         f"got {cfg.action_dim}")
    if reactive.ensemble.horizon != cfg.action_horizon or reactive.ensemble.action_dim != cfg.action_dim:
        raise ValueError(f"reactive.ensemble (horizon {reactive.ensemble.horizon}, dim "
                         f"{reactive.ensemble.action_dim}) must match the policy's chunks ({cfg.action_horizon}, {cfg.action_dim})")


def make_closed_loop(task, trained, eval_cfg: EvalConfig) -> Callable[[jnp.ndarray], dict]:
    """``run(keys (B, 2)) -> dict`` of numpy-convertible arrays (one compile per B):

    metrics: task metrics of the final state (B,) each, plus ft_fault and action_fault (0/1).
    diagnostics: ``task.episode_diagnostics`` of the final state (B,) each (wipe: grasp_height).
    trajectory (B, T) unless noted: phi (the φ Algorithm 1 used, after the mode's override), phi_pred
    (raw prediction), force_norm, torque_norm (latest tared sample, N and N·m), action (B, T, 10) executed
    world target, valid (a chunk covered the step), shifted, use_contact, progress; inferred (T,) bool.
    frames: (B_v, F, H, W, 3) uint8 for the first ``video_episodes`` envs; inference_count () int32;
    ft_history: (B, T_o, 6) final history (camera frame, N, N·m); ft_samples (B, T, 10, 6) with record_ft.
    ``run.compile(keys)`` compiles ahead for that batch shape and returns ``compiled(params, model_state,
    keys)``; ``run.weights`` are the (params, model_state) it takes first. With ``eval_cfg.steps_per_call``
    the scan runs as several jitted calls of that many steps (``foarjax.common.chunked_loop``).
    """
    policy_cfg = trained.policy_cfg
    if eval_cfg.inference_dtype is not None:
        policy_cfg = dataclasses.replace(policy_cfg, compute_dtype=eval_cfg.inference_dtype)
    reactive = eval_cfg.reactive
    _check_compatible(task, trained, reactive)
    sample = trained.policy.sample_fn(policy_cfg)
    pipeline_cfg, norm_stats = trained.pipeline_cfg, trained.norm_stats
    num_steps = int(eval_cfg.max_steps or task.cfg.episode_steps)
    every = reactive.inference_every
    num_frames = -(-num_steps // every)
    cam_cfg = task.camera_config()
    cam_to_world, intrinsics = camera_to_world(cam_cfg), camera_intrinsics(cam_cfg)
    history_len = policy_cfg.ft_history

    def tcp_pos(states):
        return jax.vmap(lambda s: s.data.site_xpos[task.robot.tcp_site])(states)

    def read_camera_ft(states, previous):
        reading, bad = fill_nonfinite(jax.vmap(task.ft_reading)(states), previous)
        return reading, ft_sensor_to_camera(reading, states.ft_quat, cam_to_world), bad

    def observe(carry: LoopCarry, t, render_keys, key_obs):
        """The policy's observation and the RGB frame (None for state observations: nothing is rendered)."""
        if policy_cfg.obs == "state":
            return build_state_observation(jax.vmap(task.observe_state)(carry.states), carry.ft_history,
                                           norm_stats), None
        batch = carry.phi_pred.shape[0]
        rgb, depth = jax.vmap(task.render)(carry.states, jax.vmap(lambda k: jax.random.fold_in(k, t))(render_keys))
        return build_observation(rgb, depth, jnp.broadcast_to(intrinsics, (batch, 3, 3)),
                                 jnp.broadcast_to(cam_to_world, (batch, 4, 4)), carry.ft_history, pipeline_cfg,
                                 norm_stats, key_obs), rgb

    def infer(carry: LoopCarry, t, weights, render_keys, policy_key):
        key_obs, key_sample = jax.random.split(jax.random.fold_in(policy_key, t))
        obs, rgb = observe(carry, t, render_keys, key_obs)
        phi, chunk = sample(weights[0], weights[1], obs, key_sample)
        chunk = chunk_to_world(chunk.astype(jnp.float32), norm_stats, cam_to_world)
        phi = phi.astype(jnp.float32)
        usable = jnp.all(jnp.isfinite(chunk), axis=(1, 2)) & jnp.isfinite(phi)
        latest = carry.ft_last - carry.ft_tare
        ctrl = on_inference(carry.ctrl, jnp.where(usable, phi, 0.0), jnp.where(usable[:, None, None], chunk, 0.0),
                            latest[:, :3], latest[:, 3:], tcp_pos(carry.states), mask=usable)
        frames = carry.frames
        if frames.shape[1] > 0 and rgb is not None:
            frames = frames.at[t // every].set(rgb[:frames.shape[1]])
        return carry._replace(ctrl=ctrl, phi_pred=jnp.where(usable, phi, carry.phi_pred),
                              action_fault=carry.action_fault | ~usable, frames=frames,
                              inferences=carry.inferences + 1), jnp.ones((), bool)

    def skip(carry, t, weights, render_keys, policy_key):
        return carry, jnp.zeros((), bool)

    def control_step(carry: LoopCarry, t, weights, render_keys, policy_key):
        carry, inferred = jax.lax.cond(should_infer(reactive, t), infer, skip, carry, t, weights, render_keys,
                                       policy_key)
        action, valid, ctrl = control_tick(carry.ctrl)
        action = jnp.where(valid[:, None], action, carry.states.prev_target)
        states = jax.vmap(task.step)(carry.states, action)
        reading, ft_camera, bad = read_camera_ft(states, carry.ft_last)
        latest = reading[:, -1] - carry.ft_tare
        carry = carry._replace(states=states, ctrl=ctrl, ft_history=push_ft_history(carry.ft_history, ft_camera),
                               ft_last=reading[:, -1], ft_fault=carry.ft_fault | bad)
        record = {"phi": ctrl.phi, "phi_pred": carry.phi_pred, "force_norm": jnp.linalg.norm(latest[:, :3], axis=-1),
                  "torque_norm": jnp.linalg.norm(latest[:, 3:], axis=-1), "action": action, "valid": valid,
                  "shifted": ctrl.shifted, "use_contact": ctrl.use_contact,
                  "progress": states.metrics["progress"], "inferred": inferred}
        if eval_cfg.record_ft:
            record["ft_samples"] = ft_camera
        return carry, record

    def init(params, model_state, keys):
        batch = keys.shape[0]
        split = jax.vmap(jax.random.split)(keys)
        reset_keys, render_keys = split[:, 0], split[:, 1]
        policy_key = jax.random.fold_in(keys[0], _POLICY_KEY_SALT)
        states = jax.vmap(task.reset)(reset_keys)
        zero = jnp.zeros((batch, 6), jnp.float32)
        reading, ft_camera, bad = read_camera_ft(states, zero)
        tare = jnp.mean(reading, axis=1) if eval_cfg.tare_thresholds else zero
        videos = min(eval_cfg.video_episodes, batch) if policy_cfg.obs != "state" else 0
        carry = LoopCarry(
            states=states, ctrl=init_controller(reactive, batch), ft_history=init_ft_history(ft_camera, history_len),
            ft_last=reading[:, -1], ft_tare=tare, phi_pred=jnp.zeros((batch,), jnp.float32), ft_fault=bad,
            action_fault=jnp.zeros((batch,), bool),
            frames=jnp.zeros((num_frames, videos, cam_cfg.height, cam_cfg.width, 3), jnp.uint8),
            inferences=jnp.zeros((), jnp.int32))
        return carry, ((params, model_state), render_keys, policy_key)

    def body(carry, t, extras):
        return control_step(carry, t, *extras)

    def finish(carry, traj, extras, params, model_state, keys):
        metrics = dict(jax.vmap(task.metrics)(carry.states), ft_fault=carry.ft_fault.astype(jnp.float32),
                       action_fault=carry.action_fault.astype(jnp.float32))
        diagnostics = jax.vmap(task.episode_diagnostics)(carry.states)
        traj = dict(traj)
        inferred = traj.pop("inferred")
        trajectory = {k: jnp.swapaxes(v, 0, 1) for k, v in traj.items() if k != "ft_samples"}
        trajectory["inferred"] = inferred
        out = {"metrics": metrics, "diagnostics": diagnostics, "trajectory": trajectory,
               "frames": jnp.swapaxes(carry.frames, 0, 1),
               "inference_count": carry.inferences, "ft_history": carry.ft_history}
        if eval_cfg.record_ft:
            out["ft_samples"] = jnp.swapaxes(traj["ft_samples"], 0, 1)
        return out

    loop = ChunkedLoop(init, body, finish, num_steps=num_steps, steps_per_call=eval_cfg.steps_per_call)

    def check_keys(keys):
        keys = jnp.asarray(keys)
        if keys.ndim != 2 or keys.shape[1] != 2 or keys.shape[0] < 1:
            raise ValueError(f"keys: expected shape (B, 2) with B >= 1 (jax.random.split(key, B)), got {keys.shape}")
        return keys

    def run(keys: jnp.ndarray) -> dict:
        return loop(trained.params, trained.model_state, check_keys(keys))

    run.compile = lambda keys: loop.compile(trained.params, trained.model_state, check_keys(keys))
    run.weights = (trained.params, trained.model_state)
    run.num_steps = num_steps
    run.policy_cfg = policy_cfg
    run.reactive = reactive
    return run


def evaluate(task, trained, eval_cfg: EvalConfig, *, progress: Optional[Callable[[int, int], None]] = None) -> dict:
    """All ``eval_cfg.episodes`` episodes in batches of ``eval_cfg.batch`` (one compiled function; the
    last batch is padded with extra keys whose episodes are dropped). Returns host numpy arrays:
    ``metrics`` (E,) each, ``diagnostics`` (E,) each (``task.episode_diagnostics``, NaN where undefined),
    ``trajectory`` (E, T, ...), ``frames`` of the first batch's video envs,
    ``timing`` (compile_s, run_s, episodes_per_s, control_steps_per_s) and ``num_steps``."""
    import time

    run = make_closed_loop(task, trained, eval_cfg)
    batch = min(eval_cfg.batch, eval_cfg.episodes)
    num_batches = -(-eval_cfg.episodes // batch)
    keys = episode_keys(eval_cfg.seed, num_batches * batch)
    start = time.perf_counter()
    compiled = run.compile(keys[:batch])
    compile_s = time.perf_counter() - start
    results = []
    start = time.perf_counter()
    for b in range(num_batches):
        out = jax.device_get(compiled(*run.weights, keys[b * batch:(b + 1) * batch]))
        results.append(out)
        if progress is not None:
            progress(b + 1, num_batches)
    run_s = time.perf_counter() - start
    cat = lambda name: {k: np.concatenate([r[name][k] for r in results])[:eval_cfg.episodes]
                        for k in results[0][name] if k != "inferred"}
    trajectory = cat("trajectory")
    trajectory["inferred"] = np.asarray(results[0]["trajectory"]["inferred"])
    episodes_run = num_batches * batch
    return {"metrics": cat("metrics"), "diagnostics": cat("diagnostics"), "trajectory": trajectory,
            "frames": np.asarray(results[0]["frames"]),
            "num_steps": run.num_steps, "inference_count": int(results[0]["inference_count"]),
            "timing": {"compile_s": compile_s, "run_s": run_s, "batch": batch, "batches": num_batches,
                       "episodes_per_s": episodes_run / run_s,
                       "control_steps_per_s": episodes_run * run.num_steps / run_s}}
