"""openpi.models.pi0 stand-in: builds its SigLIP as openpi's Pi0 does and embeds the image prefix the same way."""

import jax.numpy as jnp

from openpi.models import model as _model
from openpi.models import siglip as _siglip


class Pi0:
    def __init__(self, width: int, rng):
        self.img = _siglip.Module(num_classes=width, variant="mu/14", pool_type="none", scan=True, dtype_mm="float32")
        spec = jnp.zeros((1, *_model.IMAGE_RESOLUTION, 3))
        self.params = self.img.init({"params": rng, "merge": rng}, spec)["params"]

    def embed_prefix(self, observation):
        observation = _model.preprocess_observation(None, observation, train=False)
        tokens, masks = [], []
        for name in observation.images:
            image_tokens, _ = self.img.apply({"params": self.params}, observation.images[name])
            tokens.append(image_tokens)
            masks.append(jnp.repeat(observation.image_masks[name][:, None], image_tokens.shape[1], axis=1))
        return jnp.concatenate(tokens, axis=1), jnp.concatenate(masks, axis=1)

