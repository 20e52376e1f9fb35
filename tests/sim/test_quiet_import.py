"""Importing the simulator prints nothing: MJX's notices about the absent Warp backend are dropped."""

import subprocess
import sys


def test_importing_foarjax_sim_prints_nothing():
    out = subprocess.run([sys.executable, "-c", "import foarjax, foarjax.sim; from mujoco import mjx; print('ok')"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "ok\n"
    assert "warp" not in out.stderr.lower()
