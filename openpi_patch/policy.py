"""A served policy for stmerge_jax's pi0.5: openpi's `Policy.infer` contract on one unbatched example.

A request is openpi's model-level dict for one example (what its input transforms
produce): {"image": {camera: (H, W, 3) uint8 or float in [-1, 1]}, "image_mask": {camera:
bool}, "state": (action_dim,), "tokenized_prompt": (L,) int, "tokenized_prompt_mask": (L,)
bool}; the answer is {"actions": (action_horizon, action_dim) float32}. Every request is
checked before compute (a ValueError names what is wrong).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.models.pi05 import Observation, Pi05

_FIELDS = ("image", "image_mask", "state", "tokenized_prompt", "tokenized_prompt_mask")


class Pi05Policy:
    """Serves `policy` with `params`; noise as openpi's Policy (a fresh key per call) or fixed per call."""

    def __init__(self, policy: Pi05, params: dict, *, seed: int = 0, fresh_noise: bool = True, num_steps: int = 10):
        if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be an int >= 1, got {num_steps!r}")
        self._policy, self._params, self._num_steps = policy, params, num_steps
        self._rng, self._fresh = jax.random.key(seed), fresh_noise
        self._lock = threading.Lock()  # the rng advances once per call, whichever thread calls

    @property
    def config(self):
        """The served model's `Pi05Config`."""
        return self._policy.config

    @property
    def metadata(self) -> dict:
        c = self._policy.config
        return {"policy": "stmerge_jax.pi05", "cameras": list(c.cameras), "masked_cameras": list(c.masked_cameras),
                "resolution": list(c.resolution), "action_dim": c.action_dim, "action_horizon": c.action_horizon,
                "max_token_len": c.max_token_len, "tokens_per_camera": c.tokens_per_camera,
                "num_steps": self._num_steps, "schedule": c.schedule.to_dict()}

    def example(self) -> dict:
        """A valid request of zeros (for warming up)."""
        c = self._policy.config
        return {"image": {k: np.zeros((*c.resolution, 3), np.uint8) for k in c.prefix_cameras},
                "image_mask": {k: np.True_ for k in c.prefix_cameras},
                "state": np.zeros(c.action_dim, np.float32),
                "tokenized_prompt": np.zeros(c.max_token_len, np.int32),
                "tokenized_prompt_mask": np.ones(c.max_token_len, bool)}

    def infer(self, obs: Mapping) -> dict:
        """Actions for one example; results are on the host when this returns."""
        return self.infer_prepared([self.prepare(obs)])[0]

    def prepare(self, obs: Mapping) -> Observation:
        """One request checked and turned into model inputs with a batch axis of 1 (ValueError naming the fault)."""
        if not isinstance(obs, Mapping):
            raise ValueError(f"a request must be a dict with keys {_FIELDS}, got {type(obs).__name__}")
        unknown = sorted(set(obs) - set(_FIELDS))
        if unknown:
            raise ValueError(f"unknown request keys {unknown}; allowed: {list(_FIELDS)}")
        for key in ("image", "image_mask"):
            if not isinstance(obs.get(key, {}), Mapping):
                raise ValueError(f"{key!r} must be a dict camera -> array, got {type(obs[key]).__name__}")
        batched = {
            "image": {k: _batch(f"image[{k!r}]", v) for k, v in obs.get("image", {}).items()},
            "image_mask": {k: _batch(f"image_mask[{k!r}]", v) for k, v in obs.get("image_mask", {}).items()},
        }
        for key in ("state", "tokenized_prompt", "tokenized_prompt_mask"):
            if key in obs:
                batched[key] = _batch(key, obs[key])
        if "state" not in batched:
            raise ValueError("the request has no 'state'")
        return self._policy.check_observation(batched)  # before it is batched with others

    def infer_prepared(self, prepared: list[Observation]) -> list[dict]:
        """Actions for several prepared requests in one call, each with its own noise (the same answer it would
        get alone); results are on the host when this returns."""
        structure = jax.tree.structure(prepared[0])
        if any(jax.tree.structure(p) != structure for p in prepared[1:]):
            raise ValueError("requests batched together must have the same cameras and fields")
        batched = jax.tree.map(lambda *xs: jnp.concatenate(xs), *prepared)
        c = self._policy.config
        keys = []
        with self._lock:
            for _ in prepared:
                if self._fresh:
                    self._rng, key = jax.random.split(self._rng)
                else:
                    key = self._rng
                keys.append(key)
        noise = jax.vmap(lambda k: jax.random.normal(k, (c.action_horizon, c.action_dim)))(jnp.stack(keys))
        actions = self._policy.sample_actions(self._params, keys[0], batched,
                                              num_steps=self._num_steps, noise=noise)
        return [{"actions": a} for a in np.asarray(actions)]


def _batch(name, value):
    array = np.asarray(value)
    if array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be numeric or bool, got dtype {array.dtype}")
    return array[None]


class OpenpiPolicy:
    """An openpi `Policy` served as it is; `warm_up` compiles its model on the config's fake observation.

    The warm-up calls the jitted `_sample_actions` that openpi's `Policy` keeps (openpi @15a9616): raw
    requests depend on each config's input transforms, but what they turn into has the
    shapes of `model_config.fake_obs()`.
    """

    def __init__(self, policy, model_config):
        self._policy, self._model_config = policy, model_config

    @property
    def metadata(self) -> dict:
        return dict(self._policy.metadata)

    def warm_up(self) -> None:
        jax.block_until_ready(self._policy._sample_actions(jax.random.key(0), self._model_config.fake_obs()))

    def infer(self, obs: Mapping) -> dict:
        return self._policy.infer(obs)
