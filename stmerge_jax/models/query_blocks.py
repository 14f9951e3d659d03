"""Attention in blocks of queries: a softmax row depends on its query alone, so the queries can go through a block
at a time (`lax.map`) and the logits never take more than one block's rows. The result is the same up to float
rounding; at 1024 px a SigLIP camera's logits would otherwise be 16 heads x 5329 x 5329 floats (1.8 GB) and a
three-camera prefix's 16k x 16k per head."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def in_query_blocks(fn: Callable[..., jax.Array], chunk: int | None, *per_query: jax.Array) -> jax.Array:
    """fn(*per_query) computed `chunk` queries at a time.

    per_query: arrays (B, T, ...) sharing the query axis 1 (the queries, and e.g. their mask rows); fn maps blocks
    (B, chunk, ...) of each to (B, chunk, ...). Returns fn's output for all T queries. Queries are padded with
    zeros to a multiple of `chunk` and the padded rows cut off again; None (or T <= chunk): one call on all.
    """
    length = per_query[0].shape[1]
    if chunk is None or length <= chunk:
        return fn(*per_query)
    if any(x.shape[:2] != per_query[0].shape[:2] for x in per_query):
        raise ValueError(f"per-query arrays must share (B, T), got {[x.shape for x in per_query]}")
    blocks = -(-length // chunk)
    pad = blocks * chunk - length

    def split(x):  # (B, T, ...) -> (blocks, B, chunk, ...)
        x = jnp.pad(x, [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2))
        return jnp.moveaxis(x.reshape(x.shape[0], blocks, chunk, *x.shape[2:]), 1, 0)

    out = jax.lax.map(lambda xs: fn(*xs), tuple(split(x) for x in per_query))
    out = jnp.moveaxis(out, 0, 1)
    return out.reshape(out.shape[0], blocks * chunk, *out.shape[3:])[:, :length]
