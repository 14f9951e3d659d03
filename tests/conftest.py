"""Test set-up: XLA flags before jax is imported, deterministic hypothesis."""

import eval  # noqa: F401  (sets XLA_FLAGS before jax is imported)
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci")
