"""Test set-up: XLA flags before jax is imported, a compilation cache for the run, deterministic hypothesis,
compiled programs dropped per module."""

# isort: off
import os
import tempfile

# The suite's programs are small and most of its time is XLA compiling them: LLVM's optimisations off compile
# them 2-3x faster (a run's own XLA_FLAGS may set another level). Subprocesses and notebook kernels inherit it.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

# One on-disk compilation cache for the whole run, in place of the user's (configure() would name that): most of the
# suite's time is XLA compiling the same smoke programs (a scene's step, a policy's call) again in other tests, in
# the other xdist worker and in the subprocesses the tests start (they inherit the variable). Made by the first
# process that loads this file (the xdist controller, before it starts its workers) and removed by it at the end;
# a cache the caller named is kept.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="stmerge-jax-test-cache-")

from stmerge_eval import runtime

runtime.configure()  # XLA's flag for MJX and headless OpenGL, before jax starts and mujoco is imported
# isort: on

import gc
import shutil

import jax
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop jax's compiled programs after each test module.

    Every XLA:CPU executable holds memory maps; a whole suite in one process accumulated enough of
    them to pass the kernel's limit (vm.max_map_count, 65530 here: 16 tests of test_qwen_vit alone
    leave about 6000 maps) and crash in the compiler with a segmentation fault.
    """
    yield
    jax.clear_caches()
    gc.collect()


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
