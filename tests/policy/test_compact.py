"""The ``compact`` preset: the whole training state of every policy under 56 MB, written as files of at
most 15 MB, so that a run can move between machines that pass only small files."""

import math
import os

import jax
import numpy as np
import pytest

from foarjax import policy

from foarjax.training import loop as train_loop
from foarjax.training.step import TrainConfig, init_train_state

LIMIT_BYTES, FILE_BYTES = 56_000_000, 15_000_000


def _abstract_state(name):
    cfg = policy.policy_preset("compact", name)
    return jax.eval_shape(lambda: init_train_state(policy.get(name), cfg, TrainConfig(ema=True)))


@pytest.mark.parametrize("name", policy.POLICY_NAMES)
def test_compact_training_state_fits(name):
    state = _abstract_state(name)
    total = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))
    assert total <= LIMIT_BYTES, f"{name}: {total / 1e6:.1f} MB"
    assert state.ema_params is not None  # the EMA copy is counted


def test_compact_checkpoint_files_are_small(tmp_path):
    """The largest compact state (FoAR, EMA on), saved as the training loop saves it."""
    abstract = _abstract_state("foar")
    state = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), abstract)
    state = state._replace(rng=jax.random.PRNGKey(0), step=np.asarray(3, np.int32))
    path = train_loop.save_train_state(str(tmp_path), state, {"policy": {"name": "foar"}}, keep=1)
    sizes = {f: os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)}
    assert max(sizes.values()) <= FILE_BYTES, sizes
    assert sum(sizes.values()) <= LIMIT_BYTES, sizes
    assert sum(f.endswith(".npz") for f in sizes) >= 4  # ~54 MB of arrays in files of <= 15 MB
