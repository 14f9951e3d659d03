"""Token positions: (t, y, x) grid coordinates and RoPE tables (merged tokens' RoPE: `merge.merged_rope`).

Coordinates are in patch units: t is the frame (video) or view (camera) index, y the
row and x the column of the patch. Tokens are laid out in raster order over (t, y, x).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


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


SEQUENCE_MODES = ("sequential", "anchor", "centroid", "sorted")


def centroid_raster(pos: jax.Array, grid: tuple[int, int, int]) -> jax.Array:
    """int32 (...,) raster index of the patch nearest each (t, y, x) centroid in pos (..., 3) on `grid`."""
    t, h, w = grid
    cell = jnp.round(pos).astype(jnp.int32)  # a centroid lies inside the grid; the clip guards rounding at its edge
    return (jnp.clip(cell[..., 0], 0, t - 1) * h + jnp.clip(cell[..., 1], 0, h - 1)) * w + jnp.clip(cell[..., 2], 0, w - 1)


def sequence_index(root: jax.Array, pos: jax.Array, grid: tuple[int, int, int], mode: str) -> tuple[jax.Array, int]:
    """Where each merged token sits in a 1-D sequence of its image (a decoder's RoPE positions), and the
    image's span there.

    Args:
      root: int (B, N) raster index of each token's anchor patch.
      pos: float (B, N, 3) each token's size-weighted centroid (t, y, x).
      grid: the image's (T, H, W) patch grid before merging.
      mode: "sequential", tokens numbered in the order they come (span N); "anchor", each token at its
        anchor patch's raster index (span T*H*W: what follows keeps the place it has unmerged); "centroid",
        at the raster index of the patch nearest its centroid (span T*H*W; tokens may share a place);
        "sorted", numbered in the raster order of their centroids (span N).
    Returns:
      int32 (B, N) indices in [0, span) and the span.
    """
    t, h, w = check_grid(grid)
    if mode not in SEQUENCE_MODES:
        raise ValueError(f"mode must be one of {SEQUENCE_MODES}, got {mode!r}")
    if root.ndim != 2 or pos.shape != (*root.shape, 3):
        raise ValueError(f"expected root (B, N) and pos (B, N, 3), got {root.shape} and {pos.shape}")
    n = root.shape[1]
    if mode == "sequential":
        return jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), root.shape), n
    if mode == "anchor":
        return root.astype(jnp.int32), t * h * w
    raster = centroid_raster(pos, (t, h, w))
    if mode == "centroid":
        return raster, t * h * w
    # ties (equal raster cells) keep the tokens' order: a stable sort
    return jnp.argsort(jnp.argsort(raster, axis=1, stable=True), axis=1).astype(jnp.int32), n
