"""Test-wide settings.

The MJX CPU XLA flags must be set before jax is imported. A persistent compilation cache private to
this test session lets tests that build the same program (the same task rollout, say, in several test
files) compile it once. Under pytest-xdist the workers share the cache of the controlling process.

Whole files go to the workers in collection order (``--dist loadfile``); the files that take longest are
collected first, so that no worker is left alone with a long file at the end. Tests marked ``slow`` run
only when asked for (``-m slow``, or ``-m ""`` for everything).
"""

import atexit
import os
import shutil
import tempfile

import pytest

from foarjax._xla_env import add_cpu_xla_flags, enable_compilation_cache

# The suite's time is XLA compilation (an MJX program takes ~30 s on a 2-core CPU) of programs that then
# run a few steps: LLVM's cheap optimization level compiles them ~15 % faster. No fast-math either way, but
# the roundings of one program can differ in the last bits from the default build's (the numerical tests
# compare with tolerances; bit-identity tests compare runs under the same flags). Subprocesses inherit them.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
_flags = os.environ.get("XLA_FLAGS", "").split()
os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in TEST_XLA_FLAGS if f.split("=")[0] not in
                                            {g.split("=")[0] for g in _flags}])
add_cpu_xla_flags()

if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("FOARJAX_TEST_CACHE_DIR"):
    _CACHE_DIR = os.environ["FOARJAX_TEST_CACHE_DIR"]  # a worker shares the cache its controller made
else:
    _CACHE_DIR = tempfile.mkdtemp(prefix="foarjax-test-jax-cache-")
    atexit.register(shutil.rmtree, _CACHE_DIR, ignore_errors=True)
    os.environ["FOARJAX_TEST_CACHE_DIR"] = _CACHE_DIR  # inherited by the xdist workers started after this
os.environ["FOARJAX_CACHE_DIR"] = _CACHE_DIR  # the CLIs and test subprocesses use it too
enable_compilation_cache(_CACHE_DIR)


@pytest.fixture(scope="module")
def short_wipe_demos(tmp_path_factory):
    """Two short wipe demos without rendering, once per test file (the same program in every file that
    asks, so the compilation cache serves the later ones)."""
    from foarjax.demos import main as demos_main

    path = str(tmp_path_factory.mktemp("short_wipe") / "data")
    assert demos_main(["--task", "wipe", "--num", "2", "--max-steps", "6", "--no-render", "--no-preview",
                       "--seed", "5", "--out", path, "--quiet"]) == 0
    return path


@pytest.fixture
def o3d():
    """open3d, or a skip that says why it cannot be used: not installed, or installed without its system
    library libusb-1.0 (open3d's loader then raises OSError, not ImportError)."""
    from foarjax.collect.previews import import_open3d

    module, why_not = import_open3d()
    if module is None:
        pytest.skip(why_not)
    return module


# The longest files on a 2-core CPU (``--durations=0``, 2026-12-21), longest first; the rest keep their order.
LONGEST_FIRST = (
    "tests/test_state_end_to_end.py", "tests/test_train_loop.py", "tests/test_interrupts.py", "tests/test_evaluate.py",
    "tests/sim/test_wipe_general.py", "tests/sim/test_chop.py", "tests/sim/test_peel.py", "tests/test_nonfinite.py",
    "tests/policy/test_policies.py", "tests/test_observe_act.py", "tests/nn/test_sparse_dense.py",
    "tests/test_data_parallel.py", "tests/sim/test_wipe.py", "tests/test_flat_update.py", "tests/test_rollout_cli.py",
    "tests/sim/test_state_observation.py", "tests/test_short_runs.py", "tests/sim/test_rollout.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    root = str(config.rootpath)

    def file_rank(item):
        path = os.path.relpath(str(item.path), root).replace(os.sep, "/")
        return rank.get(path, len(rank))

    items[:] = sorted(items, key=file_rank)  # stable: tests keep their order within a file
