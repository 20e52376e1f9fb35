"""Evaluation reports: episode videos, the φ / force / action plot, the printed summary table.

Videos are mp4 (H.264 through imageio's bundled ffmpeg, ``imageio-ffmpeg``); where that plugin is
missing the frames are written as an animated GIF instead and the returned path says so. Files are
written to a temporary name in the target folder and moved into place with one ``os.replace``.
"""

from __future__ import annotations

import os

import numpy as np

from foarjax.common.atomic_io import atomic_target, new_figure, save_figure_atomic
from foarjax.common.checks import check_array


def _upscale(frames: np.ndarray, min_height: int) -> np.ndarray:
    # Nearest-neighbour blow-up so a 96-pixel render stays sharp and meets the codec's macroblock size.
    factor = max(1, -(-min_height // frames.shape[1]))
    frames = frames.repeat(factor, axis=1).repeat(factor, axis=2)
    pad_h, pad_w = (-frames.shape[1]) % 16, (-frames.shape[2]) % 16
    return np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))


def write_video(path: str, frames, fps: float, *, min_height: int = 240) -> str:
    """Write (F, H, W, 3) uint8 frames to ``path`` (.mp4); returns the path written, which ends in .gif
    when the ffmpeg plugin is unavailable."""
    frames = np.asarray(frames)
    check_array("frames", frames, (None, None, None, 3), dtype_kind="u")
    if frames.shape[0] == 0:
        raise ValueError("frames: no frames to write")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    import imageio.v2 as imageio

    frames = _upscale(frames.astype(np.uint8), min_height)
    try:
        import imageio_ffmpeg  # noqa: F401  (the mp4 writer's backend)
    except ImportError:
        path = os.path.splitext(path)[0] + ".gif"
        with atomic_target(path, ".gif") as tmp:
            imageio.mimsave(tmp, list(frames), duration=1.0 / fps, loop=0)
    else:
        with atomic_target(path, ".mp4") as tmp:
            with imageio.get_writer(tmp, fps=fps, codec="libx264", format="FFMPEG", macro_block_size=16,
                                    ffmpeg_log_level="error") as writer:
                for frame in frames:
                    writer.append_data(frame)
    return path


def plot_episode(path: str, trajectory: dict, episode: int, *, phi_threshold: float, force_threshold: float,
                 torque_threshold: float, control_dt: float = 0.1, title: str = "") -> str:
    """PNG of one episode over time: φ (used and predicted) with δ_φ, |F| with δ_f, |τ| with δ_τ, the
    executed target (world xyz m and width) and the task progress; inference steps marked."""
    steps = np.asarray(trajectory["phi"]).shape[1]
    if not 0 <= episode < np.asarray(trajectory["phi"]).shape[0]:
        raise ValueError(f"episode {episode} out of range (have {np.asarray(trajectory['phi']).shape[0]})")
    time_s = np.arange(steps) * control_dt
    get = lambda name: np.asarray(trajectory[name])[episode]
    fig, axes = new_figure(5, 1, figsize=(9, 11), sharex=True)
    inferred = np.asarray(trajectory["inferred"])
    for ax in axes:
        for t in time_s[inferred]:
            ax.axvline(t, color="0.9", lw=0.8, zorder=0)
    axes[0].plot(time_s, get("phi"), label="φ used")
    axes[0].plot(time_s, get("phi_pred"), "--", label="φ predicted")
    axes[0].axhline(phi_threshold, color="r", ls=":", label=f"δ_φ = {phi_threshold}")
    shifted = get("shifted") & inferred
    axes[0].plot(time_s[shifted], np.full(shifted.sum(), 1.02), "v", color="k", ms=4, label="shifted by ε")
    axes[0].set_ylim(-0.05, 1.08)
    axes[0].set_ylabel("φ")
    axes[1].plot(time_s, get("force_norm"))
    axes[1].axhline(force_threshold, color="r", ls=":", label=f"δ_f = {force_threshold} N")
    axes[1].set_ylabel("|F| (N, tared)")
    axes[2].plot(time_s, get("torque_norm"))
    axes[2].axhline(torque_threshold, color="r", ls=":", label=f"δ_τ = {torque_threshold} N·m")
    axes[2].set_ylabel("|τ| (N·m, tared)")
    action = get("action")
    for i, axis in enumerate("xyz"):
        axes[3].plot(time_s, action[:, i], label=f"target {axis} (m)")
    axes[3].plot(time_s, action[:, 9], label="width (m)")
    axes[3].set_ylabel("executed target")
    axes[4].plot(time_s, get("progress"))
    axes[4].set_ylabel("progress")
    axes[4].set_xlabel("time (s); grey lines: inference steps")
    for ax in axes[:4]:
        ax.legend(loc="upper right", fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure_atomic(fig, path, dpi=100)


def format_table(summary: dict, timing: dict | None = None) -> str:
    """Fixed-width table of ``foarjax.evaluation.stats.summarize_metrics`` output (+ throughput lines)."""
    rows = [("metric", "mean", "95 % CI", "n", "method")]
    for name, s in summary.items():
        rows.append((name, f"{s['mean']:.3f}", f"[{s['ci_low']:.3f}, {s['ci_high']:.3f}]", str(s["n"]), s["method"]))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    if timing:
        lines.append("")
        lines.append(f"compile {timing['compile_s']:.1f} s, run {timing['run_s']:.1f} s, "
                     f"{timing['episodes_per_s']:.3f} episodes/s, {timing['control_steps_per_s']:.1f} control steps/s "
                     f"(batch {timing['batch']} x {timing['batches']})")
    return "\n".join(lines)
