"""stmerge_jax: ST-Merge spatio-temporal visual token merging for JAX/Flax VLA stacks."""

from stmerge_jax.merge import (
    MergeState,
    attention_bias,
    init_state,
    max_merge,
    merge,
    merged_rope,
    pool,
    raster_order,
    unmerge,
)
from stmerge_jax.positions import grid_coords, rope_2d
from stmerge_jax.schedule import (
    MergeConfig,
    MergeSchedule,
    MergeStep,
    ablation_configs,
    covering_window,
    keep_ratio_schedule,
    lattice_tome_config,
    method_schedule,
    removal_schedule,
    tome_config,
)

__all__ = [
    "MergeConfig",
    "MergeSchedule",
    "MergeState",
    "MergeStep",
    "ablation_configs",
    "attention_bias",
    "covering_window",
    "grid_coords",
    "init_state",
    "keep_ratio_schedule",
    "lattice_tome_config",
    "method_schedule",
    "max_merge",
    "merge",
    "merged_rope",
    "pool",
    "raster_order",
    "removal_schedule",
    "rope_2d",
    "tome_config",
    "unmerge",
]
