"""``python -m foarjax.train``: train FoAR or a baseline on a task's demonstrations.

    python -m foarjax.train --task peel                                  # small CPU default, minutes
    python -m foarjax.train --task wipe --policy rise --steps 2000 --train.lr=1e-4
    python -m foarjax.train --task wipe --steps auto --time-limit 3600   # schedule fitted to one hour
    python -m foarjax.train --out runs/wipe-rise --resume                # continue from the newest checkpoint
    python -m foarjax.train --policy foar --preset paper --dry-run       # parameter counts, no data
    python -m foarjax.train --task wipe --preset state --num-demos 50 --time-limit 3600   # state obs, CPU

Without a dataset at ``--data`` (default ``data/<task>``) a small one is generated first. The run folder
(``runs/<task>-<policy>-<preset>-<time>`` by default) gets ``config.json``, ``checkpoints/``,
``metrics.jsonl`` and ``loss.png``; ``runs/LATEST`` names it. A new run of fewer than 2 000 steps (the
default is 150) keeps only its newest checkpoint (``--run.keep_last=K`` keeps more) and ends with a note
saying that it is a smoke test and what a real run takes. With ``--dry-run`` the model is built
abstractly (``jax.eval_shape``, nothing allocated) and the last output line is one JSON object with
``params_total`` and ``params_by_module``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from foarjax import _xla_env


def parameter_counts(policy_name: str, preset: str, overrides: list[str] | tuple[str, ...] = (), *,
                     task: str = "peel") -> dict:
    """{"policy", "preset", "params_total", "params_by_module", "config"} without allocating any array
    (a state-observation config takes ``task``'s state size)."""
    import dataclasses

    import jax

    from foarjax import policy, sim
    from foarjax.common.config import apply_overrides, to_dict

    cfg = apply_overrides(policy.policy_preset(preset, policy_name), list(overrides))
    if cfg.obs == "state" and cfg.state_dim == 0:
        cfg = dataclasses.replace(cfg, state_dim=sim.make(task).state_dim)
    params, _ = jax.eval_shape(lambda key: policy.get(policy_name).init(key, cfg), jax.random.PRNGKey(0))
    by_module = {name: sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(sub))
                 for name, sub in sorted(params.items())}
    return {"policy": policy_name, "preset": preset, "params_total": sum(by_module.values()),
            "params_by_module": by_module, "config": to_dict(cfg)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m foarjax.train", description=__doc__.split("\n")[0].strip("`: "),
        epilog="Any config field can be set with --SECTION.FIELD=VALUE, SECTION one of run, policy, train, "
               "pipeline (e.g. --train.lr=1e-4 --policy.alpha=10 --train.ema=True).")
    parser.add_argument("--task", default=None, help="wipe, wipe_general, peel or chop (default peel)")
    parser.add_argument("--policy", default=None, help="foar (default), rise, force_token, force_concat, "
                                                         "foar_3dcls, foar_mlp, foar_detect or dp")
    parser.add_argument("--preset", default=None,
                        help="network sizes: paper, small (default), tiny, compact (training state under 56 MB), "
                             "state (state observations on a CPU)")
    parser.add_argument("--obs", default=None, choices=("pointcloud", "state"),
                        help="observations: pointcloud (the paper) or state (privileged scene state, no camera); "
                             "default: the preset's")
    parser.add_argument("--steps", type=_steps_value, default=None,
                        help="training steps (default 150), or 'auto' with --time-limit: the schedule's length "
                             "fitted to the time limit at the measured step rate")
    parser.add_argument("--data", default=None, help="dataset folder (default data/<task>; generated if absent)")
    parser.add_argument("--num-demos", type=int, default=None,
                        help="episodes to generate if the dataset is absent (default 8; a --data folder other than "
                             "the default is generated into only when this is given)")
    parser.add_argument("--out", default=None, help="run folder (default runs/<task>-<policy>-<preset>-<time>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out (default: the one in runs/LATEST) from its newest checkpoint")
    parser.add_argument("--ckpt-every", type=int, default=None, help="steps between checkpoints (default 50)")
    parser.add_argument("--ckpt-min-seconds", type=float, default=None, dest="ckpt_min_s",
                        help="skip a checkpoint due by steps within this many seconds of the last (default 60; "
                        "the last step always checkpoints)")
    parser.add_argument("--log-every", type=int, default=None, help="steps between metric lines (default 10)")
    parser.add_argument("--seed", type=int, default=None, help="init, data order and demo seed (default 0)")
    parser.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                        help="stop (with a checkpoint) once the training loop has run this long")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--dry-run", action="store_true", help="build the model abstractly and report its size")
    parser.add_argument("policy_overrides", nargs="*", metavar="FIELD=VALUE",
                        help="with --dry-run: policy config overrides such as alpha=10")
    args, unknown = parser.parse_known_args(argv)
    bad = [a for a in unknown if not (a.startswith("--") and "=" in a and "." in a.split("=", 1)[0])]
    if bad:
        parser.error(f"unrecognized arguments {bad}; config overrides look like --train.lr=1e-4")
    args.overrides = [a[2:] for a in unknown]
    if args.policy_overrides and not args.dry_run:
        parser.error(f"positional overrides {args.policy_overrides} apply to --dry-run only; use --policy.FIELD=VALUE")
    return args


AUTO_STEPS_CAP = 10**7  # the upper bound of a fitted schedule (``--steps auto``)
SHORT_RUN_KEEP = 1
"""Checkpoints a new run of fewer than ``artifacts.SHORT_RUN_STEPS`` steps keeps (the library's default is
``RunConfig.keep_last``): each one is the whole training state (FoAR ``small``: 268 MB), and such a run is
a smoke test, so its newest is the only one of use."""


def _steps_value(text: str):
    """``--steps``: a positive int, or 'auto'."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of steps or 'auto', got {text!r}") from None


def train_loop_defaults():
    """The default ``RunConfig`` (imported lazily: the training loop pulls in the data pipeline)."""
    from foarjax.training.loop import RunConfig

    return RunConfig()


def run_changes(args: argparse.Namespace) -> dict:
    """The ``RunConfig`` fields set by flags (flags left out keep the defaults, or the resumed run's)."""
    flags = {"task": args.task, "policy": args.policy, "preset": args.preset, "steps": args.steps,
             "data_dir": args.data, "num_demos": args.num_demos, "out_dir": args.out,
             "ckpt_every": args.ckpt_every, "ckpt_min_s": args.ckpt_min_s, "log_every": args.log_every,
             "seed": args.seed, "obs": args.obs,
             "time_limit_s": args.time_limit}
    if args.steps == "auto":
        flags.update(steps=AUTO_STEPS_CAP, fit_steps=True)
    return {k: v for k, v in flags.items() if v is not None}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    if args.dry_run:
        try:
            defaults = train_loop_defaults()
            report = parameter_counts(args.policy or defaults.policy, args.preset or defaults.preset,
                                      args.policy_overrides, task=args.task or defaults.task)
        except ValueError as err:
            print(f"foarjax.train: {err}", file=sys.stderr)
            return 2
        for name, count in report["params_by_module"].items():
            print(f"{name:>20s} {count / 1e6:9.3f} M")
        print(f"{'total':>20s} {report['params_total'] / 1e6:9.3f} M")
        print(json.dumps({k: report[k] for k in ("policy", "preset", "params_total", "params_by_module")}))
        return 0

    from foarjax.training import parallel

    parallel.initialize_distributed()
    _xla_env.enable_compilation_cache()
    from foarjax.runs import artifacts as run_artifacts
    from foarjax.training import loop as train_loop
    from foarjax.common.interrupts import Interrupted, exit_code, raise_on_signals

    try:
        with raise_on_signals():  # before the loop (dataset, compilation) a signal stops at once
            summary = _train(args, run_artifacts, train_loop)
    except ValueError as err:
        print(f"foarjax.train: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        print(f"foarjax.train: {err}", file=sys.stderr)
        return exit_code(err.signum)
    print(train_loop.summary_table(summary))
    loss = summary.get("final", {}).get("loss")  # a resume of a finished run takes no step: no final loss
    note = run_artifacts.short_run_note(summary["steps"], "a loss far from converged" if loss is None else
                                        f"a final loss of {loss:.2f}, far from converged,")
    if note:
        print(note)
    return 0


def _train(args, run_artifacts, train_loop) -> dict:
    """Resolve or resume the configs and train (the loop handles SIGINT/SIGTERM itself: step, checkpoint)."""
    changes = run_changes(args)
    if args.resume:
        run_dir = changes.pop("out_dir", None) or run_artifacts.latest_run()
        cfgs = train_loop.resume_configs(run_dir, changes, args.overrides)
    else:
        if changes.get("steps", train_loop.RunConfig().steps) < run_artifacts.SHORT_RUN_STEPS:
            changes["keep_last"] = SHORT_RUN_KEEP  # --run.keep_last=K (applied after) still wins
        cfgs = train_loop.resolve_configs(train_loop.RunConfig(**changes), args.overrides)
    return train_loop.train(cfgs, resume=args.resume, progress=not args.quiet)


if __name__ == "__main__":
    sys.exit(main())
