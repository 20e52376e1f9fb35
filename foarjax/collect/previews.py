"""Previews of a dataset's first episode: a contact sheet of RGB frames, the F/T trace with the
future-contact labels shaded, and a ``.ply`` point cloud back-projected from depth (camera frame)."""

from __future__ import annotations

import os

from foarjax.common.atomic_io import atomic_target, new_figure, save_figure_atomic


def contact_sheet(path: str, rgb, fps: int, max_frames: int = 12) -> None:
    """PNG grid of up to ``max_frames`` evenly spaced RGB frames (T, H, W, 3) uint8, titled by time."""
    import numpy as np

    frames = np.unique(np.linspace(0, len(rgb) - 1, min(max_frames, len(rgb))).round().astype(int))
    cols = min(4, len(frames))
    rows = -(-len(frames) // cols)
    fig, axes = new_figure(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, t in zip(axes.flat, frames):
        ax.imshow(rgb[t])
        ax.set_title(f"t = {t / fps:.1f} s", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def ft_plot(path: str, episode: dict, fps: int, ft_rate: int) -> None:
    """PNG: force (3 axes + |F|), torque (3 axes + |τ|), progress and phase over time, with the
    future-contact labels shaded as training computes them (default thresholds, ±2 s window, tared)."""
    import numpy as np

    from foarjax.data import frame_ft_indices
    from foarjax.data.pipeline import PipelineConfig, contact_labels

    ft, ft_time = episode["ft"], episode["ft_time"]
    frame_time = np.arange(len(episode["progress"])) / fps
    labels = np.asarray(contact_labels(PipelineConfig(ft_rate=float(ft_rate)), ft,
                                       frame_ft_indices(ft_time, frame_time)))
    fig, axes = new_figure(3, 1, figsize=(9, 7), sharex=True)
    for ax, offset, unit, name in ((axes[0], 0, "N", "F"), (axes[1], 3, "N·m", "τ")):
        for i, axis in enumerate("xyz"):
            ax.plot(ft_time, ft[:, offset + i], lw=0.8, label=f"{name}{axis}")
        ax.plot(ft_time, np.linalg.norm(ft[:, offset:offset + 3], axis=1), "k", lw=1.2, label=f"|{name}|")
        ax.set_ylabel(f"raw {name} ({unit}, sensor frame)")
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[2].plot(frame_time + 1.0 / fps, episode["progress"], label="progress (after each step)")
    axes[2].step(frame_time, episode["phase"] / 3.0, where="post", label="phase / 3")
    axes[2].set_ylabel("progress")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper left", fontsize=7)
    for ax in axes:
        for t in np.flatnonzero(labels):
            ax.axvspan(t / fps, (t + 1) / fps, color="tab:red", alpha=0.12, lw=0)
    axes[0].set_title("first episode; shaded: future-contact label (|F| > 8 N or |τ| > 5 N·m within ±2 s)")
    fig.tight_layout()
    save_figure_atomic(fig, path)


OPEN3D_LIBRARY_HINT = "apt-get install libusb-1.0-0"


def import_open3d():
    """(open3d, "") or (None, why not): not installed, or installed without its system library libusb-1.0,
    which Linux machines without USB support lack (then the reason is one line ending with the fix,
    ``apt-get install libusb-1.0-0``)."""
    try:
        import open3d
    except (OSError, ImportError) as err:
        # a shared library that fails to load: OSError from open3d's loader ("libusb-1.0.so.0: cannot open
        # shared object file"), ImportError from an extension module
        if isinstance(err, OSError) or "shared object" in str(err) or "libusb" in str(err):
            return None, f"open3d cannot load its system library ({err}); install it: {OPEN3D_LIBRARY_HINT}"
        return None, "open3d not importable"
    return open3d, ""


def write_point_cloud_ply(path: str, points, colours) -> str:
    """Write (N, 3) float points (m) with (N, 3) uint8 colours as a ``.ply``; returns the writer used.

    open3d writes it when it can be imported; otherwise an ASCII PLY is written by hand, and the returned
    writer says why (with the one-line fix when open3d's system library is missing).
    """
    import numpy as np

    o3d, why_not = import_open3d()
    with atomic_target(path, ".ply") as tmp:
        if o3d is not None:
            cloud = o3d.geometry.PointCloud()
            cloud.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
            cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, np.float64) / 255.0)
            if not o3d.io.write_point_cloud(tmp, cloud):
                raise OSError(f"open3d could not write {tmp}")
            writer = "open3d"
        else:
            header = ("ply\nformat ascii 1.0\n"
                      f"element vertex {len(points)}\n"
                      "property float x\nproperty float y\nproperty float z\n"
                      "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
            with open(tmp, "w") as f:
                f.write(header)
                for (x, y, z), (r, g, b) in zip(np.asarray(points), np.asarray(colours)):
                    f.write(f"{x:.5f} {y:.5f} {z:.5f} {r} {g} {b}\n")
            writer = f"ascii ({why_not})"
    return writer


def write_previews(directory: str) -> dict:
    """Previews of the dataset's first episode into ``<directory>/preview/``; returns name -> path."""
    import numpy as np

    from foarjax.data import open_dataset
    from foarjax.common.camera import depth_to_points

    dataset = open_dataset(directory)
    episode = dataset.episode(0)
    fps, ft_rate = dataset.meta["fps"], dataset.meta["ft_rate"]
    out_dir = os.path.join(directory, "preview")
    os.makedirs(out_dir, exist_ok=True)
    paths = {"ft": os.path.join(out_dir, "episode0_ft.png")}
    ft_plot(paths["ft"], episode, fps, ft_rate)
    if "rgb" in episode:
        paths["frames"] = os.path.join(out_dir, "episode0_frames.png")
        contact_sheet(paths["frames"], episode["rgb"], fps)
        middle = len(episode["rgb"]) // 2
        depth_m = episode["depth"][middle].astype(np.float32) / 1000.0
        points, valid = depth_to_points(depth_m, episode["intrinsics"])
        points, valid = np.asarray(points), np.asarray(valid)
        paths["cloud"] = os.path.join(out_dir, f"episode0_step{middle}_cloud_camera_frame.ply")
        writer = write_point_cloud_ply(paths["cloud"], points[valid], episode["rgb"][middle].reshape(-1, 3)[valid])
        paths["cloud_written_by"] = writer
    return paths
