"""What the state's coarse progress shows a `wipe` policy where the expert decides whether to wipe its last row.

    python experiments/progress_cue.py --data data/wipe-state-ft-cn2 data/wipe-state-ft-cn2-rows --out cue.json

The F/T expert ends the wipe as soon as no ink is left (docs/decisions/data.md), so it goes on to its last
row only where ink remains there after the row before. Per demonstration: whether it wipes the last row (a
contact-work step, phase 1, with the TCP in that row, binned as experiments/wipe_anatomy.py bins them), and
the cue: the mean of the coarse-progress entries whose blocks reach into the last row (board y above
``row_spacing / 2``), at the last contact-work step in the row before. A cue a policy can act on separates
the two groups by a wide margin; one whose smallest nonzero value is a cell in eighty does not. Prints a table per
dataset and writes JSON (atomically).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))
from wipe_anatomy import row_of  # noqa: E402


def last_row_blocks(blocks: tuple[int, int], ink_half_y: float, spacing: float, rows: int) -> np.ndarray:
    """(bx * by,) bool, row-major as ``pool_cells``: the progress blocks whose y-range (board frame, the ink
    area's ``ink_half_y`` either side of the centre line split into ``by`` bands) reaches into the last of
    ``rows`` rows, above its lower edge ``(rows - 2) / 2 * spacing`` (spacing / 2 for three rows)."""
    bx, by = blocks
    upper = -ink_half_y + (np.arange(by) + 1) * 2 * ink_half_y / by
    return np.tile(upper > (rows - 2) / 2 * spacing + 1e-9, bx)


def cue_per_demo(phase: np.ndarray, ends: np.ndarray, board_xyz: np.ndarray, progress: np.ndarray,
                 mask: np.ndarray, rows: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(wipes_last (E,) bool, cue (E,) float, NaN where the demo has no contact step in the row before the
    last). ``phase`` (N,) per step, ``ends`` (E,) the episodes' end indices, ``board_xyz`` (N, 3) the TCP in
    the board frame, ``progress`` (N, K) the coarse progress, ``mask`` (K,) its entries in the last row."""
    wipes, cue = [], []
    start = 0
    for end in ends:
        contact = phase[start:end] == 1
        row = row_of(board_xyz[start:end, 1], rows, spacing)
        wipes.append(bool(np.any(contact & (row == rows - 1))))
        before = np.flatnonzero(contact & (row == rows - 2))
        cue.append(float(progress[start + before[-1], mask].mean()) if before.size else np.nan)
        start = end
    return np.asarray(wipes), np.asarray(cue)


def summarize(wipes: np.ndarray, cue: np.ndarray) -> dict:
    groups = {}
    for name, sel in (("wipes_last_row", wipes), ("skips_last_row", ~wipes)):
        values = cue[sel & np.isfinite(cue)]
        groups[name] = {"demos": int(sel.sum()), "measured": int(values.size),
                        "cue_zero": int(np.sum(values == 0.0)),
                        "cue_smallest_nonzero": float(np.min(values[values > 0])) if np.any(values > 0) else None,
                        "cue_min_median_max": [float(np.min(values)), float(np.median(values)), float(np.max(values))]
                        if values.size else None}
    return groups


def _span(group: dict) -> str:
    values = group["cue_min_median_max"]
    return "–" if values is None else " / ".join(f"{v:.3f}" for v in values)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="+", required=True, help="wipe datasets with state observations")
    parser.add_argument("--out", default="progress_cue.json")
    args = parser.parse_args(argv)

    from foarjax.common.atomic_io import write_json_atomic
    from foarjax.data import open_dataset
    from foarjax.data.augment import state_part
    from foarjax.sim.experts.wipe import ExpertConfig
    from foarjax.training.configs import RunConfig, dataset_task

    expert = ExpertConfig()
    rows, spacing = expert.rows, float(np.mean(expert.row_spacing))
    result = {"rows": rows, "row_spacing_m": spacing, "datasets": {}}
    for path in args.data:
        try:
            dataset = open_dataset(path)
        except (ValueError, OSError) as err:
            print(f"error: {path}: {err}", file=sys.stderr)
            return 2
        if dataset.task not in ("wipe", "wipe_general") or "state" not in dataset.fields:
            print(f"error: {path} is not a wipe dataset with state observations", file=sys.stderr)
            return 2
        task = dataset_task(RunConfig(task=dataset.task, data_dir=path), dataset.meta)
        layout, cfg = task.state_layout(), task.cfg
        state = np.asarray(dataset["state"])
        mask = last_row_blocks(tuple(cfg.progress_blocks), cfg.ink_half_extent[1], spacing, rows)
        wipes, cue = cue_per_demo(np.asarray(dataset["phase"]), np.asarray(dataset["episode_ends"]),
                                  np.asarray(state_part(state, layout, "tcp_in_objects"))[:, :3],
                                  np.asarray(state_part(state, layout, "coarse_progress")), mask, rows, spacing)
        result["datasets"][path] = dict(summarize(wipes, cue), progress_blocks=list(cfg.progress_blocks),
                                        progress_pool=cfg.progress_pool, entries_in_last_row=int(mask.sum()))
    print("| dataset | progress | demos wiping / skipping the last row | cue where they wipe it: min / median / max "
          "(zero) | smallest nonzero | where they skip it: min / median / max |")
    print("|---|---|---|---|---|---|")
    for path, r in result["datasets"].items():
        on, off = r["wipes_last_row"], r["skips_last_row"]
        small = "–" if on["cue_smallest_nonzero"] is None else f"{on['cue_smallest_nonzero']:.3f}"
        print(f"| {path} | {tuple(r['progress_blocks'])} {r['progress_pool']} | {on['demos']} / {off['demos']} | "
              f"{_span(on)} ({on['cue_zero']}) | {small} | {_span(off)} |")
    write_json_atomic(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
