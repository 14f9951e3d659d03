"""Process settings that the scenes and benchmarks need, applied by one explicit call.

`configure()` is the first statement of every command-line entry point that runs jax or mujoco
(`stmerge_eval.cli.*` but the tokenizer's, `stmerge_eval.bench.*`), of the notebooks and of the test suite's
conftest; a library user calls it before jax runs anything and before mujoco is imported:

    from stmerge_eval import runtime
    runtime.configure()
    from stmerge_eval.sim.env import Env
"""

from __future__ import annotations

import importlib.util
import os
import sys

# Without it MJX kinematics on CPU slows down exponentially with the depth of a joint chain.
XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jax_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge  # private, but the only way to ask without starting a backend

    return getattr(xla_bridge, "backends_are_initialized", lambda: False)()


def configure(gl: str = "egl") -> None:
    """Add XLA's CPU flag for MJX to XLA_FLAGS, choose headless OpenGL (MUJOCO_GL=`gl`) for the cameras, and
    draw plots off-screen (matplotlib's Agg) unless in a notebook, which keeps its inline backend.

    A MUJOCO_GL the caller set wins. XLA reads its flags when jax's first backend starts, mujoco picks
    its OpenGL backend when it is imported: raises RuntimeError if either happened already without
    these settings, since they would then be silently ignored.
    """
    if gl not in ("egl", "osmesa", "glfw"):
        raise ValueError(f"gl must be 'egl', 'osmesa' or 'glfw', got {gl!r}")
    flags = os.environ.get("XLA_FLAGS", "")
    if XLA_CPU_FLAG not in flags:
        if _jax_started():
            raise RuntimeError(f"jax's backend started before configure(): XLA_FLAGS lacks {XLA_CPU_FLAG}, which MJX "
                               "needs on CPU; call configure() before running anything with jax")
        os.environ["XLA_FLAGS"] = f"{flags} {XLA_CPU_FLAG}".strip()
    if "MUJOCO_GL" not in os.environ:
        if "mujoco" in sys.modules:
            raise RuntimeError("mujoco was imported before configure() without MUJOCO_GL: its cameras would look "
                               "for a display; call configure() before importing mujoco, or set MUJOCO_GL")
        os.environ["MUJOCO_GL"] = gl
    if "ipykernel" not in sys.modules and importlib.util.find_spec("matplotlib") is not None:
        import matplotlib

        matplotlib.use("Agg")
