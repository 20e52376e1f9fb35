"""``mujoco.mjx``, imported without the two lines it prints when the optional Warp backend is absent.

MJX's package tries ``import warp`` at import time and prints "Failed to import warp: ..." and "Failed to
import mujoco_warp: ..." to stdout when it is missing. foarjax uses MJX's JAX implementation, never Warp,
so those lines only confuse; any other output of the import is passed through unchanged.
"""

from __future__ import annotations

import contextlib
import io
import sys

_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _import_mjx():
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx as module
    kept = [line for line in captured.getvalue().splitlines(keepends=True) if not line.startswith(_NOTICES)]
    sys.stdout.write("".join(kept))
    return module


mjx = _import_mjx()
