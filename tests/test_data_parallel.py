"""Data parallelism: a train step over 2 (forced host) devices equals the same step on one device.

The device count must be fixed before jax is imported, so the comparison runs in a subprocess with
``--xla_force_host_platform_device_count=2`` added to the MJX CPU flags.
"""

import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
from foarjax import _xla_env
_xla_env.add_cpu_xla_flags()
import jax
import numpy as np
from foarjax import policy as policy_lib
from foarjax.training import parallel
from foarjax.policy.synthetic import synthetic_batch
from foarjax.training.step import TrainConfig, init_train_state, make_train_step

assert jax.device_count() == 2, jax.devices()
cfg = policy_lib.policy_preset("tiny", "rise")
policy = policy_lib.get("rise")
train_cfg = TrainConfig(batch_size=4, total_steps=10, warmup_steps=0, seed=1)
state = init_train_state(policy, cfg, train_cfg)
batch = synthetic_batch(jax.random.PRNGKey(int(sys.argv[1])), cfg, 4, 96)  # positional: static under jit
step = make_train_step(policy, cfg, train_cfg)
from foarjax.training.optim import AdamWState

def flat(tree):
    return [np.asarray(x, np.float64).ravel() for x in jax.tree_util.tree_leaves(tree)]

def first_moments(opt_state):
    found = [x for x in jax.tree_util.tree_leaves(opt_state, is_leaf=lambda x: isinstance(x, AdamWState))
             if isinstance(x, AdamWState)]
    assert len(found) == 1, opt_state
    return found[0].mu

arrays = {"before": np.concatenate(flat(state.params))}
for n in (1, 2):
    mesh = parallel.make_data_mesh(jax.devices()[:n])
    sharded_step = parallel.shard_train_step(step, mesh, donate_state=False)
    device_batch = parallel.put_batch(batch, mesh)
    assert len(device_batch["cloud_xyz"].sharding.device_set) == n
    new_state, metrics = jax.device_get(sharded_step(parallel.put_replicated(state, mesh), device_batch))
    arrays[f"params{n}"] = np.concatenate(flat(new_state.params))
    arrays[f"mu{n}"] = np.concatenate(flat(first_moments(new_state.opt_state)))
    arrays[f"model_state{n}"] = np.concatenate(flat(new_state.model_state) or [np.zeros(0)])
    for key in ("loss", "grad_norm", "lr"):
        arrays[f"{key}{n}"] = np.asarray(metrics[key], np.float64)
np.savez(sys.argv[2], **arrays)
"""


def test_two_devices_match_one_device(tmp_path):
    seed = int(np.random.default_rng().integers(1 << 30))
    env = dict(os.environ)
    # One step per mesh, so compiling dominates: LLVM's -O0 halves the compile and leaves the compared
    # float32 results as they are (both meshes are compiled alike).
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                         env.get("PYTHONPATH", "")])
    out = tmp_path / "result.npz"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(seed), str(out)], capture_output=True, text=True,
                          env=env, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = dict(np.load(out))
    assert np.isfinite(r["loss1"]) and abs(r["loss1"] - r["loss2"]) <= 1e-5 * max(1.0, abs(r["loss1"]))
    assert abs(r["grad_norm1"] - r["grad_norm2"]) <= 1e-4 * max(1.0, r["grad_norm1"])
    # After one step AdamW's first moment is (1 - b1) * grad: the gradients agree to float32 summation order.
    scale = np.max(np.abs(r["mu1"]))
    assert scale > 0 and np.max(np.abs(r["mu1"] - r["mu2"])) <= 1e-4 * scale
    # The update (~lr * sign(grad) on the first step) agrees wherever the gradient is not at round-off
    # level (there its sign is arbitrary on either mesh).
    lr = float(r["lr1"])
    update1, update2 = r["params1"] - r["before"], r["params2"] - r["before"]
    clear = np.abs(r["mu1"]) > 1e-5 * scale
    assert lr > 0 and clear.mean() > 0.1 and np.max(np.abs(update1)) > 0.5 * lr
    np.testing.assert_allclose(update2[clear], update1[clear], rtol=0, atol=1e-3 * lr)
    # BatchNorm running statistics are those of the global batch (synchronized over the mesh).
    assert r["model_state1"].size > 0
    np.testing.assert_allclose(r["model_state2"], r["model_state1"], rtol=1e-5, atol=1e-6)
