"""openpi.models.model stand-in: image keys and resolution, Observation, preprocess_observation."""

import flax.struct
import jax.numpy as jnp

IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
IMAGE_RESOLUTION = (224, 224)


@flax.struct.dataclass
class Observation:
    images: dict
    image_masks: dict
    state: jnp.ndarray


def preprocess_observation(rng, observation, *, train=False, image_keys=IMAGE_KEYS,
                           image_resolution=IMAGE_RESOLUTION):
    # openpi resizes with padding where the size differs; the stand-in refuses, to show what size was asked for
    if not set(image_keys).issubset(observation.images):
        raise ValueError(f"images dict missing keys: expected {image_keys}, got {list(observation.images)}")
    for key in image_keys:
        if observation.images[key].shape[1:3] != tuple(image_resolution):
            raise ValueError(f"stand-in would resize {key} from {observation.images[key].shape[1:3]} "
                             f"to {image_resolution}")
    batch = observation.state.shape[:-1]
    masks = {k: jnp.asarray(observation.image_masks.get(k, jnp.ones(batch, bool))) for k in image_keys}
    return Observation(images={k: observation.images[k] for k in image_keys}, image_masks=masks,
                       state=observation.state)
