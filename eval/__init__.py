"""Evaluation of stmerge_jax (installed as `stmerge_eval`): LIBERO-like MJX scenes, experts, datasets, policies,
closed-loop and video evaluation, benchmarks. Importing it changes nothing: entry points call
`stmerge_eval.runtime.configure()` first (docs/contributing.md has the map of the subpackages)."""
