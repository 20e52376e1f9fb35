"""Where the training loop's time goes: the batch sampler, the train step, and the host's waits between them.

    python experiments/bench/train_loop_rate.py --data data/wipe --policy foar --out loop_rate.json
    python experiments/bench/train_loop_rate.py --data data/peel --policy rise --preset tiny --steps 40 \
        --out /tmp/loop_rate.json                                                          # CPU smoke

It builds the loop's own compiled pieces (``foarjax.training.inputs.make_loop_functions``) on a real dataset and
times ``--steps`` steps in each of these ways (steps/s, after compilation and one warm-up round):

  - ``sampler``: the device-side batch sampler alone;
  - ``step_fixed_batch``: the train step alone, on one batch drawn once;
  - ``sampler+step, wait every K``: both, waiting on the device every K steps (``--waits``; K = 10 is what
    ``--steps auto``'s trial times);
  - ``sampler+step, metrics every 50``: both, fetching the metrics every 50 steps and never waiting
    otherwise (what the loop does with ``--log-every 50``).

The loop on one H100 ran at ~60 % of the rate its ``--steps auto`` trial measured (docs/performance.md);
these rows tell the sampler's share from the dispatch pattern's. Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import time

import foarjax  # noqa: F401  (sets the MJX CPU XLA flags before jax is imported)
import jax

from foarjax import _xla_env

from foarjax.training import parallel
from foarjax import policy as policy_lib
from foarjax.common.atomic_io import write_json_atomic
from foarjax.data import open_dataset
from foarjax.training.inputs import make_loop_functions
from foarjax.training.loop import RunConfig, norm_stats_for, resolve_configs
from foarjax.training.step import init_train_state_on_host


def _rate(run_steps, steps: int) -> float:
    """steps/s of ``run_steps(steps)`` (which must end waiting on the device), after one warm-up round."""
    run_steps(min(steps, 10))
    start = time.perf_counter()
    run_steps(steps)
    return steps / (time.perf_counter() - start)


def measure(args) -> dict:
    overrides = [f"train.batch_size={args.batch}", "train.ema=True", *args.override]
    cfgs = resolve_configs(RunConfig(task=args.task, policy=args.policy, preset=args.preset, steps=1000,
                                     data_dir=args.data), overrides)
    dataset = open_dataset(args.data, expected_task=args.task)
    mesh = parallel.make_data_mesh()
    policy = policy_lib.get(args.policy)
    sample_batch, data, train_step, schedule = make_loop_functions(
        cfgs, policy, dataset, norm_stats_for(dataset, cfgs.pipeline, cfgs.policy), mesh)
    holder = {"state": parallel.put_replicated(init_train_state_on_host(policy, cfgs.policy, cfgs.train), mesh)}
    fixed_batch = sample_batch(data, holder["state"].step)

    def compiled_once():
        start = time.perf_counter()
        state, metrics = train_step(holder["state"], fixed_batch, schedule)
        jax.block_until_ready(state.step)
        holder["state"] = state
        return time.perf_counter() - start

    first_step_s = compiled_once()

    def sampler_only(n):
        batch = None
        for _ in range(n):
            batch = sample_batch(data, holder["state"].step)
        jax.block_until_ready(batch)

    def step_only(n):
        state = holder["state"]
        for _ in range(n):
            state, _ = train_step(state, fixed_batch, schedule)
        holder["state"] = jax.block_until_ready(state)

    def both(wait_every: int | None, metrics_every: int | None):
        def run(n):
            state = holder["state"]
            for i in range(1, n + 1):
                state, metrics = train_step(state, sample_batch(data, state.step), schedule)
                if wait_every and i % wait_every == 0:
                    jax.block_until_ready(state.step)
                if metrics_every and i % metrics_every == 0:
                    {k: float(v) for k, v in jax.device_get(metrics).items()}
            holder["state"] = jax.block_until_ready(state)
        return run

    rows = [("sampler", sampler_only), ("step_fixed_batch", step_only)]
    rows += [(f"sampler+step, wait every {k}", both(k, None)) for k in args.waits]
    rows += [("sampler+step, metrics every 50", both(None, 50))]
    results = [{"what": name, "steps_per_s": _rate(fn, args.steps)} for name, fn in rows]
    for row in results:
        row["ms_per_step"] = 1000.0 / row["steps_per_s"]
        row["samples_per_s"] = row["steps_per_s"] * args.batch
    return {"policy": args.policy, "preset": args.preset, "task": args.task, "batch": args.batch,
            "timed_steps": args.steps, "first_step_s": first_step_s, "overrides": overrides,
            "device": str(jax.devices()[0].device_kind), "devices": mesh.devices.size, "rows": results}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="dataset folder (python -m foarjax.demos)")
    parser.add_argument("--task", default="wipe")
    parser.add_argument("--policy", default="foar", choices=policy_lib.POLICY_NAMES)
    parser.add_argument("--preset", default="small", choices=sorted(policy_lib.PRESETS))
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200, help="steps timed per row")
    parser.add_argument("--waits", type=int, nargs="+", default=[1, 10], help="K of the 'wait every K' rows")
    parser.add_argument("--override", nargs="*", default=["pipeline.augment.spatial=False"],
                        help="more config overrides (default: the training default, spatial augmentation off)")
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)
    _xla_env.enable_compilation_cache()  # after a training run with the same configs the step is a cache hit
    result = measure(args)
    print(f"{args.policy} {args.preset}, batch {args.batch}, {result['device']}: first step "
          f"{result['first_step_s']:.1f} s (compilation)")
    print("| what | steps/s | ms/step | samples/s |\n|---|---|---|---|")
    for row in result["rows"]:
        print(f"| {row['what']} | {row['steps_per_s']:.1f} | {row['ms_per_step']:.2f} | {row['samples_per_s']:.0f} |")
    write_json_atomic(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
