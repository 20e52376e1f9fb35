"""``python -m foarjax.rollout``: closed-loop evaluation of a trained policy with reactive control.

    python -m foarjax.rollout                                   # latest run (runs/LATEST), CPU-sized default
    python -m foarjax.rollout --ckpt runs/peel-foar-... --episodes 100 --batch 100   # one GPU
    python -m foarjax.rollout --ckpt RUN --disturbance rewrite+move --reactive off

Writes ``<out>/metrics.json`` (per-episode metrics, aggregates with 95 % confidence intervals,
throughput, the resolved configs), ``episode<i>.mp4`` videos of the first ``--videos`` episodes (the
frames the policy saw, one per inference) and ``episode0.png`` (φ, |F|, |τ| and the executed target
over time), and prints a table. Library: ``foarjax.evaluation.closed_loop``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

from foarjax import _xla_env
from foarjax.common.disturbances import DISTURBANCE_CHOICES, disturbance_name

REACTIVE_CHOICES = ("on", "off", "phi1", "detect")
ENSEMBLE_CHOICES = ("act", "new", "old", "avg")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m foarjax.rollout",
        description="Batched closed-loop evaluation with FoAR's reactive control -> metrics.json with 95 % "
                    "confidence intervals, videos and a φ/force/action plot.")
    parser.add_argument("--ckpt", default=None, help="run folder, its checkpoints/ or one ckpt_<step> folder "
                        "(default: the run named in runs/LATEST)")
    parser.add_argument("--episodes", type=int, default=2, help="number of episodes (default 2)")
    parser.add_argument("--batch", type=int, default=None, help="environments per jitted batch "
                        "(default min(episodes, 2); GPUs like 100+)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="control steps per episode at 10 Hz (default: the task's episode length)")
    parser.add_argument("--disturbance", default="none", choices=DISTURBANCE_CHOICES,
                        help="wipe_general robustness test: new ink, board moved, or both (default none)")
    parser.add_argument("--reactive", default="on", choices=REACTIVE_CHOICES,
                        help="on: Algorithm 1; off: no reactive control; phi1: φ := 1; detect: contact detection "
                             "from the current F/T instead of prediction (default on)")
    parser.add_argument("--inference-every", type=int, default=None, metavar="N",
                        help="control steps between policy calls, Algorithm 1's N_inference (default 8, the authors')")
    parser.add_argument("--ensemble", default=None, choices=ENSEMBLE_CHOICES,
                        help="how overlapping chunks make one action: act (exponential weights, k 0.01, the "
                             "authors'), new (the newest chunk), old (the oldest), avg (plain mean); default act")
    parser.add_argument("--ensemble-k", type=float, default=None, metavar="K",
                        help="decay per step of age of the act weights exp(-K * age) (default 0.01, the authors': "
                             "nearly a plain mean; larger K trusts the newer chunks more)")
    parser.add_argument("--contact-ensemble-k", type=float, default=None, metavar="K",
                        help="the contact buffer's own act decay (Algorithm 1 on: chunks sampled with φ >= 0.9), "
                             "the free-motion buffer keeping --ensemble-k (default: the same K for both)")
    parser.add_argument("--epsilon-mm", type=float, default=None, metavar="MM",
                        help="Algorithm 1's shift ε of a chunk whose contact is too weak (default 6 mm, the "
                             "authors'; 0: the contact buffer without the shift)")
    parser.add_argument("--noise", default="fresh", choices=("fresh", "episode"),
                        help="the diffusion head's starting noise: fresh at every inference (the authors') or one "
                             "draw per episode, reused (chunks keep to one mode of the demos; default fresh)")
    parser.add_argument("--policy", default=None, help="refuse a checkpoint of any other policy (e.g. foar)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses key i of split(PRNGKey(seed)) (default 0)")
    parser.add_argument("--videos", type=int, default=1, help="episodes with an mp4 video (default 1, at most --batch)")
    parser.add_argument("--dtype", default=None, choices=("float32", "bfloat16"),
                        help="policy compute dtype at inference (default: the trained one)")
    parser.add_argument("--no-tare", action="store_true",
                        help="do not subtract the reset reading before Algorithm 1's force/torque thresholds")
    parser.add_argument("--out", default=None, help="output folder (default <run>/eval_<timestamp>)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--steps-per-call", type=int, default=None, metavar="K",
                        help="control steps per jitted call (default: the whole episode in one call; "
                             "docs/performance.md says when chunks are faster)")
    args = parser.parse_args(argv)
    for name in ("episodes", "batch", "max_steps", "steps_per_call", "inference_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.videos < 0:
        parser.error(f"--videos must be >= 0, got {args.videos}")
    args.disturbance = disturbance_name(args.disturbance)
    return args


def reactive_of_args(args: argparse.Namespace):
    """The ``ReactiveConfig`` of the controller flags (--reactive, --inference-every, --ensemble, --ensemble-k,
    --contact-ensemble-k, --epsilon-mm), shared by every command that takes them."""
    from foarjax.evaluation.closed_loop import reactive_config

    return reactive_config(args.reactive, inference_every=args.inference_every, ensemble=args.ensemble,
                           ensemble_k=args.ensemble_k, contact_k=args.contact_ensemble_k,
                           epsilon=None if args.epsilon_mm is None else args.epsilon_mm / 1000.0)


def evaluate_run(args: argparse.Namespace, *, log=print) -> dict:
    """Load the policy, run the episodes, write metrics.json, videos and the plot; returns the summary."""
    import jax
    import numpy as np

    from foarjax.evaluation import closed_loop as ev
    from foarjax.evaluation import report
    from foarjax.evaluation import stats
    from foarjax.common.config import to_dict
    from foarjax.common.atomic_io import write_text_atomic
    from foarjax.common.interrupts import raise_if_interrupted
    from foarjax.runs.artifacts import latest_run, load_trained_policy, run_folder_of
    from foarjax.sim.scene import CONTROL_DT

    ckpt = args.ckpt if args.ckpt is not None else latest_run()
    trained = load_trained_policy(ckpt, expected_policy=args.policy)
    batch = args.batch or min(args.episodes, 2)
    reactive = reactive_of_args(args)
    eval_cfg = ev.EvalConfig(episodes=args.episodes, batch=min(batch, args.episodes), max_steps=args.max_steps,
                             reactive=reactive, disturbance=args.disturbance,
                             seed=args.seed, video_episodes=min(args.videos, batch), inference_dtype=args.dtype,
                             tare_thresholds=not args.no_tare, steps_per_call=args.steps_per_call,
                             noise=args.noise)
    task = ev.make_eval_task(trained, eval_cfg)
    out_dir = args.out or os.path.join(run_folder_of(ckpt), "eval_" + datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    log(f"evaluating {trained.policy_cfg.name} (step {trained.step}) on {trained.task}: {eval_cfg.episodes} episodes, "
        f"batch {eval_cfg.batch}, reactive {args.reactive}, disturbance {eval_cfg.disturbance} -> {out_dir}")

    from tqdm import tqdm

    with tqdm(total=eval_cfg.episodes, unit="ep", disable=args.quiet, desc="rollout") as bar:
        def progress(done, total):
            raise_if_interrupted()  # a Ctrl-C whose first raise a finalizer swallowed
            bar.update(min(eval_cfg.batch, eval_cfg.episodes - bar.n))

        result = ev.evaluate(task, trained, eval_cfg, progress=progress)
    os.makedirs(out_dir, exist_ok=True)  # only now: an interrupted evaluation leaves no folder behind
    metrics = result["metrics"]
    summary = stats.summarize_metrics(metrics, seed=args.seed)
    files = {}
    frames = result["frames"]
    fps = 1.0 / (CONTROL_DT * reactive.inference_every)
    for i in range(frames.shape[0]):
        files[f"video_{i}"] = report.write_video(os.path.join(out_dir, f"episode{i}.mp4"), frames[i], fps)
    files["plot"] = report.plot_episode(
        os.path.join(out_dir, "episode0.png"), result["trajectory"], 0, phi_threshold=reactive.phi_threshold,
        force_threshold=reactive.force_threshold, torque_threshold=reactive.torque_threshold, control_dt=CONTROL_DT,
        title=f"{trained.policy_cfg.name} on {trained.task}, episode 0 (reactive {args.reactive})")
    device = jax.devices()[0]
    output = {
        "checkpoint": trained.checkpoint, "task": trained.task, "policy": trained.policy_cfg.name,
        "train_step": int(trained.step), "eval_config": to_dict(eval_cfg), "reactive_switch": args.reactive,
        "num_steps": result["num_steps"], "inferences_per_episode": result["inference_count"],
        "per_episode": {k: np.asarray(v).tolist() for k, v in metrics.items()},
        "per_episode_diagnostics": {k: [None if np.isnan(x) else float(x) for x in np.asarray(v)]
                                    for k, v in result["diagnostics"].items()},
        "aggregate": summary,
        "throughput": dict(result["timing"], device=f"{device.platform}: {device.device_kind}"),
        "files": {k: os.path.basename(v) for k, v in files.items()},
    }
    write_text_atomic(os.path.join(out_dir, "metrics.json"), json.dumps(output, indent=1) + "\n")
    output["table"] = report.format_table(summary, result["timing"])
    output["out_dir"] = out_dir
    return output


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    _xla_env.enable_compilation_cache()
    from foarjax.common.interrupts import Interrupted, exit_code, raise_on_signals

    try:
        with raise_on_signals():
            output = evaluate_run(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        print(f"foarjax.rollout: {err}: no metrics written (metrics.json is written once every episode has "
              "run; the episodes done so far are discarded)", file=sys.stderr)
        return exit_code(err.signum)
    print(output["table"])
    print(f"results in {output['out_dir']}: metrics.json, " + ", ".join(output["files"].values()))
    from foarjax.runs.artifacts import short_run_note

    note = short_run_note(output["train_step"], "a score near 0")
    if note:
        print(note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
