"""Wall-clock timing of jitted functions: compile once, then the median of several calls."""

from __future__ import annotations

import os
import platform
import re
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


def time_rounds(fns, repeats: int = 5) -> list[list[float]]:
    """Milliseconds of each zero-argument function in each of `repeats` rounds ([round][function]), after one
    call each (compilation); a round calls each once in turn, so the machine's drifting load falls on all alike
    and a function's time can be paired with another's of the same round."""
    if repeats < 1 or not fns:
        raise ValueError(f"need functions and repeats >= 1, got {len(fns)} and {repeats}")
    for fn in fns:
        jax.block_until_ready(fn())
    rounds = []
    for _ in range(repeats):
        times = []
        for fn in fns:
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times.append((time.perf_counter() - start) * 1e3)
        rounds.append(times)
    return rounds


def time_interleaved(fns, repeats: int = 5) -> list[float]:
    """Median milliseconds per call of each zero-argument function over `time_rounds`' rounds."""
    return [statistics.median(t) for t in zip(*time_rounds(fns, repeats))]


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


def cpu_model() -> str | None:
    """The CPU's model name as the kernel reports it (None where /proc/cpuinfo has none): machines lent on
    different days differ, so a results file names the one it ran on."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        return None


def huge_pages(thp_mode_file: str = "/sys/kernel/mm/transparent_hugepage/enabled") -> str | None:
    """Whether this process's large buffers get huge pages: the kernel's transparent-huge-page mode, and glibc's
    `glibc.malloc.hugetlb` tunable where it is set (with mode madvise, 1 makes malloc ask for them). XLA on CPU
    takes its buffers afresh from malloc on every call; on 4 KB pages a large call spends a share of its time in
    page faults, more where its buffers are larger (docs/models.md). None where the kernel does not say."""
    try:
        with open(thp_mode_file) as f:
            mode = re.search(r"\[(\w+)\]", f.read())
    except OSError:
        return None
    tunable = re.search(r"glibc\.malloc\.hugetlb=(\d+)", os.environ.get("GLIBC_TUNABLES", ""))
    return (mode[1] if mode else "unknown") + (f", glibc.malloc.hugetlb={tunable[1]}" if tunable else "")


def describe_machine(machine: dict) -> str:
    """A results file's machine in words: "x86_64, AMD EPYC, 2 cores, huge pages madvise" (files from before the
    model, the cores or the huge pages were recorded give what they have)."""
    parts = [machine["cpu"], machine.get("cpu_model"), machine.get("cores") and f"{machine['cores']} cores",
             machine.get("huge_pages") and f"huge pages {machine['huge_pages']}"]
    return ", ".join(str(p) for p in parts if p)


def machine_info() -> dict:
    """What the numbers were measured on."""
    return {
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "huge_pages": huge_pages(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
