"""Test set-up: XLA flags before jax is imported, deterministic hypothesis, compiled programs dropped per module."""

# isort: off
from stmerge_eval import runtime

runtime.configure()  # XLA's flag for MJX and headless OpenGL, before jax starts and mujoco is imported
# isort: on

import gc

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
