"""Evaluation, benchmarks and demos of stmerge_jax (scenes, training and closed-loop runs come later).

Importing this package sets the XLA flag that MJX needs on CPU, so every entry point
(`python -m eval.<module>`) and the tests get it before jax is imported.
"""

import os

# Without it MJX kinematics on CPU slows down exponentially with the depth of a joint chain.
XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
if XLA_CPU_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + XLA_CPU_FLAG).strip()
