"""Test-wide settings.

The MJX CPU XLA flags must be set before jax is imported. A persistent compilation cache private to
this test session lets tests that build the same program (the same task rollout, say, in several test
files) compile it once. Under pytest-xdist the workers share the cache of the controlling process.
"""

import atexit
import os
import shutil
import tempfile

from foarjax._xla_env import add_cpu_xla_flags, enable_compilation_cache

add_cpu_xla_flags()

if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("FOARJAX_TEST_CACHE_DIR"):
    _CACHE_DIR = os.environ["FOARJAX_TEST_CACHE_DIR"]  # a worker shares the cache its controller made
else:
    _CACHE_DIR = tempfile.mkdtemp(prefix="foarjax-test-jax-cache-")
    atexit.register(shutil.rmtree, _CACHE_DIR, ignore_errors=True)
    os.environ["FOARJAX_TEST_CACHE_DIR"] = _CACHE_DIR  # inherited by the xdist workers started after this
os.environ["FOARJAX_CACHE_DIR"] = _CACHE_DIR  # the CLIs and test subprocesses use it too
enable_compilation_cache(_CACHE_DIR)
