"""Wall-clock timing of jitted functions: compile once, then the median of several calls."""

from __future__ import annotations

import os
import platform
import statistics
import threading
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


class PeakRSS:
    """The process's largest resident memory (bytes) while the block runs, sampled every `every` seconds
    (`peak` after the block). The kernel's own peak (ru_maxrss) covers the whole process, not one block."""

    def __init__(self, every: float = 0.05):
        self.every, self.peak = every, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    @staticmethod
    def resident() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.resident())
            self._stop.wait(self.every)

    def __enter__(self):
        self.peak = self.resident()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.resident())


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
