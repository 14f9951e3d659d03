"""Wall-clock timing of jitted functions: compile once, then the median of several calls."""

from __future__ import annotations

import platform
import statistics
import time

import jax


def time_call(fn, *args, repeats: int = 5, warmup: int = 1) -> float:
    """Median milliseconds per call of `fn(*args)`, after `warmup` calls (compilation)."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def time_interleaved(fns, repeats: int = 5) -> list[float]:
    """Median milliseconds per call of each zero-argument function, after one call each (compilation),
    timed in `repeats` rounds that call each once in turn, so the machine's drifting load falls on all alike."""
    if repeats < 1 or not fns:
        raise ValueError(f"need functions and repeats >= 1, got {len(fns)} and {repeats}")
    for fn in fns:
        jax.block_until_ready(fn())
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, out in zip(fns, times):
            start = time.perf_counter()
            jax.block_until_ready(fn())
            out.append((time.perf_counter() - start) * 1e3)
    return [statistics.median(t) for t in times]


def machine_info() -> dict:
    """What the numbers were measured on."""
    return {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
