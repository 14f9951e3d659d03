"""Token positions: (t, y, x) grid coordinates, RoPE tables, post-merge RoPE correction.

Coordinates are in patch units: t is the frame (video) or view (camera) index, y the
row and x the column of the patch. Tokens are laid out in raster order over (t, y, x).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from stmerge_jax.merge import MergeState


def check_grid(grid) -> tuple[int, int, int]:
    """Validate a (frames_or_views, rows, cols) grid shape."""
    try:
        grid = tuple(grid)
    except TypeError:
        raise ValueError(f"grid must be three positive ints (t, rows, cols), got {grid!r}") from None
    if len(grid) != 3 or not all(isinstance(g, (int, np.integer)) and not isinstance(g, bool) and g > 0 for g in grid):
        raise ValueError(f"grid must be three positive ints (t, rows, cols), got {grid!r}")
    return tuple(int(g) for g in grid)


def grid_coords(grid: tuple[int, int, int]) -> np.ndarray:
    """(t, y, x) of every token of a grid in raster order.

    Args:
      grid: (T, H, W): frames or views, rows, columns of patches.
    Returns:
      float32 (T*H*W, 3).
    """
    t, h, w = check_grid(grid)
    tt, yy, xx = np.meshgrid(np.arange(t), np.arange(h), np.arange(w), indexing="ij")
    return np.stack([tt.ravel(), yy.ravel(), xx.ravel()], axis=-1).astype(np.float32)


def rope_2d(coords: jax.Array, head_dim: int, theta: float = 10000.0) -> tuple[jax.Array, jax.Array]:
    """2-D rotary tables: half of the frequency pairs rotate with the row, half with the column.

    Args:
      coords: (..., 3) float (t, y, x) positions (t is not rotated).
      head_dim: per-head channel count, a multiple of 4.
    Returns:
      cos, sin: (..., head_dim // 2), one entry per rotated channel pair; pairs
      [0, head_dim // 4) follow y, the rest follow x.
    """
    if head_dim <= 0 or head_dim % 4:
        raise ValueError(f"head_dim must be a positive multiple of 4, got {head_dim}")
    coords = jnp.asarray(coords, jnp.float32)
    if coords.shape[-1] != 3:
        raise ValueError(f"coords must end in (t, y, x), got shape {coords.shape}")
    quarter = head_dim // 4
    inv_freq = 1.0 / theta ** (jnp.arange(quarter, dtype=jnp.float32) / quarter)
    angles = jnp.concatenate([coords[..., 1:2] * inv_freq, coords[..., 2:3] * inv_freq], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def merged_rope(
    cos0: jax.Array, sin0: jax.Array, state: MergeState, eps: float = 1e-3
) -> tuple[jax.Array, jax.Array]:
    """RoPE of merged tokens: the size-weighted mean of their sources' (cos, sin), renormalised.

    Each original token is one unit vector (cos, sin) per frequency pair; a merged
    token gets the mean of its sources' vectors scaled back to unit length, i.e. the
    circular mean of their rotation angles. Where the mean is shorter than `eps`
    (sources spread over about a full period at that frequency, so the mean has no
    reliable direction) the token keeps its root (anchor) patch's own (cos, sin).

    Args:
      cos0, sin0: (N0, F) or (B, N0, F) tables of the original tokens.
      state: the merge state after any number of merges.
      eps: minimum length of the mean vector, in (0, 1).
    Returns:
      cos, sin: float32 (B, N, F), unit norm pair by pair.
    """
    b, n0 = state.source.shape
    n = state.size.shape[1]
    cos0, sin0 = jnp.asarray(cos0), jnp.asarray(sin0)
    if cos0.shape != sin0.shape:
        raise ValueError(f"cos0 and sin0 must have the same shape, got {cos0.shape} and {sin0.shape}")
    if not (jnp.issubdtype(cos0.dtype, jnp.floating) and jnp.issubdtype(sin0.dtype, jnp.floating)):
        raise ValueError(f"cos0 and sin0 must be floating, got {cos0.dtype} and {sin0.dtype}")
    if cos0.ndim == 2:
        cos0, sin0 = cos0[None], sin0[None]
    if cos0.ndim != 3 or cos0.shape[1] != n0 or cos0.shape[0] not in (1, b):
        raise ValueError(f"cos0 must be (N0, F) or (B, N0, F) with B={b}, N0={n0}, got {cos0.shape}")
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must be in (0, 1), got {eps}")
    shape = (b, n0, cos0.shape[-1])
    cos0 = jnp.broadcast_to(cos0.astype(jnp.float32), shape)
    sin0 = jnp.broadcast_to(sin0.astype(jnp.float32), shape)

    def one(c0, s0, source, size, root):
        # Every original token has size 1, so the size-weighted mean is a plain segment mean.
        c = jnp.zeros((n, shape[-1]), jnp.float32).at[source].add(c0) / size[:, None]
        s = jnp.zeros((n, shape[-1]), jnp.float32).at[source].add(s0) / size[:, None]
        norm = jnp.sqrt(c * c + s * s)
        ok = norm > eps
        safe = jnp.where(ok, norm, 1.0)
        return jnp.where(ok, c / safe, c0[root]), jnp.where(ok, s / safe, s0[root])

    return jax.vmap(one)(cos0, sin0, state.source, state.size, state.root)
