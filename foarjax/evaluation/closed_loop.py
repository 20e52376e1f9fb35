"""Batched closed-loop evaluation of a trained policy with FoAR's reactive control (paper Algorithm 1).

    task = make_eval_task(trained, eval_cfg)
    run = make_closed_loop(task, trained, eval_cfg)
    out = run(episode_keys(eval_cfg.seed, eval_cfg.episodes)[:eval_cfg.batch])
    out["metrics"]["score"]          # (B,) the task's score per episode

One compiled loop per batch shape: a ``lax.scan`` over control steps (10 Hz), as one jitted call or as
chunks of steps (``EvalConfig.steps_per_call``), whose body works on all environments at once (``vmap``
of the task). It is made of the calls of ``foarjax.evaluation.interface``: at every ``inference_every``-th
step a ``lax.cond`` on the scalar step counter builds the observation (``observe``: renders RGB-D, or
``task.observe_state`` for a state-observation policy, which renders nothing and keeps no video frames),
samples the policy and feeds Algorithm 1 (``act``); the other steps skip all of that. Every step pops the
ensemble buffers (``next_target``: the previous target is held where no chunk covers the step), runs 50
MJX physics substeps (``task.step``) and pushes the 10 new F/T samples into the history (``update_ft``).

F/T. The policy sees what it was trained on: the sensor's reading (load + per-episode bias + noise,
``task.ft_reading``), each sample rotated by its own sensor orientation into the camera frame
(``foarjax.common.geometry.ft_sensor_to_camera``), the last ``policy_cfg.ft_history`` samples oldest
first, normalized by ``build_observation``. Algorithm 1's thresholds use the latest sample with the
reading at reset subtracted (``tare_thresholds``), as the authors tare their sensor at evaluation start.

Non-finite numbers never reach the executed actions. A NaN/Inf F/T sample is replaced by the last finite
one (a zero wrench at reset), counted in ``nonfinite_ft`` and flags ``ft_fault``. An observation with a
NaN/Inf entry (a state vector of a diverged simulation, say; a depth pixel without a finite return is
masked like one with no return) is zeroed before the policy sees it, counted in ``nonfinite_obs``, and
its chunk is not executed: that environment runs out its earlier chunks, then holds its last target (it
is not stopped, so its metrics stay comparable). A non-finite chunk or φ from a finite observation is
not added to the buffers either and flags ``action_fault``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.chunked_loop import ChunkedLoop
from foarjax.common.disturbances import DISTURBANCES
from foarjax.control import Controller, EnsembleConfig, ReactiveConfig, init_controller, should_infer
from foarjax.evaluation.interface import (FTHistory, act, chunk_to_world, fill_nonfinite,  # noqa: F401
                                          init_ft_history, next_target, observe, push_ft_history, start_ft,
                                          update_ft, world_to_chunk)

REACTIVE_SWITCHES = {"on": "reactive", "off": "no_reactive", "phi1": "force_phi_one", "detect": "detect"}
_POLICY_KEY_SALT = 0x51A7
_EPISODE_NOISE_SALT = 0xE915
NOISE_MODES = ("fresh", "episode")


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
    steps_per_call: control steps per jitted call (None: the whole episode in one call). noise: the
    diffusion head's x_T at each inference, "fresh" (a new draw every time, the authors') or "episode" (one
    draw per episode, reused at every inference: DDIM is deterministic given x_T, so consecutive chunks keep
    to one mode of a multimodal demonstration set instead of switching between modes; on wipe it scored
    lower, docs/results.md).
    """

    episodes: int = 4
    batch: int = 4
    max_steps: Optional[int] = None
    reactive: ReactiveConfig = ReactiveConfig()
    disturbance: Literal[DISTURBANCES] = "none"
    seed: int = 0
    video_episodes: int = 1
    inference_dtype: Optional[Literal["float32", "bfloat16"]] = None
    tare_thresholds: bool = True
    record_ft: bool = False
    steps_per_call: Optional[int] = None
    noise: Literal[NOISE_MODES] = "fresh"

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
        if self.noise not in NOISE_MODES:
            raise ValueError(f"EvalConfig.noise: unknown {self.noise!r}; known: {list(NOISE_MODES)}")
        if self.inference_dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"EvalConfig.inference_dtype must be None, 'float32' or 'bfloat16', "
                             f"got {self.inference_dtype!r}")


def reactive_config(switch: str, *, inference_every: Optional[int] = None, ensemble: Optional[str] = None,
                    ensemble_k: Optional[float] = None, contact_k: Optional[float] = None,
                    epsilon: Optional[float] = None, **overrides) -> ReactiveConfig:
    """The ``ReactiveConfig`` of a CLI switch ("on", "off", "phi1", "detect"); ``inference_every``, the
    ensemble's ``mode`` ("act", "new", "old", "avg"), its "act" decay ``ensemble_k``, the contact buffer's own
    decay ``contact_k`` and the shift ``epsilon`` (m) replace the authors' defaults where given."""
    if switch not in REACTIVE_SWITCHES:
        raise ValueError(f"unknown reactive switch {switch!r}; known: {list(REACTIVE_SWITCHES)}")
    for name, value in (("inference_every", inference_every), ("contact_k", contact_k), ("epsilon", epsilon)):
        if value is not None:
            overrides[name] = value
    for field, value in (("mode", ensemble), ("k", ensemble_k)):
        if value is not None:
            overrides["ensemble"] = dataclasses.replace(overrides.get("ensemble", EnsembleConfig()), **{field: value})
    return ReactiveConfig(mode=REACTIVE_SWITCHES[switch], **overrides)


def inference_keys(policy_key: jax.Array, t, noise: str) -> tuple[jax.Array, jax.Array]:
    """(key_obs, key_sample) of the inference at control step ``t``: the observation's key (point-cloud
    subsampling) is new at every step; the sampler's is too with ``noise="fresh"``, and the same at every
    step of the episode with ``noise="episode"``."""
    key_obs, key_sample = jax.random.split(jax.random.fold_in(policy_key, t))
    if noise == "episode":
        key_sample = jax.random.fold_in(policy_key, _EPISODE_NOISE_SALT)
    return key_obs, key_sample


def episode_keys(seed: int, episodes: int) -> jnp.ndarray:
    """(episodes, 2) uint32: key i of ``split(PRNGKey(seed), episodes)``."""
    return jax.random.split(jax.random.PRNGKey(seed), episodes)


def evaluated_keys(eval_cfg: EvalConfig) -> jnp.ndarray:
    """(num_batches * batch, 2): the episode keys ``evaluate`` runs, in order; the first ``episodes`` are
    the evaluated ones, the rest pad the last batch."""
    batch = min(eval_cfg.batch, eval_cfg.episodes)
    return episode_keys(eval_cfg.seed, -(-eval_cfg.episodes // batch) * batch)


def reset_and_render_keys(keys: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(B, 2) episode keys -> (reset keys, render keys), each (B, 2): what an episode's key is split into."""
    split = jax.vmap(jax.random.split)(keys)
    return split[:, 0], split[:, 1]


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


class LoopCarry(NamedTuple):
    """The scan carry. states: batched task ``State``; ctrl: Algorithm 1's state; ft: the F/T history
    (``interface.FTHistory``: camera-frame samples, newest finite reading, tare); phi_pred (B,) newest raw
    prediction; ft_fault, action_fault (B,) bool, sticky; nonfinite_ft (B,) int32 control steps whose F/T
    reading had a non-finite sample; nonfinite_obs (B,) int32 inference steps whose observation was not
    finite; frames (F, V, H, W, 3) uint8 RGB at inference steps; inferences () int32."""

    states: object
    ctrl: Controller
    ft: FTHistory
    phi_pred: jnp.ndarray
    ft_fault: jnp.ndarray
    action_fault: jnp.ndarray
    nonfinite_ft: jnp.ndarray
    nonfinite_obs: jnp.ndarray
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


def _check_keys(keys):
    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[1] != 2 or keys.shape[0] < 1:
        raise ValueError(f"keys: expected shape (B, 2) with B >= 1 (jax.random.split(key, B)), got {keys.shape}")
    return keys


@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """What ``make_closed_loop`` returns. ``loop(keys)`` runs the episodes of ``keys`` (B, 2) with the
    trained weights (one compile per B); ``loop.compile(keys)`` compiles ahead for that batch shape and
    returns ``compiled(params, model_state, keys)``, whose first two arguments are ``loop.weights``."""

    loop: ChunkedLoop
    weights: tuple  # (params, model_state)
    num_steps: int  # control steps per episode
    policy_cfg: object  # the policy's config as sampled (inference_dtype applied)
    reactive: ReactiveConfig

    def __call__(self, keys: jnp.ndarray) -> dict:
        return self.loop(*self.weights, _check_keys(keys))

    def compile(self, keys: jnp.ndarray):
        return self.loop.compile(*self.weights, _check_keys(keys))


def make_closed_loop(task, trained, eval_cfg: EvalConfig) -> ClosedLoop:
    """``run(keys (B, 2)) -> dict`` of numpy-convertible arrays (one compile per B):

    metrics: task metrics of the final state (B,) each, plus ft_fault and action_fault (0/1), nonfinite_ft
    (control steps whose F/T reading had a NaN/Inf sample) and nonfinite_obs (inference steps whose
    observation held NaN/Inf; that step's chunk was not executed), counts as float32.
    diagnostics: ``task.episode_diagnostics`` of the final state (B,) each (wipe: grasp_height).
    trajectory (B, T) unless noted: phi (the φ Algorithm 1 used, after the mode's override), phi_pred
    (raw prediction), force_norm, torque_norm (latest tared sample, N and N·m), action (B, T, 10) executed
    world target, valid (a chunk covered the step), shifted, use_contact, progress, tcp_pos (B, T, 3) the
    measured TCP position (world, m), protective_stop (1 from the step the arm's protective stop latched; 0
    for tasks without one); inferred (T,) bool.
    frames: (B_v, F, H, W, 3) uint8 for the first ``video_episodes`` envs; inference_count () int32;
    ft_history: (B, T_o, 6) final history (camera frame, N, N·m); ft_samples (B, T, 10, 6) with record_ft.
    See ``ClosedLoop`` for compiling ahead. With ``eval_cfg.steps_per_call``
    the scan runs as several jitted calls of that many steps (``foarjax.common.chunked_loop``).
    """
    policy_cfg = trained.policy_cfg
    if eval_cfg.inference_dtype is not None:
        policy_cfg = dataclasses.replace(policy_cfg, compute_dtype=eval_cfg.inference_dtype)
    reactive = eval_cfg.reactive
    _check_compatible(task, trained, reactive)
    sample = trained.policy.sample_fn(policy_cfg)
    num_steps = int(eval_cfg.max_steps or task.cfg.episode_steps)
    every = reactive.inference_every
    num_frames = -(-num_steps // every)
    cam_cfg = task.camera_config()
    history_len = policy_cfg.ft_history

    def infer(carry: LoopCarry, t, weights, render_keys, policy_key):
        key_obs, key_sample = inference_keys(policy_key, t, eval_cfg.noise)
        seen = observe(task, trained, carry.states, carry.ft,
                       jax.vmap(lambda k: jax.random.fold_in(k, t))(render_keys), key_obs)
        phi, chunk = sample(weights[0], weights[1], seen.obs, key_sample)
        ctrl, used = act(task, trained, carry.ctrl, carry.states, carry.ft, phi, chunk, mask=seen.finite)
        frames = carry.frames
        if frames.shape[1] > 0 and seen.rgb is not None:
            frames = frames.at[t // every].set(seen.rgb[:frames.shape[1]])
        return carry._replace(ctrl=ctrl, phi_pred=jnp.where(used, phi.astype(jnp.float32), carry.phi_pred),
                              action_fault=carry.action_fault | (seen.finite & ~used),
                              nonfinite_obs=carry.nonfinite_obs + (~seen.finite).astype(jnp.int32), frames=frames,
                              inferences=carry.inferences + 1), jnp.ones((), bool)

    def skip(carry, t, weights, render_keys, policy_key):
        return carry, jnp.zeros((), bool)

    def control_step(carry: LoopCarry, t, weights, render_keys, policy_key):
        carry, inferred = jax.lax.cond(should_infer(reactive, t), infer, skip, carry, t, weights, render_keys,
                                       policy_key)
        action, valid, ctrl = next_target(carry.ctrl, carry.states)
        states = jax.vmap(task.step)(carry.states, action)
        ft, ft_camera = update_ft(task, carry.ft, states)
        latest = ft.latest - ft.tare
        carry = carry._replace(states=states, ctrl=ctrl, ft=ft, ft_fault=carry.ft_fault | ft.bad,
                               nonfinite_ft=carry.nonfinite_ft + ft.bad.astype(jnp.int32))
        record = {"phi": ctrl.phi, "phi_pred": carry.phi_pred, "force_norm": jnp.linalg.norm(latest[:, :3], axis=-1),
                  "torque_norm": jnp.linalg.norm(latest[:, 3:], axis=-1), "action": action, "valid": valid,
                  "shifted": ctrl.shifted, "use_contact": ctrl.use_contact,
                  "progress": states.metrics["progress"], "inferred": inferred,
                  "tcp_pos": states.data.site_xpos[:, task.robot.tcp_site],
                  "protective_stop": states.metrics.get("protective_stop", jnp.zeros_like(states.metrics["progress"]))}
        if eval_cfg.record_ft:
            record["ft_samples"] = ft_camera
        return carry, record

    def init(params, model_state, keys):
        batch = keys.shape[0]
        reset_keys, render_keys = reset_and_render_keys(keys)
        policy_key = jax.random.fold_in(keys[0], _POLICY_KEY_SALT)
        states = jax.vmap(task.reset)(reset_keys)
        ft = start_ft(task, states, history_len, tare=eval_cfg.tare_thresholds)
        videos = min(eval_cfg.video_episodes, batch) if policy_cfg.obs != "state" else 0
        carry = LoopCarry(
            states=states, ctrl=init_controller(reactive, batch), ft=ft, phi_pred=jnp.zeros((batch,), jnp.float32),
            ft_fault=ft.bad, action_fault=jnp.zeros((batch,), bool), nonfinite_ft=ft.bad.astype(jnp.int32),
            nonfinite_obs=jnp.zeros((batch,), jnp.int32), inferences=jnp.zeros((), jnp.int32),
            frames=jnp.zeros((num_frames, videos, cam_cfg.height, cam_cfg.width, 3), jnp.uint8))
        return carry, ((params, model_state), render_keys, policy_key)

    def body(carry, t, extras):
        return control_step(carry, t, *extras)

    def finish(carry, traj, extras, params, model_state, keys):
        metrics = dict(jax.vmap(task.metrics)(carry.states), ft_fault=carry.ft_fault.astype(jnp.float32),
                       action_fault=carry.action_fault.astype(jnp.float32),
                       nonfinite_ft=carry.nonfinite_ft.astype(jnp.float32),
                       nonfinite_obs=carry.nonfinite_obs.astype(jnp.float32))
        diagnostics = jax.vmap(task.episode_diagnostics)(carry.states)
        traj = dict(traj)
        inferred = traj.pop("inferred")
        trajectory = {k: jnp.swapaxes(v, 0, 1) for k, v in traj.items() if k != "ft_samples"}
        trajectory["inferred"] = inferred
        out = {"metrics": metrics, "diagnostics": diagnostics, "trajectory": trajectory,
               "frames": jnp.swapaxes(carry.frames, 0, 1),
               "inference_count": carry.inferences, "ft_history": carry.ft.camera}
        if eval_cfg.record_ft:
            out["ft_samples"] = jnp.swapaxes(traj["ft_samples"], 0, 1)
        return out

    loop = ChunkedLoop(init, body, finish, num_steps=num_steps, steps_per_call=eval_cfg.steps_per_call)

    return ClosedLoop(loop=loop, weights=(trained.params, trained.model_state), num_steps=num_steps,
                      policy_cfg=policy_cfg, reactive=reactive)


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
    keys = evaluated_keys(eval_cfg)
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
