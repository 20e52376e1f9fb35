"""Program size of the compiled train step: instructions in XLA's optimized entry computation, a proxy for
the number of GPU kernels that a backend without a device can count.

    python experiments/bench/program_size.py --out program_size.json                       # FoAR and RISE small
    python experiments/bench/program_size.py --policies foar rise dp --preset compact --out p.json

For each policy it compiles (on the default backend, usually the CPU) three programs on a synthetic batch
(``foarjax.policy.synthetic``, ``--batch`` samples of ``--points`` points):
  - ``step``: the whole train step (loss, gradients, clipping, AdamW, EMA), as ``foarjax.training`` runs it;
  - ``grads``: the loss and its gradients alone;
  - ``update``: clipping + AdamW + EMA alone, on gradients shaped like the parameters;
and counts, in each optimized entry computation, its instructions and how many are fusions (each fusion
and each unfused op is roughly one kernel launch on a GPU), with the parameter leaves and their count.
Prints a table and writes JSON atomically.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import re
import time

import jax
import jax.numpy as jnp

from foarjax import policy
from foarjax.common.atomic_io import write_json_atomic
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training import optim
from foarjax.training.flat import as_tree
from foarjax.training.step import TrainConfig, init_train_state, make_train_step, tree_layout

def entry_counts(hlo_text: str) -> dict:
    """{"instructions", "fusions", "by_op": {op: n}} of the ENTRY computation of an optimized HLO module."""
    lines = hlo_text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("ENTRY "))
    ops = collections.Counter()
    for line in lines[start + 1:]:
        if line.startswith("}"):
            break
        if " = " not in line:
            continue
        rhs = line.split(" = ", 1)[1]
        # "f32[8,3]{1,0} fusion(...)" or "(f32[], s32[]) tuple(...)": the op is the word before the first "("
        # that follows the result shape
        match = re.search(r"\b([a-z][\w.-]*)\(", rhs[_shape_end(rhs):])
        if match:
            ops[match.group(1)] += 1
    return {"instructions": sum(ops.values()), "fusions": ops.get("fusion", 0),
            "by_op": dict(ops.most_common(12))}


def _shape_end(rhs: str) -> int:
    """Index just past the result shape at the start of an HLO instruction's right-hand side."""
    if rhs.startswith("("):  # a tuple shape: skip to its matching parenthesis
        depth = 0
        for i, ch in enumerate(rhs):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return i + 1
    return rhs.find(" ") + 1 if " " in rhs else 0


def compile_counts(fn, *args) -> dict:
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    counts = entry_counts(compiled.as_text())
    counts["compile_s"] = time.perf_counter() - start
    return counts


def program_sizes(name: str, preset: str, batch: int, points: int, state_task: str, flat: bool = False) -> dict:
    cfg = policy.policy_preset(preset, name)
    if cfg.obs == "state":
        from foarjax import sim

        cfg = dataclasses.replace(cfg, state_dim=sim.make(state_task).state_dim)
    pol = policy.get(name)
    train_cfg = TrainConfig(batch_size=batch, warmup_steps=10, total_steps=1000, ema=True, flat_update=flat)
    state = init_train_state(pol, cfg, train_cfg)
    data = synthetic_batch(jax.random.PRNGKey(1), cfg, batch, points)
    leaves = jax.tree_util.tree_leaves(tree_layout(state).params)
    step = compile_counts(make_train_step(pol, cfg, train_cfg), state, data)

    def grads(params, model_state, batch_, key):
        return jax.grad(lambda p: pol.loss(as_tree(p), model_state, cfg, batch_, key, train=True)[0])(params)

    grad_counts = compile_counts(grads, state.params, state.model_state, data, jax.random.PRNGKey(0))

    def update(g, opt_state, params, ema_params, step_):
        g, norm = optim.clip_by_global_norm(g, train_cfg.clip_grad_norm or 1.0)
        params, opt_state = optim.adamw_update(g, opt_state, params, 1e-4)
        ema = optim.ema_update(optim.EMAState(ema_params, step_), params)
        return params, opt_state, ema.params, norm

    zeros = jax.tree_util.tree_map(jnp.zeros_like, state.params)
    update_counts = compile_counts(update, zeros, state.opt_state, state.params, state.ema_params, state.step)
    return {"policy": name, "preset": preset, "layout": "flat" if flat else "tree", "batch": batch, "points": points,
            "param_leaves": len(leaves),
            "params": int(sum(x.size for x in leaves)), "step": step, "grads": grad_counts, "update": update_counts}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", default=["foar", "rise"], choices=policy.POLICY_NAMES)
    parser.add_argument("--preset", default="small", choices=sorted(policy.PRESETS))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--layouts", nargs="+", default=["tree"], choices=("tree", "flat"),
                        help="training-state layouts to compile (flat: TrainConfig.flat_update)")
    parser.add_argument("--state-task", default="wipe", help="the task whose state size a state preset takes")
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)
    rows = [program_sizes(p, args.preset, args.batch, args.points, args.state_task, layout == "flat")
            for layout in args.layouts for p in args.policies]
    device = jax.devices()[0]
    result = {"device": f"{device.platform}: {device.device_kind}", "jax": jax.__version__, "rows": rows}
    write_json_atomic(args.out, result)
    print(f"compiled on {result['device']}, preset {args.preset}, batch {args.batch}, {args.points} points")
    print(f"{'policy':<14}{'layout':>7}{'leaves':>8}{'step instr':>12}{'fusions':>9}{'grads':>8}{'update':>8}"
          f"{'compile s':>11}")
    for r in rows:
        print(f"{r['policy']:<14}{r['layout']:>7}{r['param_leaves']:>8}{r['step']['instructions']:>12}"
              f"{r['step']['fusions']:>9}{r['grads']['instructions']:>8}{r['update']['instructions']:>8}"
              f"{r['step']['compile_s']:>11.1f}")
    for layout in args.layouts:
        same = [r for r in rows if r["layout"] == layout]
        for r in same[:-1]:
            print(f"{layout}: {r['policy']}/{same[-1]['policy']} step instructions: "
                  f"{r['step']['instructions'] / same[-1]['step']['instructions']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
