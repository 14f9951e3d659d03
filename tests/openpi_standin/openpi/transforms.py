"""openpi.transforms stand-in: the resize transform of its data pipeline."""

import dataclasses

import jax


@dataclasses.dataclass(frozen=True)
class ResizeImages:
    height: int
    width: int

    def __call__(self, data):
        data["image"] = {k: jax.image.resize(v, (self.height, self.width, v.shape[-1]), "bilinear")
                         for k, v in data["image"].items()}
        return data
