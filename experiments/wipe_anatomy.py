"""Where a `wipe` policy's episodes go wrong, step by step: where its protective stops trip (before the grasp,
on the board, or putting the eraser down on the table), how far below the TCP the target was as they tripped,
how its wiping covers the expert's rows, and where the TCP was when it first commanded the fingers closed,
against the demonstrations it learned from.

    python experiments/wipe_anatomy.py --ckpt runs/wipe-foar-state-ft --data data/wipe-state-ft \
        --episodes 64 --reactive off --out anatomy.json

The episodes are those of `python -m foarjax.rollout --episodes E --seed S` (the same keys, the same
evaluation code). Contact steps are control steps whose tared wrist force exceeds --contact-force N with the
TCP over the board's footprint; their TCP positions, in the board's frame, are binned into the expert's rows
(``rows`` rows ``row_spacing`` apart across the board: y < -s/2, |y| <= s/2, y > s/2 for three). The
demonstrations are measured the same way (their state's TCP and board pose, their F/T less its first sample).
The close: the first control step whose commanded width is below the handle's width; the TCP's height
above the table then (the eraser rests on it, so that is its height above the pad's bottom), the commanded
target's height, and how far the TCP still descends in the next second (``close_moments``), for the
episodes that lifted the eraser and those that did not.
Prints markdown tables and writes everything as JSON (atomically).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
from policy_episodes import add_eval_arguments, run_episodes  # noqa: E402

STOP_PLACES = ("no_stop", "before_grasp", "on_board", "put_down")


def board_frame(points: np.ndarray, board_pos: np.ndarray, board_rot: np.ndarray) -> np.ndarray:
    """(..., 3) world points in the board's frame: R^T (p - c), with ``board_pos`` (..., 3) and ``board_rot``
    (..., 3, 3) broadcast against them."""
    return np.einsum("...ji,...j->...i", board_rot, points - board_pos)


def over_board(xy: np.ndarray, half_size, margin: float) -> np.ndarray:
    """(...) bool: board-frame ``xy`` (..., 2) within the board's half sizes plus ``margin`` (m)."""
    return (np.abs(xy[..., 0]) <= half_size[0] + margin) & (np.abs(xy[..., 1]) <= half_size[1] + margin)


def stop_places(stop: np.ndarray, lifted: np.ndarray, on_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per episode, the index into STOP_PLACES of where its protective stop tripped and the step it latched
    (-1 without a stop). ``stop`` (E, T) 0/1 latched per step, ``lifted`` (E,) the eraser was ever lifted (a
    stop before the lift keeps it from lifting), ``on_board`` (E, T) the TCP over the board."""
    stopped = stop[:, -1] > 0.5
    step = np.where(stopped, np.argmax(stop > 0.5, axis=1), -1)
    at = on_board[np.arange(stop.shape[0]), np.maximum(step, 0)]
    place = np.select([~stopped, ~lifted, at], [0, 1, 2], default=3)
    return place, step


def row_of(y: np.ndarray, rows: int, spacing: float) -> np.ndarray:
    """(...) int: the expert's row (0 = the first, at -y) nearest each board-frame ``y`` (...): row centres
    ``spacing`` apart, symmetric about the board's centre line, so the edges lie half-way between."""
    centres = (np.arange(rows) - (rows - 1) / 2) * spacing
    return np.argmin(np.abs(np.asarray(y)[..., None] - centres), axis=-1)


def row_shares(y: np.ndarray, contact: np.ndarray, rows: int, spacing: float) -> np.ndarray:
    """(E, rows) share of each episode's contact steps whose board-frame ``y`` (E, T) falls in each of the
    expert's rows (centres ``spacing`` apart, symmetric about the board's centre line, edges half-way
    between); NaN for an episode without a contact step."""
    band = row_of(y, rows, spacing)
    counts = np.stack([np.sum(contact & (band == r), axis=1) for r in range(rows)], axis=1).astype(np.float64)
    total = counts.sum(axis=1, keepdims=True)
    return np.where(total > 0, counts / np.maximum(total, 1), np.nan)


def close_moments(width: np.ndarray, tcp_z: np.ndarray, target_z: np.ndarray | None, handle_width: float,
                  window: int = 10) -> dict:
    """Per episode, at the first step whose commanded ``width`` (E, T) is below ``handle_width`` (m): ``step``
    (-1 if it never closes), ``tcp_z`` and ``target_z`` (m, NaN without a close or without targets) and
    ``descent`` (m): how far the TCP (``tcp_z`` (E, T)) goes below its height then within ``window`` steps."""
    closing = np.asarray(width) < handle_width
    closed = closing.any(axis=1)
    step = np.where(closed, np.argmax(closing, axis=1), -1)
    rows = np.arange(closing.shape[0])
    at = np.maximum(step, 0)
    z = np.asarray(tcp_z, np.float64)
    ahead = np.stack([z[rows, np.minimum(at + k, z.shape[1] - 1)] for k in range(window + 1)], axis=1)
    nan = np.full(closing.shape[0], np.nan)
    return {"step": step, "tcp_z": np.where(closed, z[rows, at], nan),
            "target_z": nan if target_z is None else np.where(closed, np.asarray(target_z)[rows, at], nan),
            "descent": np.where(closed, z[rows, at] - np.nanmin(ahead, axis=1), nan)}


def reach_at_close(step: np.ndarray, tcp_pos: np.ndarray, tcp_rot: np.ndarray, tool_pos: np.ndarray,
                   tool_rot: np.ndarray) -> dict:
    """Where the fingers were on the handle at the first close (``step`` (E,), -1: none, NaN results): the TCP's
    offset from the tool's reset origin in the tool's frame, ``along`` its x (the handle's length) and
    ``across`` its y (m), and ``yaw_error`` (deg, 0-90): the angle between the fingers' axis (the TCP frame's
    y, from ``tcp_rot`` (E, T, 3, 3)) and the handle's across axis, both projected on the table.
    ``tcp_pos`` (E, T, 3); ``tool_pos`` (E, 3), ``tool_rot`` (E, 3, 3) the tool's pose at reset."""
    rows, at = np.arange(len(step)), np.maximum(step, 0)
    local = np.einsum("eji,ej->ei", tool_rot, tcp_pos[rows, at] - tool_pos)
    fingers, across = tcp_rot[rows, at][:, :2, 1], tool_rot[:, :2, 1]
    cos = np.abs(np.sum(fingers * across, -1)) / np.maximum(
        np.linalg.norm(fingers, axis=-1) * np.linalg.norm(across, axis=-1), 1e-12)
    closed = step >= 0
    nan = np.full(len(step), np.nan)
    return {"along": np.where(closed, local[:, 0], nan), "across": np.where(closed, local[:, 1], nan),
            "yaw_error": np.where(closed, np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), nan)}


def close_summary(moments: dict, select: np.ndarray) -> dict:
    """Episodes, and the medians of ``close_moments`` (mm) and of ``reach_at_close`` (|along|, |across| mm,
    yaw error deg) where ``moments`` holds them, over the selected episodes that closed."""
    sel = np.asarray(select) & (moments["step"] >= 0)

    def med(key, scale=1e3, fold=False):
        if key not in moments or not sel.any() or not np.isfinite(moments[key][sel]).any():
            return None
        values = np.abs(moments[key][sel]) if fold else moments[key][sel]
        return float(np.nanmedian(values) * scale)
    return {"episodes": int(sel.sum()), "tcp_mm": med("tcp_z"), "target_mm": med("target_z"),
            "descent_mm": med("descent"), "along_mm": med("along", fold=True),
            "across_mm": med("across", fold=True), "yaw_error_deg": med("yaw_error", 1.0)}


def contact_extent(x: np.ndarray, contact: np.ndarray, low: float = 5, high: float = 95) -> tuple[float, float]:
    """(low, high) percentiles (mm) of the board-frame ``x`` over all contact steps (the strokes' reach)."""
    values = x[contact] * 1e3
    return (float(np.percentile(values, low)), float(np.percentile(values, high))) if values.size else (np.nan, np.nan)


def summarize(xyz_board: np.ndarray, force: np.ndarray, args, half_size, rows: int, spacing: float) -> dict:
    """Row shares and stroke reach of one set of episodes (policy or demos): ``xyz_board`` (E, T, 3) TCP in
    the board frame, ``force`` (E, T) tared wrist force (N); padded steps carry NaN positions."""
    finite = np.all(np.isfinite(xyz_board), axis=-1)
    contact = finite & (force > args.contact_force) & over_board(np.nan_to_num(xyz_board[..., :2]), half_size, 0.0)
    shares = row_shares(np.nan_to_num(xyz_board[..., 1]), contact, rows, spacing)
    x_low, x_high = contact_extent(xyz_board[..., 0], contact)
    return {"episodes": int(xyz_board.shape[0]), "episodes_in_contact": int(np.sum(contact.any(axis=1))),
            "contact_steps_median": float(np.median(contact.sum(axis=1))),
            "row_share_median": np.nanmedian(shares, axis=0).tolist() if np.isfinite(shares).any() else None,
            "row_share": shares.tolist(), "x_mm_p5_p95": [x_low, x_high]}


def demo_tracks(dataset, layout, rot6d_to_matrix) -> tuple[np.ndarray, np.ndarray]:
    """The demonstrations' TCP in the board frame (E, T_max, 3), NaN-padded, and tared force (E, T_max);
    ``layout``: the task's ``state_layout()``."""
    from foarjax.data.augment import state_part

    state = np.asarray(dataset["state"])
    ends = np.asarray(dataset["episode_ends"])
    ft, ft_ends = np.asarray(dataset["ft"]), np.asarray(dataset["ft_episode_ends"])
    per_step = ft.shape[0] // state.shape[0]
    lengths = np.diff(np.concatenate([[0], ends]))
    xyz = np.full((len(ends), lengths.max(), 3), np.nan)
    force = np.zeros((len(ends), lengths.max()))
    start, ft_start = 0, 0
    for e, (end, ft_end) in enumerate(zip(ends, ft_ends)):
        s = state[start:end]
        rot = np.asarray(rot6d_to_matrix(state_part(s, layout, "object_rot6d")[:, :6]))
        xyz[e, :end - start] = board_frame(state_part(s, layout, "tcp_pos"), state_part(s, layout, "object_pos")[:, :3],
                                           rot)
        samples = ft[ft_start:ft_end]
        newest = samples[per_step - 1::per_step, :3]  # the last sample of each control step
        force[e, :end - start] = np.linalg.norm(newest - samples[0, :3], axis=-1)[:end - start]
        start, ft_start = end, ft_end
    return xyz, force


def demo_widths(dataset, layout) -> tuple[np.ndarray, np.ndarray]:
    """The demonstrations' commanded width (E, T_max) and TCP height (E, T_max), padded with the last step."""
    from foarjax.data.augment import state_part

    ends = np.asarray(dataset["episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    width_all = np.asarray(dataset["action"])[:, 9]
    z_all = state_part(np.asarray(dataset["state"]), layout, "tcp_pos")[:, 2]
    t_max = int((ends - starts).max())
    pick = np.minimum(starts[:, None] + np.arange(t_max), ends[:, None] - 1)
    return width_all[pick], z_all[pick]


def _num(value) -> str:
    return "–" if value is None else f"{value:.3f}"


def _mm(value) -> str:
    return "–" if value is None else f"{value:.1f}"


def format_tables(result: dict) -> str:
    pol, places = result["policy"], result["stops"]
    lines = [f"### {result['meta']['ckpt']} (step {result['meta']['step']}), {pol['episodes']} episodes", "",
             "| where the protective stop tripped | episodes | erased fraction, mean | target below TCP at the stop (mm), median |",
             "|---|---|---|---|"]
    for name in STOP_PLACES:
        row = places[name]
        depth = "–" if row["target_below_tcp_mm_median"] is None else f"{row['target_below_tcp_mm_median']:.1f}"
        lines.append(f"| {name} | {row['episodes']} | {_num(row['erased_fraction_mean'])} | {depth} |")
    lines += ["", "| contact steps | episodes in contact | steps, median | share in each row, median | x reach, p5–p95 (mm) |",
              "|---|---|---|---|---|"]
    for who in ("policy", "demos"):
        r = result.get(who)
        if r:
            shares = " / ".join(f"{v:.2f}" for v in r["row_share_median"]) if r["row_share_median"] else "–"
            lines.append(f"| {who} | {r['episodes_in_contact']} of {r['episodes']} | {r['contact_steps_median']:.0f} | "
                         f"{shares} | {r['x_mm_p5_p95'][0]:.0f} to {r['x_mm_p5_p95'][1]:.0f} |")
    if result.get("close"):
        lines += ["", "| first close command, medians | episodes | TCP above the table (mm) | target (mm) | "
                  "TCP descent in the next second (mm) | TCP off the tool's origin: along / across the handle (mm) | "
                  "fingers' yaw error (deg) |", "|---|---|---|---|---|---|---|"]
        for who, row in result["close"].items():
            lines.append(f"| {who} | {row['episodes']} | {_mm(row['tcp_mm'])} | {_mm(row['target_mm'])} | "
                         f"{_mm(row.get('descent_mm'))} | {_mm(row.get('along_mm'))} / {_mm(row.get('across_mm'))} | "
                         f"{_mm(row.get('yaw_error_deg'))} |")
    low = result["last_row"]
    lines += ["", f"episodes whose last row holds < 10 % of their contact steps: {low['episodes']} "
              f"(erased {_num(low['erased_fraction_mean'])}), the others: {low['others']} (erased {_num(low['others_erased_mean'])})"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_eval_arguments(parser, "wipe")
    parser.add_argument("--data", default=None, help="the demonstrations to compare with (state observations)")
    parser.add_argument("--contact-force", type=float, default=4.0, help="N, tared wrist force of a contact step")
    parser.add_argument("--out", default="anatomy.json")
    args = parser.parse_args(argv)

    from foarjax.common.atomic_io import write_json_atomic
    from foarjax.common.geometry import rotation_6d_to_matrix
    from foarjax.data import open_dataset
    from foarjax.data.augment import state_part
    from foarjax.sim.experts.wipe import ExpertConfig

    run = run_episodes(args, "wipe")
    if run is None:
        return 2
    trained, task, cfg, traj, metrics = (run[k] for k in ("trained", "task", "cfg", "trajectory", "metrics"))
    # the boards of the evaluated episodes, from their reset states
    raw, layout = run["reset_state"], run["layout"]
    board_pos = state_part(raw, layout, "object_pos")[:, None, :3]
    board_rot = np.asarray(rotation_6d_to_matrix(state_part(raw, layout, "object_rot6d")[:, :6]))[:, None]
    xyz = board_frame(np.asarray(traj["tcp_pos"]), board_pos, board_rot)
    half = task.cfg.board_half_size
    on_board = over_board(xyz[..., :2], half, 0.02)
    lifted = np.asarray(metrics["asr_grasp"]) > 0.5
    place, step = stop_places(np.asarray(traj["protective_stop"]), lifted, on_board)
    target_z, tcp_z = np.asarray(traj["action"])[..., 2], np.asarray(traj["tcp_pos"])[..., 2]
    erased = np.asarray(metrics["erased_fraction"])
    stops = {}
    for i, name in enumerate(STOP_PLACES):
        sel = place == i
        depth = (tcp_z - target_z)[sel, np.maximum(step[sel], 0)] * 1e3 if i else np.zeros(0)
        stops[name] = {"episodes": int(sel.sum()), "erased_fraction_mean": float(erased[sel].mean()) if sel.any() else None,
                       "target_below_tcp_mm_median": float(np.median(depth)) if depth.size else None,
                       "stop_steps": step[sel].tolist()}
    expert = ExpertConfig()
    rows, spacing = expert.rows, float(np.mean(expert.row_spacing))
    policy = summarize(xyz, np.asarray(traj["force_norm"]), args, half, rows, spacing)
    last = np.array([r[-1] if r is not None and np.isfinite(r[-1]) else np.nan for r in
                     np.asarray(policy["row_share"], np.float64)])
    few = np.isfinite(last) & (last < 0.1)
    rest = np.isfinite(last) & ~few
    result = {"meta": {"ckpt": args.ckpt, "step": trained.step, "episodes": args.episodes, "seed": args.seed,
                       "reactive": args.reactive, "inference_every": cfg.reactive.inference_every,
                       "ensemble": cfg.reactive.ensemble.mode, "ensemble_k": cfg.reactive.ensemble.k, "contact_k": cfg.reactive.contact_k, "epsilon_m": cfg.reactive.epsilon, "contact_force_N": args.contact_force,
                       "rows": rows, "row_spacing_m": spacing},
              "aggregate": {k: float(np.mean(v)) for k, v in metrics.items()},
              "stops": stops, "policy": policy,
              "last_row": {"episodes": int(few.sum()), "erased_fraction_mean": float(erased[few].mean()) if few.any() else None,
                           "others": int(rest.sum()), "others_erased_mean": float(erased[rest].mean()) if rest.any() else None}}
    moments = close_moments(np.asarray(traj["action"])[..., 9], tcp_z, target_z, task.handle_width)
    tool_rot = np.asarray(rotation_6d_to_matrix(state_part(raw, layout, "tool_rot6d_at_reset")))
    target_rot = np.asarray(rotation_6d_to_matrix(np.asarray(traj["action"])[..., 3:9]))
    moments.update(reach_at_close(moments["step"], np.asarray(traj["tcp_pos"]), target_rot,
                                  state_part(raw, layout, "tool_pos_at_reset"), tool_rot))
    result["close"] = {"policy, lifted": close_summary(moments, lifted),
                       "policy, not lifted": close_summary(moments, ~lifted)}
    if args.data:
        dataset = open_dataset(args.data, expected_task="wipe")
        demo_xyz, demo_force = demo_tracks(dataset, layout, rotation_6d_to_matrix)
        result["demos"] = summarize(demo_xyz, demo_force, args, half, rows, spacing)
        result["meta"]["data"] = args.data
        width, z = demo_widths(dataset, layout)
        result["close"]["demos"] = close_summary(close_moments(width, z, None, task.handle_width),
                                                 np.ones(len(width), bool))
    print(format_tables(result))
    write_json_atomic(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
