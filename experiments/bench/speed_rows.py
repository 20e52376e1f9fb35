"""The speed goals of docs/performance.md in one go: each row a subprocess with its own time cap, so a short
GPU job gets every row it has time for, and the anchor runs in the same call as the rows it anchors.

    python experiments/bench/speed_rows.py --anchor bench/torch_anchor.py --out speed.json     # one GPU
    python experiments/bench/speed_rows.py --rows small,compile,eval1000 --limit 300 --out speed.json
    python experiments/bench/speed_rows.py --quick --out /tmp/speed.json                         # CPU smoke

rows (in this order):
  anchor    the PyTorch anchor (--anchor PATH: FoAR's dense blocks, torch.compile): samples/s at batch 240
            and batch-1 inference ms; skipped without --anchor
  paper     experiments/bench/policy.py, FoAR `paper`, batch 240, 20 000 points: train samples/s, batch-1
            sample ms (the ratios to the anchor are printed when both ran)
  small     the same for FoAR and RISE `small` at batch 64, 12 288 points: samples/s and FoAR/RISE step time
  flat      the small row with the train state in the flat layout (--flat-update, TrainConfig.flat_update)
  demos     50 wipe demos (`foarjax.demos`, batch 50) into a fresh persistent compilation cache, then again
            from the warm cache: total seconds each
  compile   `foarjax.train` FoAR `small`, 3 steps on --data, fresh cache then warm: the first step's seconds
  eval1000  `foarjax.rollout` of the compile row's run on 1 000 wipe episodes, compile included
Prints the table and writes JSON (atomically) after every row. --quick shrinks every row to seconds on a
CPU (tiny preset, 2 demos of 4 steps, 2 episodes), for tests and for checking a job before it goes out.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
from foarjax.common.atomic_io import write_json_atomic  # noqa: E402

ROWS = ("anchor", "paper", "small", "flat", "demos", "compile", "eval1000")
# each row's own cap (s): a row that hangs or runs slow takes only its share of the job (the anchor, eager and
# compiled train steps and two inference modes, took 153 s on one H100)
ROW_CAPS = {"anchor": 240, "paper": 150, "small": 200, "flat": 200, "demos": 240, "compile": 300, "eval1000": 240}


def sizes(quick: bool) -> dict:
    """Row sizes: the goals' (default) or --quick's CPU smoke sizes."""
    if quick:
        demos = ["--num", "2", "--batch", "2", "--max-steps", "4", "--camera", "16x12"]
        return dict(paper=("tiny", 2, 512), small=("tiny", 2, 512), repeats=1, demos=demos, preset="tiny",
                    episodes=2, eval_steps=["--max-steps", "4"])
    return dict(paper=("paper", 240, 20000), small=("small", 64, 12288), repeats=5,
                demos=["--num", "50", "--batch", "50"], preset="small", episodes=1000, eval_steps=[])


def run(cmd: list[str], cap: float, env: dict | None = None) -> tuple[int, float, str]:
    """(return code, wall seconds, stdout+stderr) of ``cmd`` run from the repository root, killed after ``cap`` s
    (return code 124)."""
    start = time.perf_counter()
    try:
        done = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, **(env or {})), capture_output=True, text=True,
                              timeout=max(cap, 1.0))
        return done.returncode, time.perf_counter() - start, done.stdout + done.stderr
    except subprocess.TimeoutExpired as err:
        out = (err.stdout or b"").decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
        return 124, time.perf_counter() - start, out


def first_step_s(text: str) -> float | None:
    """The first step's seconds from ``foarjax.train``'s summary table ("first step (s)  12.3 (compilation ...")."""
    found = re.search(r"first step \(s\)\s+([0-9.]+)", text)
    return float(found.group(1)) if found else None


def policy_row(policy: str, size: tuple, repeats: int, samples: int, out: str, cap: float,
               flat: bool = False) -> dict:
    preset, batch, points = size
    code, wall, text = run([sys.executable, "experiments/bench/policy.py", "--policy", policy, "--preset", preset,
                            "--batch", str(batch), "--points", str(points), "--repeats", str(repeats),
                            "--sample-repeats", str(samples), "--sparse-points", "--out", out]
                           + ["--flat-update"] * flat, cap)
    if code != 0 or not os.path.exists(out):
        return {"rc": code, "wall_s": wall, "log_tail": text[-800:]}
    res = json.load(open(out))
    return {"rc": 0, "wall_s": wall, "preset": preset, "batch": batch, "points": points,
            "samples_per_s": res["train"]["samples_per_s"], "step_ms": res["train"]["step_ms"],
            "first_call_s": res["train"]["first_call_s"],
            "sample_ms": (res.get("sample") or {}).get("latency_ms")}


def measure(row: str, args, size: dict, work: str, cap: float, done: dict) -> dict:
    """One row's numbers (a dict with ``rc``; ``skipped`` says why a row did not run)."""
    cache = {"FOARJAX_CACHE_DIR": os.path.join(work, f"cache_{row}")}  # fresh per row
    if row == "anchor":
        if not args.anchor:
            return {"skipped": "no --anchor"}
        code, wall, text = run([sys.executable, os.path.abspath(args.anchor)], cap, env={"BENCH_OUT": work})
        path = os.path.join(work, "torch_anchor.json")
        if code != 0 or not os.path.exists(path):
            return {"rc": code, "wall_s": wall, "log_tail": text[-800:]}
        compiled = [r for r in json.load(open(path))["rows"] if "compile" in r["what"]]
        train = next((r for r in compiled if "train" in r["what"]), {})
        infer = next((r for r in compiled if "inference" in r["what"]), {})
        return {"rc": 0, "wall_s": wall, "samples_per_s": train.get("samples_per_s"), "sample_ms": infer.get("ms")}
    if row == "paper":
        return policy_row("foar", size["paper"], size["repeats"], 20, os.path.join(work, "paper.json"), cap)
    if row in ("small", "flat"):
        out = {}
        for policy in ("foar", "rise"):
            out[policy] = policy_row(policy, size["small"], 2 * size["repeats"], 20 if row == "small" else 0,
                                     os.path.join(work, f"{row}_{policy}.json"), cap / 2, flat=row == "flat")
        if "step_ms" in out["foar"] and "step_ms" in out["rise"]:
            out["foar_over_rise"] = out["foar"]["step_ms"] / out["rise"]["step_ms"]
        out["rc"] = max(out["foar"]["rc"], out["rise"]["rc"])
        return out
    if row == "demos":
        out = {"rc": 0}
        for when in ("cold", "warm"):
            folder = os.path.join(work, f"demos_{when}")
            code, wall, text = run([sys.executable, "-m", "foarjax.demos", "--task", "wipe", *size["demos"], "--out",
                                    folder, "--no-preview", "--quiet"], cap / 2, env=cache)
            summary = os.path.join(folder, "demos_summary.json")
            parts = json.load(open(summary))["parts_s"] if code == 0 and os.path.exists(summary) else {}
            out[when] = {"rc": code, "wall_s": wall, "compile_s": parts.get("compile")}
            out["rc"] = max(out["rc"], code)
        return out
    if row == "compile":
        data = args.data or os.path.join(work, "demos_cold")
        if not os.path.exists(os.path.join(data, "meta.json")):
            return {"skipped": f"no dataset at {data}: pass --data or run the demos row first"}
        out = {"rc": 0}
        for when in ("cold", "warm"):
            run_dir = os.path.join(work, f"run_{when}")
            code, wall, text = run([sys.executable, "-m", "foarjax.train", "--task", "wipe", "--policy", "foar",
                                    "--preset", size["preset"], "--steps", "3", "--data", data, "--out", run_dir,
                                    "--log-every", "1", "--quiet"], cap / 2, env=cache)
            out[when] = {"rc": code, "wall_s": wall, "first_step_s": first_step_s(text)}
            out["rc"] = max(out["rc"], code)
        return out
    if row == "eval1000":
        run_dir = os.path.join(work, "run_cold")
        if not (done.get("compile", {}).get("cold", {}).get("rc") == 0 and os.path.isdir(run_dir)):
            return {"skipped": "needs the compile row's run"}
        folder = os.path.join(work, "eval")
        code, wall, text = run([sys.executable, "-m", "foarjax.rollout", "--ckpt", run_dir, "--episodes",
                                str(size["episodes"]), "--batch", str(size["episodes"]), "--videos", "0",
                                *size["eval_steps"], "--out", folder, "--quiet"], cap, env=cache)
        path = os.path.join(folder, "metrics.json")
        if code != 0 or not os.path.exists(path):
            return {"rc": code, "wall_s": wall, "log_tail": text[-800:]}
        timing = json.load(open(path))["throughput"]
        return {"rc": 0, "wall_s": wall, "episodes": size["episodes"], "compile_s": timing["compile_s"],
                "run_s": timing["run_s"]}
    raise ValueError(f"unknown row {row!r}; known: {', '.join(ROWS)}")


def table(result: dict) -> str:
    """The goals' rows as measured (markdown)."""
    r = result["rows"]
    get = lambda *path: _dig(r, path)
    lines = ["| what | measured |", "|---|---|"]
    add = lambda what, value, fmt: lines.append(f"| {what} | {fmt.format(value) if value is not None else '–'} |")
    add("anchor (PyTorch compiled) train samples/s, batch 240", get("anchor", "samples_per_s"), "{:,.0f}")
    add("paper train samples/s, batch 240", get("paper", "samples_per_s"), "{:,.0f}")
    if get("anchor", "samples_per_s") and get("paper", "samples_per_s"):
        add("paper / anchor, train", get("paper", "samples_per_s") / get("anchor", "samples_per_s"), "{:.2f}×")
    add("paper batch-1 sample (ms)", get("paper", "sample_ms"), "{:.2f}")
    add("anchor batch-1 inference (ms)", get("anchor", "sample_ms"), "{:.2f}")
    add("FoAR small train samples/s", get("small", "foar", "samples_per_s"), "{:,.0f}")
    add("RISE small train samples/s", get("small", "rise", "samples_per_s"), "{:,.0f}")
    add("FoAR / RISE step time, small", get("small", "foar_over_rise"), "{:.2f}")
    add("FoAR small batch-1 sample (ms)", get("small", "foar", "sample_ms"), "{:.2f}")
    add("FoAR small train samples/s, flat layout", get("flat", "foar", "samples_per_s"), "{:,.0f}")
    add("RISE small train samples/s, flat layout", get("flat", "rise", "samples_per_s"), "{:,.0f}")
    add("FoAR / RISE step time, small, flat layout", get("flat", "foar_over_rise"), "{:.2f}")
    add("demos, cold cache (s)", get("demos", "cold", "wall_s"), "{:.1f}")
    add("demos, warm cache (s)", get("demos", "warm", "wall_s"), "{:.1f}")
    add("FoAR first step, cold cache (s)", get("compile", "cold", "first_step_s"), "{:.1f}")
    add("FoAR first step, warm cache (s)", get("compile", "warm", "first_step_s"), "{:.1f}")
    ev = r.get("eval1000", {})
    add(f"{ev.get('episodes', '')} evaluation episodes, compile included (s)",
        ev["compile_s"] + ev["run_s"] if "run_s" in ev else None, "{:.1f}")
    skipped = [f"{k}: {v['skipped']}" for k, v in r.items() if "skipped" in v]
    failed = [f"{k}: rc {v['rc']}" for k, v in r.items() if v.get("rc", 0) != 0]
    notes = [f"skipped: {'; '.join(skipped)}"] * bool(skipped) + [f"failed: {'; '.join(failed)}"] * bool(failed)
    return "\n".join(lines + notes)


def _dig(tree, path):
    for key in path:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {', '.join(ROWS)}")
    parser.add_argument("--anchor", default=None, help="path of the PyTorch anchor script (torch_anchor.py)")
    parser.add_argument("--data", default=None,
                        help="rendered wipe demos for the compile row (default: the demos row's)")
    parser.add_argument("--limit", type=float, default=560.0, help="seconds for all rows together")
    parser.add_argument("--cap-scale", type=float, default=1.0, help="multiplies every row's own time cap")
    parser.add_argument("--quick", action="store_true", help="CPU smoke sizes (tiny preset, 2 demos, 2 episodes)")
    parser.add_argument("--work", default=None, help="folder for the rows' runs and caches (default: a temporary one)")
    parser.add_argument("--out", required=True, help="JSON output path")
    args = parser.parse_args(argv)
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        parser.error(f"--rows: unknown {', '.join(unknown)}; known: {', '.join(ROWS)}")
    if args.anchor and not os.path.isfile(args.anchor):
        parser.error(f"--anchor {args.anchor}: no such file")
    size, start = sizes(args.quick), time.perf_counter()
    work = args.work or tempfile.mkdtemp(prefix="speed_rows_")
    result = {"command": " ".join(sys.argv), "quick": args.quick, "date": time.strftime("%Y-%m-%d"),
              "device": _device(), "rows": {}}
    for row in [r for r in ROWS if r in rows]:
        left = args.limit - (time.perf_counter() - start)
        if left < 10:
            result["rows"][row] = {"skipped": "no time left"}
            continue
        cap = min(left, ROW_CAPS[row] * args.cap_scale)
        result["rows"][row] = measure(row, args, size, work, cap, result["rows"])
        write_json_atomic(args.out, result)
        print(f"[{time.perf_counter() - start:.0f} s] {row}: {json.dumps(result['rows'][row])[:300]}", flush=True)
    write_json_atomic(args.out, result)
    print(table(result))
    return 0 if all(v.get("rc", 0) == 0 for v in result["rows"].values()) else 1


def _device() -> str:
    # in a child process: jax in this one would take the GPU's memory from the rows' processes
    probe = "import jax; d = jax.devices()[0]; print(d.platform + ': ' + d.device_kind)"
    code, _, text = run([sys.executable, "-c", probe], 60)
    return text.strip().splitlines()[-1] if code == 0 and text.strip() else "unknown"


if __name__ == "__main__":
    sys.exit(main())
