"""The simulation benchmark's MuJoCo C anchor starts from the MJX states it is compared with."""

import importlib.util
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

import foarjax.sim as sim

BENCH = Path(__file__).resolve().parents[2] / "experiments" / "bench" / "sim.py"


def _bench():
    spec = importlib.util.spec_from_file_location("foarjax_bench_sim", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # the simulator benchmark's anchor (~1 min on a 2-core CPU)
def test_c_anchor_copies_a_contact_phase_state_and_holds_it():
    """90 expert steps into wipe the tool is welded and the pad presses the board; MuJoCo C's copy has the
    same weld switch and about MJX's contacts, and holding its setpoints for 1 s keeps the tool in hand."""
    bench, task = _bench(), sim.make("wipe")
    states, _ = bench.expert_states(task, 1, 90)
    models, initial, control, spec = bench.mujoco_c_start(task, states)
    host = jax.device_get(states)
    assert bool(host.info["grasp_active"][0])
    model, data = models[0], mujoco.MjData(models[0])
    mujoco.mj_setState(model, data, initial[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_setState(model, data, control[0], spec)
    mujoco.mj_forward(model, data)
    assert data.eq_active[task.weld_id]
    np.testing.assert_allclose(model.eq_data[task.weld_id, 3:6], host.info["grasp_pos"][0], atol=1e-6)
    # MJX's xpos is from the last step's forward pass, before integration: one 2 ms step of motion apart
    np.testing.assert_allclose(data.xpos[task.tool_body], host.data.xpos[0, task.tool_body], atol=1e-3)
    mjx_contacts = int((np.asarray(host.data._impl.contact.dist[0]) < 0).sum())
    assert mjx_contacts >= 5 and abs(data.ncon - mjx_contacts) <= max(3, mjx_contacts // 2)
    tool_z = data.xpos[task.tool_body][2]
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert abs(data.xpos[task.tool_body][2] - tool_z) < 2e-3
    assert np.abs(data.qvel).max() < 0.1
