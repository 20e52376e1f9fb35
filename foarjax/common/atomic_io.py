"""Atomic file output: write under a temporary name in the target folder, then one ``os.replace``.

A crash or interrupt therefore never leaves a half-written file under the final name. Text and JSON
(``write_text_atomic``, ``write_json_atomic``), figures (``save_figure_atomic``), and any file a library
writes by path (``atomic_target``: videos, point clouds); ``new_figure`` makes figures for them without pyplot. Also ``folder_bytes``, the size of what was written.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Any, Iterator


def _temp_path(path: str, suffix: str) -> tuple[int, str]:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    return tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=suffix, dir=folder)


def _publish(tmp: str, path: str) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
    os.replace(tmp, path)


def write_text_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically (fsynced before the rename)."""
    fd, tmp = _temp_path(path, ".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_json_atomic(path: str, payload: Any, *, indent: int = 1) -> None:
    """``json.dump`` of ``payload`` to ``path``, atomically."""
    write_text_atomic(path, json.dumps(payload, indent=indent) + "\n")


@contextlib.contextmanager
def atomic_target(path: str, suffix: str | None = None) -> Iterator[str]:
    """A temporary path beside ``path`` (ending in ``suffix``, default ``path``'s extension, so that writers
    that choose the format by extension keep working) to write to; moved onto ``path`` when the block ends
    without an error, removed otherwise.

        with atomic_target("out/episode.mp4") as tmp:
            imageio.mimsave(tmp, frames)
    """
    fd, tmp = _temp_path(path, os.path.splitext(path)[1] if suffix is None else suffix)
    os.close(fd)
    try:
        yield tmp
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def new_figure(nrows: int = 1, ncols: int = 1, **subplots_kw):
    """``(fig, axes)`` like ``plt.subplots`` but outside pyplot: no backend is chosen or switched (a notebook's
    inline backend stays as it was) and nothing is left open. Show one in a notebook by evaluating ``fig``."""
    from matplotlib.figure import Figure

    figure_kw = {k: subplots_kw.pop(k) for k in ("figsize", "dpi") if k in subplots_kw}
    fig = Figure(**figure_kw)
    return fig, fig.subplots(nrows, ncols, **subplots_kw)


def save_figure_atomic(fig, path: str, *, dpi: int = 110) -> str:
    """Save a matplotlib figure (format from the extension) atomically; returns ``path``. A pyplot figure is
    closed afterwards (one from ``new_figure`` has nothing to close)."""
    suffix = os.path.splitext(path)[1] or ".png"
    try:
        with atomic_target(path, suffix) as tmp:
            fig.savefig(tmp, dpi=dpi, format=suffix.lstrip("."))
    finally:
        if getattr(fig.canvas, "manager", None) is not None:
            import matplotlib.pyplot as plt

            plt.close(fig)
    return path


def folder_bytes(path: str) -> int:
    """Total size (bytes) of the files under ``path``."""
    return sum(os.path.getsize(os.path.join(root, f)) for root, _, files in os.walk(path) for f in files)
