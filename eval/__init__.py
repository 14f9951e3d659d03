"""Evaluation, benchmarks and demos of stmerge_jax: LIBERO-like MJX scenes, experts, datasets.

Importing this package sets the XLA flag that MJX needs on CPU, so every entry point
(`python -m eval.<module>`) and the tests get it before jax is imported, and picks headless
OpenGL for the cameras.
"""

import os

# Without it MJX kinematics on CPU slows down exponentially with the depth of a joint chain.
XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
if XLA_CPU_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + XLA_CPU_FLAG).strip()
# Headless OpenGL for eval.render; a caller's choice (e.g. MUJOCO_GL=osmesa) wins.
os.environ.setdefault("MUJOCO_GL", "egl")
