"""The data-parallel scaling benchmark on 4 CPU devices: the loss curve on 4 devices equals 1 device's."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from foarjax._xla_env import CPU_XLA_FLAGS

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # the scaling benchmark on 2 host devices (~1 min on a 2-core CPU); tests/test_data_parallel.py checks the same equality
def test_scaling_loss_curve_matches_one_device(tmp_path):
    out = tmp_path / "scaling.json"
    # The run is a few steps, so compiling dominates: LLVM's -O0 halves the compile (and changes no result
    # checked here: both device counts are compiled alike, and the loss curve is float32 math either way).
    flags = (*CPU_XLA_FLAGS, "--xla_force_host_platform_device_count=4", "--xla_backend_optimization_level=0")
    env = dict(os.environ, XLA_FLAGS=" ".join(flags), JAX_PLATFORMS="cpu")
    cmd = [sys.executable, str(ROOT / "experiments/bench/scaling.py"), "--preset", "tiny", "--devices", "1,4",
           "--batch", "8", "--num-points", "256", "--curve-steps", "3", "--time-steps", "1", "--no-weak",
           "--out", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    one, four = result["strong"]
    assert (one["devices"], four["devices"]) == (1, 4)
    assert len(one["losses"]) == len(four["losses"]) == 3
    # Same seed, same batches, same global batch: only the float summation order differs.
    assert four["loss_max_rel_dev"] < 1e-4, (one["losses"], four["losses"])
    # The curve really moves (a constant curve would hide a state that is not updated).
    assert len(set(round(x, 6) for x in one["losses"])) == 3
