"""Where a train step's time goes: each block's forward+backward apart, and an optional device profile.

    python experiments/bench/train_breakdown.py --policy foar --preset small --batch 64 --out breakdown.json
    python experiments/bench/train_breakdown.py --preset paper --batch 64 --profile prof/ --out b.json
    python experiments/bench/train_breakdown.py --preset tiny --batch 4 --points 512 --out /tmp/b.json  # CPU

On a synthetic batch (``foarjax.policy.synthetic``) it times, each as its own jitted program with
``block_until_ready`` (median of ``--repeats`` calls after warm-up):
  - the whole train step (loss, gradients, clipping, AdamW, EMA);
  - the forward+backward of each block, with the gradient taken with respect to that block's parameters
    and inputs: the sparse point encoder (voxelization + ResNet14), the point transformer readout,
    the force tokens + force transformer, the contact predictor (ResNet18 + F/T MLP), the diffusion
    head's loss (ConditionalUnet1D);
  - the optimizer update alone (clip + AdamW + EMA on gradients of the right shapes).

The blocks' sum is not the step time: XLA fuses across block boundaries in the whole step. With
``--profile DIR`` it also records a device trace of a few whole steps (``jax.profiler``) and prints the
kernels with the largest total device time, from the trace's Perfetto JSON. Prints tables and writes JSON
atomically.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import gzip
import importlib.util
import json
import os
import concurrent.futures
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from foarjax import policy
from foarjax.common.atomic_io import write_json_atomic
from foarjax.training import optim
from foarjax.policy import blocks
from foarjax.policy.head import action_loss
from foarjax.policy.synthetic import synthetic_batch
from foarjax.nn.sparse import kernel_map
from foarjax.training.step import TrainConfig, init_train_state_on_host, make_train_step


# jax.named_scope names the policy code puts around its blocks (see foarjax/policy), most specific first.
SCOPES = ("voxelize", "sparse_encoder", "point_transformer", "force_transformer", "contact_predictor",
          "action_head", "optimizer", "ema")


def _load_bench(name: str):
    """A sibling benchmark script as a module (the timing helper lives in experiments/bench/policy.py)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"foarjax_bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


median_ms = _load_bench("policy").median_ms  # (first call s incl. compile, median ms of the repeats)


def cost_of(compiled) -> dict:
    """XLA's cost analysis of a compiled program: {"gflop", "gbytes_accessed"} (None where the backend
    does not report them). These are the FLOP and memory-traffic floors the timings are read against."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # not every backend implements cost analysis
        cost = None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    cost = cost or {}
    scaled = lambda key: float(cost[key]) / 1e9 if key in cost else None
    return {"gflop": scaled("flops"), "gbytes_accessed": scaled("bytes accessed")}


class Program(NamedTuple):
    """A block's benchmark: ``run()`` calls it (compiling on the first call), ``cost()`` is its ``cost_of``."""

    run: Callable[[], object]
    cost: Callable[[], dict]


def _fwd_bwd(fn, *args) -> Program:
    """jitted value-and-grad of ``sum(fn(*args))`` over every float argument, as a zero-argument callable
    and its cost."""
    def scalar(*a):
        out = fn(*a)
        return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree_util.tree_leaves(out)
                   if jnp.issubdtype(x.dtype, jnp.floating))
    argnums = tuple(i for i, a in enumerate(args)
                    if any(jnp.issubdtype(x.dtype, jnp.floating) for x in jax.tree_util.tree_leaves(a)))
    grad = jax.jit(jax.value_and_grad(scalar, argnums=argnums))
    compiled = []  # compiled on the first call (timed as the first call), then reused

    def run():
        if not compiled:
            compiled.append(grad.lower(*args).compile())
        return compiled[0](*args)

    return Program(run, lambda: cost_of(compiled[0]) if compiled else cost_of(grad.lower(*args).compile()))


def block_programs(cfg, params: dict, state: dict, obs: dict, actions: jax.Array, key) -> dict:
    """name -> ``Program`` running that block's forward+backward (FoAR-family and RISE layouts)."""
    enc, enc_state = params, state
    programs = {}
    if "point_encoder" in enc:
        def points(p, xyz, rgb):
            return blocks.point_tokens(p, enc_state["point_encoder"], cfg,
                                       {**obs, "cloud_xyz": xyz, "cloud_rgb": rgb}, train=True)[:2]
        programs["point encoder (voxelize + sparse ResNet14)"] = _fwd_bwd(points, enc["point_encoder"],
                                                                         obs["cloud_xyz"], obs["cloud_rgb"])
        tokens, pos, valid, _ = blocks.point_tokens(enc["point_encoder"], enc_state["point_encoder"], cfg, obs,
                                                    train=True)
        programs["point transformer readout"] = _fwd_bwd(
            lambda p, t, q: blocks.readout(p, cfg, t, q, valid, key, True), enc["point_transformer"], tokens, pos)
    if "force_transformer" in enc:
        def force(pe, pt, ft):
            tokens, pos, valid = blocks.force_tokens(pe, cfg, ft)
            return blocks.readout(pt, cfg, tokens, pos, valid, key, True)
        programs["force tokens + force transformer"] = _fwd_bwd(force, enc["force_encoder"],
                                                                enc["force_transformer"], obs["ft"])
    if "contact_predictor" in enc and "image_encoder" in enc["contact_predictor"]:
        def predictor(p, image, ft):
            return blocks.contact_predictor_logit(p, enc_state["contact_predictor"], cfg, image, ft,
                                                  train=True)[0]
        programs["contact predictor (ResNet18 + F/T MLP)"] = _fwd_bwd(predictor, enc["contact_predictor"],
                                                                      obs["image"], obs["ft"])
    pol = policy.get(cfg.name)
    cond = jnp.zeros((actions.shape[0], pol.cond_dim(cfg)), jnp.float32)
    programs["diffusion head loss (UNet1D)"] = _fwd_bwd(lambda p, c: action_loss(p, cfg, c, actions, key),
                                                        params["action_head"], cond)
    return programs


def bench_optimizer(train_state, train_cfg: TrainConfig, repeats: int) -> float:
    """Median ms of the global norm + AdamW + EMA update for gradients shaped like the parameters."""
    grads = jax.tree_util.tree_map(lambda p: jnp.full_like(p, 1e-3), train_state.params)

    @jax.jit
    def update(params, opt_state, ema_params, step, grads):
        norm = optim.global_norm(grads)
        params, opt_state = optim.adamw_update(grads, opt_state, params, train_cfg.lr,
                                               weight_decay=train_cfg.weight_decay)
        ema = optim.ema_update(optim.EMAState(ema_params, step), params)
        return params, opt_state, ema.params, norm

    args = (train_state.params, train_state.opt_state, train_state.ema_params, train_state.step, grads)
    return median_ms(lambda: update(*args), repeats)[1]


def profile_top_kernels(trace_dir: str, top: int) -> tuple[list[dict], list[dict]]:
    """(largest device-time ops, device time per model scope) from the trace JSON ``jax.profiler`` wrote
    under ``trace_dir``; scopes are the ``jax.named_scope`` names of ``SCOPES`` found in an op's source."""
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
    files += sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not files:
        return [], []
    with gzip.open(files[-1], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {}  # (pid, tid) -> thread name, to keep device streams only
    pids = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            names[(e.get("pid"), e.get("tid"))] = e.get("args", {}).get("name", "")
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pids[e.get("pid")] = e.get("args", {}).get("name", "")
    # Device processes carry an "XLA Ops" line (HLO op names, one event per op run) and per-stream kernel
    # lines; ops are counted where present (they name what the program does), else the stream kernels.
    by_line = {line: (collections.Counter(), collections.Counter(), {}, collections.Counter())
               for line in ("ops", "kernels")}
    for e in events:
        if e.get("ph") != "X" or "dur" not in e or "/device:" not in pids.get(e.get("pid"), ""):
            continue
        thread = names.get((e.get("pid"), e.get("tid")), "")
        line = "ops" if thread == "XLA Ops" else "kernels" if "stream" in thread.lower() else None
        if line is not None:
            source = " ".join(str(v) for v in e.get("args", {}).values())
            by_line[line][0][e["name"]] += e["dur"]
            by_line[line][1][e["name"]] += 1
            by_line[line][2].setdefault(e["name"], source[:300])
            scope = next((s for s in SCOPES if s in source), "other")
            by_line[line][3][scope] += e["dur"]
    totals, counts, sources, scopes = by_line["ops"] if by_line["ops"][0] else by_line["kernels"]
    total = sum(totals.values()) or 1.0
    kernels = [{"kernel": name, "total_ms": us / 1e3, "calls": counts[name], "share": us / total,
                "source": sources.get(name, "")} for name, us in totals.most_common(top)]
    by_scope = [{"scope": name, "total_ms": us / 1e3, "share": us / total} for name, us in scopes.most_common()]
    return kernels, by_scope


def compiled_step_variants(pol, cfg, train_state, batches: list[int], methods: list[str], points: int,
                           workers: int):
    """Yield ((batch size, search method), synthetic batch, compiled step, compile s) as each compile ends.

    Each variant is traced with the method in its config (``point_encoder.kernel_map_search``); XLA's
    compilations then run in up to ``workers`` threads (they release the GIL). A variant is yielded, to be
    timed, as soon as it is compiled, so a run cut off by a time limit still has the first ones.
    """
    lowered = {}
    for size in batches:
        batch = synthetic_batch(jax.random.PRNGKey(1), cfg, size, points)
        step_cfg = TrainConfig(batch_size=size, warmup_steps=10, total_steps=1000, ema=True)
        for method in methods:
            method_cfg = dataclasses.replace(
                cfg, point_encoder=dataclasses.replace(cfg.point_encoder, kernel_map_search=method))
            step = jax.jit(make_train_step(pol, method_cfg, step_cfg), donate_argnums=0)
            lowered[(size, method)] = (batch, step.lower(train_state, batch))

    def compile_one(key):
        start = time.perf_counter()
        compiled = lowered[key][1].compile()
        return key, lowered[key][0], compiled, time.perf_counter() - start

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for future in concurrent.futures.as_completed([pool.submit(compile_one, key) for key in lowered]):
            yield future.result()


def stepper(holder: dict, compiled, batch):
    """A no-argument call of one compiled train step on ``holder["state"]`` (donated and replaced)."""
    def one_step():
        holder["state"], metrics = compiled(holder["state"], batch)
        return metrics["loss"]
    return one_step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="foar", choices=policy.POLICY_NAMES)
    parser.add_argument("--preset", default="small", choices=sorted(policy.PRESETS))
    parser.add_argument("--batch", default="64", help="batch size, or a comma list (one compiled step each; the "
                        "first is the one profiled and broken down)")
    parser.add_argument("--search-methods", nargs="+", choices=kernel_map.SEARCH_METHODS, default=None,
                        help="kernel-map search methods to time the whole step with (default: the backend's)")
    parser.add_argument("--compile-workers", type=int, default=2,
                        help="variants compiled at once (each compile also uses several threads itself)")
    parser.add_argument("--no-blocks", action="store_true", help="time only the whole step(s), not each block")
    parser.add_argument("--points", type=int, default=8_000, help="points per cloud")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--profile", metavar="DIR", help="also write a device trace of 3 steps and rank its kernels")
    parser.add_argument("--top", type=int, default=25, help="kernels listed from the profile")
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)

    cfg = dataclasses.replace(policy.policy_preset(args.preset, args.policy), compute_dtype=args.dtype)
    pol = policy.get(cfg.name)
    batches = [int(b) for b in str(args.batch).split(",") if b]
    methods = args.search_methods or [kernel_map.search_method()]
    train_cfg = TrainConfig(batch_size=batches[0], warmup_steps=10, total_steps=1000, ema=True)
    train_state = init_train_state_on_host(pol, cfg, train_cfg)
    result = {"policy": cfg.name, "preset": args.preset, "dtype": args.dtype, "batch": batches[0],
              "points": args.points, "device": str(jax.devices()[0].device_kind), "jax": jax.__version__}
    holder, variants = {"state": train_state}, {}
    rows_by_variant = result["train_step_variants"] = []
    for (size, method), batch, compiled, compile_s in compiled_step_variants(
            pol, cfg, train_state, batches, methods, args.points, args.compile_workers):
        variants[(size, method)] = (batch, compiled)
        first, step_ms = median_ms(stepper(holder, compiled, batch), args.repeats)
        row = {"batch": size, "search_method": method, "compile_s": compile_s, "first_call_s": first,
               "ms": step_ms, "samples_per_s": size / step_ms * 1e3, **cost_of(compiled)}
        rows_by_variant.append(row)
        print(f"whole train step, batch {size}, search {method}: {step_ms:.2f} ms = "
              f"{row['samples_per_s']:.0f} samples/s (compile {compile_s:.1f} s)", flush=True)
        write_json_atomic(args.out, result)  # each part is saved as it finishes: a cut-off run keeps the rest
    first_key = (batches[0], methods[0])  # the variant profiled and broken down
    first_row = next(r for r in rows_by_variant if (r["batch"], r["search_method"]) == first_key)
    step_ms = first_row["ms"]
    step_cost = {k: first_row[k] for k in ("gflop", "gbytes_accessed")}
    result["train_step"] = {k: first_row[k] for k in ("first_call_s", "ms", "samples_per_s")} | step_cost
    batch, compiled = variants[first_key]
    one_step = stepper(holder, compiled, batch)

    if args.profile:  # before the per-block programs, whose compilation takes longer than the trace
        jax.block_until_ready(one_step())
        with jax.profiler.trace(args.profile, create_perfetto_trace=True):
            for _ in range(3):
                jax.block_until_ready(one_step())
        result["profile_dir"] = args.profile
        result["top_kernels"], result["device_time_by_scope"] = profile_top_kernels(args.profile, args.top)
        write_json_atomic(args.out, result)
    if args.no_blocks:
        print(f"wrote {args.out}")
        return 0
    state = holder["state"]
    obs = {k: v for k, v in batch.items() if k not in ("action", "contact")}
    rows = result["blocks"] = []
    for name, fn in block_programs(cfg, state.params, state.model_state, obs, batch["action"],
                                   jax.random.PRNGKey(7)).items():
        first, ms = median_ms(fn.run, args.repeats)
        rows.append({"block": name, "fwd_bwd_ms": ms, "first_call_s": first, "share_of_step": ms / step_ms,
                     **fn.cost()})
        print(f"{name}: {ms:.2f} ms", flush=True)
        write_json_atomic(args.out, result)
    optimizer_ms = bench_optimizer(state, train_cfg, args.repeats)
    rows.append({"block": "optimizer (clip + AdamW + EMA)", "fwd_bwd_ms": optimizer_ms, "first_call_s": None,
                 "share_of_step": optimizer_ms / step_ms, "gflop": None, "gbytes_accessed": None})
    write_json_atomic(args.out, result)

    print(f"{cfg.name} / {args.preset} / {args.dtype}, batch {args.batch}, {args.points} points, on "
          f"{result['device']}")
    fmt = lambda v: f"{v:>10.2f}" if v is not None else f"{'-':>10s}"
    print(f"{'what':<46s}{'ms':>10s}{'of step':>10s}{'GFLOP':>10s}{'GB moved':>10s}")
    print(f"{'whole train step':<46s}{step_ms:>10.2f}{'100 %':>10s}{fmt(step_cost['gflop'])}"
          f"{fmt(step_cost['gbytes_accessed'])}")
    for row in rows:
        print(f"{row['block']:<46s}{row['fwd_bwd_ms']:>10.2f}{100 * row['share_of_step']:>8.0f} %"
              f"{fmt(row['gflop'])}{fmt(row['gbytes_accessed'])}")
    for row in result.get("device_time_by_scope", []):
        print(f"  scope {row['scope']:<40s}{row['total_ms'] / 3:>9.2f} ms/step {100 * row['share']:>5.1f} %")
    for row in result.get("top_kernels", []):
        print(f"{row['kernel'][:60]:<60s}{row['total_ms'] / 3:>9.2f} ms/step {100 * row['share']:>5.1f} %  "
              f"x{row['calls'] // 3}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
