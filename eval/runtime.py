"""Process settings that the scenes and benchmarks need, applied by one explicit call.

`configure()` is the first statement of every command-line entry point that runs jax or mujoco
(`stmerge_eval.cli.*` but the tokenizer's, `stmerge_eval.bench.*`), of the notebooks and of the test suite's
conftest; a library user calls it before jax runs anything and before mujoco is imported:

    from stmerge_eval import runtime
    runtime.configure()
    from stmerge_eval.sim.env import Env
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys
import warnings

# Without it MJX kinematics on CPU slows down exponentially with the depth of a joint chain.
XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"

# jaxlib releases whose CPU runtime was seen to deadlock in `Env.step` at batch 64: every thread idle,
# the caller waiting in block_until_ready forever (docs/scenes.md, "jax version"). The eval extra pins below them.
DEADLOCKING_JAXLIB = ("0.10.0", "0.10.1", "0.10.2")

# A scene's step compiles for one to two minutes, and a run meets the same programs again (each task of the
# expert table, the demonstrations, the closed loop; the next run of any of them): jax's on-disk cache keeps them
# (a scene's step takes about 1 MB there).
CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"


def default_cache_dir() -> str:
    """Where compiled programs are kept between runs: $XDG_CACHE_HOME (default ~/.cache)/stmerge-jax/xla."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "stmerge-jax", "xla")


def jaxlib_warning(version: str | None) -> str | None:
    """The warning `configure()` gives for an installed jaxlib `version` (None: not installed), or None."""
    if version not in DEADLOCKING_JAXLIB:
        return None
    return (f"jaxlib {version} deadlocks on CPU in MJX's constraint solver at batch 64 (Env.step never returns); "
            "batches up to 32 ran. Install the eval extra's jax and jaxlib (>=0.9,<0.10): "
            "pip install \"jax<0.10\" \"jaxlib<0.10\"")


def _jax_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge  # private, but the only way to ask without starting a backend

    return getattr(xla_bridge, "backends_are_initialized", lambda: False)()


def configure(gl: str = "egl") -> None:
    """Add XLA's CPU flag for MJX to XLA_FLAGS, choose headless OpenGL (MUJOCO_GL=`gl`) for the cameras, keep
    compiled programs on disk between runs (jax's compilation cache, in `default_cache_dir()`), and draw plots
    off-screen (matplotlib's Agg) unless in a notebook, which keeps its inline backend. A JAX_COMPILATION_CACHE_DIR
    the caller set wins; JAX_ENABLE_COMPILATION_CACHE=false turns the cache off.

    Warns (RuntimeWarning) when the installed jaxlib is one seen to deadlock MJX on CPU (`DEADLOCKING_JAXLIB`).
    A MUJOCO_GL the caller set wins. XLA reads its flags when jax's first backend starts, mujoco picks
    its OpenGL backend when it is imported: raises RuntimeError if either happened already without
    these settings, since they would then be silently ignored.
    """
    if gl not in ("egl", "osmesa", "glfw"):
        raise ValueError(f"gl must be 'egl', 'osmesa' or 'glfw', got {gl!r}")
    try:
        message = jaxlib_warning(importlib.metadata.version("jaxlib"))
    except importlib.metadata.PackageNotFoundError:
        message = None
    if message:
        warnings.warn(message, RuntimeWarning, stacklevel=2)
    flags = os.environ.get("XLA_FLAGS", "")
    if XLA_CPU_FLAG not in flags:
        if _jax_started():
            raise RuntimeError(f"jax's backend started before configure(): XLA_FLAGS lacks {XLA_CPU_FLAG}, which MJX "
                               "needs on CPU; call configure() before running anything with jax")
        os.environ["XLA_FLAGS"] = f"{flags} {XLA_CPU_FLAG}".strip()
    os.environ.setdefault(CACHE_ENV, default_cache_dir())
    if "jax" in sys.modules:  # jax read its environment on import: give it what it lacks
        import jax

        if jax.config.jax_compilation_cache_dir is None:
            jax.config.update("jax_compilation_cache_dir", os.environ[CACHE_ENV])
    if "MUJOCO_GL" not in os.environ:
        if "mujoco" in sys.modules:
            raise RuntimeError("mujoco was imported before configure() without MUJOCO_GL: its cameras would look "
                               "for a display; call configure() before importing mujoco, or set MUJOCO_GL")
        os.environ["MUJOCO_GL"] = gl
    if "ipykernel" not in sys.modules and importlib.util.find_spec("matplotlib") is not None:
        import matplotlib

        matplotlib.use("Agg")
