"""Data parallelism over all local devices (and hosts) with ``jax.sharding``.

The training state is replicated and each batch is split along its leading axis over a 1-D ``data``
mesh; XLA inserts the gradient all-reduce. Because the loss is a mean over the *global* batch, a
step on D devices computes the same update as on one device (up to float summation order), and
BatchNorm statistics are those of the global batch (synchronized BN).

Several hosts: call ``initialize_distributed()`` first on every host (it wraps
``jax.distributed.initialize``, which reads the coordinator address, process count and id from the
usual cluster environment or from arguments); ``jax.devices()`` then spans all hosts and the same
code runs unchanged, each host feeding its local shard via ``host_local_batch_to_global``.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def initialize_distributed(**kwargs) -> None:
    """Join a multi-host run (no-op for a single process); kwargs go to ``jax.distributed.initialize``."""
    import os

    # Must run before anything touches the backend; with no arguments it auto-detects SLURM/Open MPI
    # clusters, and JAX_COORDINATOR_ADDRESS (+ JAX_NUM_PROCESSES, JAX_PROCESS_ID) configures it by hand.
    cluster = any(k in os.environ for k in ("JAX_COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"))
    if kwargs or cluster:
        jax.distributed.initialize(**kwargs)


def make_data_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh named ``data`` over ``devices`` (default: every device of every host)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_batch_divisible(batch_size: int, mesh: Mesh) -> None:
    """Raise if the global batch cannot be split evenly over the mesh."""
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"global batch size {batch_size} is not divisible by the {n} devices of the data mesh")


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf of ``tree`` on all devices of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def put_batch(batch: Any, mesh: Mesh) -> Any:
    """Split every leaf of ``batch`` along axis 0 over the mesh (single host)."""
    return jax.device_put(batch, batch_sharded(mesh))


def host_local_batch_to_global(local_batch: Any, mesh: Mesh) -> Any:
    """Assemble per-host shards into one global batch array per leaf (multi-host)."""
    from jax.experimental import multihost_utils

    return multihost_utils.host_local_array_to_global_array(local_batch, mesh, PartitionSpec(DATA_AXIS))


def shard_train_step(train_step, mesh: Mesh, *, donate_state: bool = True, replicated_args: int = 0):
    """jit ``train_step(state, batch, *extra) -> (state, metrics)`` with a replicated state, a sharded batch
    and ``replicated_args`` further replicated arguments (e.g. the step's schedule array)."""
    rep, shard = replicated(mesh), batch_sharded(mesh)
    return jax.jit(train_step, in_shardings=(rep, shard) + (rep,) * replicated_args, out_shardings=(rep, rep),
                   donate_argnums=(0,) if donate_state else ())
