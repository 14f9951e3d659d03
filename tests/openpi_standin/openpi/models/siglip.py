"""openpi.models.siglip stand-in: openpi's factory is big_vision's ViT, which ours reproduces (tested)."""

from stmerge_jax.models.siglip import Module  # noqa: F401
