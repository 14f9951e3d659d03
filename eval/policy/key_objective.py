"""An auxiliary training objective that makes SigLIP's keys group patches by the thing they show.

Training-free merging joins the tokens whose keys are most alike; it keeps a scene when the keys of the layers
that merge are alike within an object and unlike across objects. The agents' encoders, trained from scratch on
demonstrations, group patches by object no better than their colours do (`loops.object_keys`). This objective
asks for it directly: for every patch of a view, a supervised contrastive loss (Khosla et al., 2020) over the
cosines of its key with the view's other patches' keys (heads averaged, as the merge compares them,
`merge.unit_keys`), the patches showing the same thing (the simulator's segmentation, `data.dataset`'s
`*_things`; the background is one thing) as its positives. A patch with no positive in its view adds nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from stmerge_jax.merge import unit_keys


def grouping_loss(keys: jax.Array, things: jax.Array, temperature: float = 0.1) -> jax.Array:
    """keys (V, N, heads, head_dim) of V views' N patches, things int (V, N) -> the mean over patches with a
    positive of minus the mean log-probability of their positives among the view's other patches (a scalar)."""
    if keys.shape[:2] != things.shape:
        raise ValueError(f"keys {keys.shape} and things {things.shape} must agree on (views, patches)")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    u = unit_keys(keys)  # (V, N, D)
    n = u.shape[1]
    others = ~jnp.eye(n, dtype=bool)
    logits = jnp.where(others, jnp.einsum("vnd,vmd->vnm", u, u) / temperature, -jnp.inf)
    log_p = jax.nn.log_softmax(logits, axis=-1)
    positive = (things[:, :, None] == things[:, None, :]) & others  # (V, N, N)
    count = positive.sum(-1)
    per_patch = -jnp.sum(jnp.where(positive, log_p, 0.0), -1) / jnp.maximum(count, 1)
    has = count > 0
    return jnp.sum(jnp.where(has, per_patch, 0.0)) / jnp.maximum(jnp.sum(has), 1)
