"""The ledger of a training run that spans machines: one row per segment (where it ran, which steps, how
many samples, the loss it reached, the score of its newest checkpoint), kept in ``<run>/ledger.jsonl`` so
that it travels with the run's state (experiments/gpu_job.sh, stage ``continue``).

    python experiments/run_ledger.py step runs/wipe-foar-compact          # newest checkpoint's step (0: none)
    python experiments/run_ledger.py append runs/wipe-foar-compact --from-step 0 --wall 540 \
        --device results/device.txt --eval runs/wipe-foar-compact/eval-4000/metrics.json
    python experiments/run_ledger.py table runs/wipe-foar-compact [--out ledger.md]

A row: segment (1-based), card, date (UTC, when appended), from_step, to_step, samples (this segment's
optimizer steps x the run's batch), samples_total, wall_s (the segment, evaluation included), loss (the
last logged training loss at or before to_step), and from the evaluation: episodes, seed, score with its
95 % interval.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from foarjax.common.atomic_io import write_text_atomic  # noqa: E402
from foarjax.runs.artifacts import run_paths  # noqa: E402
from foarjax.runs.checkpoint import list_checkpoints  # noqa: E402
from foarjax.training.report import read_metrics  # noqa: E402

LEDGER_FILE = "ledger.jsonl"


def newest_step(run_dir: str) -> int:
    """The newest checkpoint's step, 0 when the run or its checkpoints do not exist yet."""
    folder = run_paths(run_dir).checkpoints
    found = list_checkpoints(folder) if os.path.isdir(folder) else []
    return max((step for step, _ in found), default=0)


def card_name(device_file: str | None) -> str:
    """The card named in a job's device.txt (nvidia-smi's first line), else the host CPU's core count."""
    if device_file and os.path.isfile(device_file):
        with open(device_file) as f:
            first = f.readline().strip()
        if first and not first.startswith("jax "):
            return first
    return f"CPU ({os.cpu_count()} cores)"


def read_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, LEDGER_FILE)
    return read_metrics(path) if os.path.isfile(path) else []


def last_loss(run_dir: str, to_step: int) -> float | None:
    path = run_paths(run_dir).metrics
    if not os.path.isfile(path):
        return None
    logged = [r["loss"] for r in read_metrics(path) if "loss" in r and r.get("step", 0) <= to_step]
    return logged[-1] if logged else None


def segment_row(run_dir: str, from_step: int, wall_s: float, device_file: str | None = None,
                eval_metrics: str | None = None) -> dict:
    """The ledger row of the segment that took the run from ``from_step`` to its newest checkpoint."""
    with open(run_paths(run_dir).config) as f:
        batch = int(json.load(f)["train"]["batch_size"])
    to_step = newest_step(run_dir)
    if to_step < from_step:
        raise ValueError(f"{run_dir}: newest checkpoint {to_step} is older than the segment's start {from_step}")
    row = {"segment": len(read_rows(run_dir)) + 1, "card": card_name(device_file),
           "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
           "from_step": from_step, "to_step": to_step, "samples": (to_step - from_step) * batch,
           "samples_total": to_step * batch, "wall_s": round(float(wall_s), 1), "loss": last_loss(run_dir, to_step)}
    if eval_metrics and os.path.isfile(eval_metrics):
        with open(eval_metrics) as f:
            m = json.load(f)
        if m.get("train_step") != to_step:
            raise ValueError(f"{eval_metrics} evaluates step {m.get('train_step')}, not the newest checkpoint "
                             f"{to_step}: evaluate the newest checkpoint before appending the segment")
        score = m["aggregate"]["score"]
        row.update(episodes=score["n"], seed=m["eval_config"].get("seed"),
                   score=score["mean"], score_ci=[score["ci_low"], score["ci_high"]])
    return row


def append(run_dir: str, row: dict) -> None:
    """Add ``row`` to the run's ledger (rewritten atomically, so a cut job never leaves half a line)."""
    rows = read_rows(run_dir) + [row]
    write_text_atomic(os.path.join(run_dir, LEDGER_FILE), "".join(json.dumps(r) + "\n" for r in rows))


def table(run_dir: str) -> str:
    """The ledger as a markdown table."""
    lines = ["| segment | card | date (UTC) | steps | samples (total) | wall | loss | score (95 % CI) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in read_rows(run_dir):
        loss = "–" if r.get("loss") is None else f"{r['loss']:.4f}"
        score = "–"
        if "score" in r:
            score = f"{r['score']:.3f} [{r['score_ci'][0]:.3f}, {r['score_ci'][1]:.3f}] ({r['episodes']} ep.)"
        lines.append(f"| {r['segment']} | {r['card']} | {r['date']} | {r['from_step']}–{r['to_step']} | "
                     f"{r['samples']:,} ({r['samples_total']:,}) | {r['wall_s']:.0f} s | {loss} | {score} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("step", help="print the newest checkpoint's step (0: none)").add_argument("run")
    p_append = sub.add_parser("append", help="add the segment that ended at the newest checkpoint")
    p_append.add_argument("run")
    p_append.add_argument("--from-step", type=int, required=True, help="the step the segment started from")
    p_append.add_argument("--wall", type=float, required=True, help="the segment's seconds")
    p_append.add_argument("--device", help="the job's device.txt (the card's name)")
    p_append.add_argument("--eval", help="metrics.json of the newest checkpoint's evaluation")
    p_table = sub.add_parser("table", help="print the ledger as a markdown table")
    p_table.add_argument("run")
    p_table.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    try:
        if args.command == "step":
            print(newest_step(args.run))
        elif args.command == "append":
            row = segment_row(args.run, args.from_step, args.wall, args.device, args.eval)
            append(args.run, row)
            print(json.dumps(row))
        else:
            text = table(args.run)
            if args.out:
                write_text_atomic(args.out, text)
            print(text, end="")
    except (OSError, ValueError, KeyError) as e:
        print(f"run_ledger: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
