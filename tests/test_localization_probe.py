"""The localization probe's synthetic scenes: the target is the handle, and the cloud shows it there."""

import importlib.util
import json
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _probe():
    spec = importlib.util.spec_from_file_location("localization_probe", ROOT / "experiments/localization_probe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_target_sits_on_the_handle_and_actions_encode_it():
    probe = _probe()
    obs, actions, target = probe.scenes(jax.random.PRNGKey(3), 6, 1000, 20)
    xyz, rgb = (np.asarray(obs[k], np.float64) for k in ("cloud_xyz", "cloud_rgb"))
    mask = np.asarray(obs["cloud_mask"])
    target, actions = np.asarray(target, np.float64), np.asarray(actions, np.float64)
    assert xyz.shape == (6, 1000, 3) and mask.dtype == bool and actions.shape == (6, 20, 10)
    normal = probe.TABLE_N / np.linalg.norm(probe.TABLE_N)
    n_box, n_handle = 1000 // 10, 1000 // 25
    for b in range(6):
        handle = xyz[b, -n_handle:]
        # the target is the handle's centre (to the noise): 40 mm above the table, 10 mm below the handle top
        offset = handle - target[b]
        height = offset @ normal
        for axis, half in ((probe.TABLE_U, 0.03), (probe.TABLE_V / np.linalg.norm(probe.TABLE_V), 0.015)):
            along = offset @ axis  # the handle's extent along the table, centred on the target (2 mm noise)
            assert abs(along.max() - half) < 0.008 and abs(along.min() + half) < 0.008
        assert abs(height.max() - 0.01) < 0.008 and abs(height.min() + 0.01) < 0.008
        # the handle is dark, the box blue, the table grey
        assert mask[b, -n_handle - n_box:].all() and 0.5 < mask[b].mean() < 1.0  # table under the box hidden
        assert rgb[b, -n_handle:].mean() < 0.3 and rgb[b, -n_handle - n_box:-n_handle, 2].mean() > 0.6
        # the chunk's xyz is the target at 0.2 m per unit around the table centre, the same at every step
        np.testing.assert_allclose(actions[b, :, :3] * probe.METRES_PER_UNIT + probe.TABLE_CENTRE,
                                   np.broadcast_to(target[b], (20, 3)), atol=1e-6)
    # placements differ between scenes and stay inside the stated range
    along = (target - probe.TABLE_CENTRE) @ np.stack([probe.TABLE_U, probe.TABLE_V / np.linalg.norm(probe.TABLE_V)]).T
    assert np.all(np.abs(along) <= probe.PLACE_HALF + 1e-6) and np.unique(along[:, 0]).size == 6


@pytest.mark.slow
def test_the_synthetic_probe_runs_through_the_shared_loop(tmp_path):
    result = _probe().main(["--preset", "tiny", "--steps", "2", "--eval-every", "2", "--batch", "2", "--scenes", "3",
                            "--eval-scenes", "3", "--points", "128", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "probe.json").read_text())
    assert (tmp_path / "probe.png").stat().st_size > 0
    (row,) = saved["rows"]
    assert row["step"] == 2 and row["samples"] == 4 and np.isfinite(row["held_out_sideways_mm_median"])
    assert saved["rows"] == result["rows"] and saved["mean_guess_mm_median"] > 0
