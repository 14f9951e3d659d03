"""openpi_patch: ST-Merge inside openpi's own training and inference scripts.

    import openpi_patch
    openpi_patch.enable(schedule)          # before openpi builds its model
    model = train_config.model.create(rng) # or policy_config.create_trained_policy(...)

See `openpi_patch.patch` for what is replaced. openpi is imported only when used.
"""

from openpi_patch.patch import IMAGE_KEYS, PatchSettings, disable, enable, enabled, report, settings

__all__ = ["IMAGE_KEYS", "PatchSettings", "disable", "enable", "enabled", "report", "settings"]
