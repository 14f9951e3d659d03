"""stmerge_jax.positions: grid coordinates, RoPE tables, post-merge RoPE correction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stmerge_jax as sm


def test_grid_coords_raster_order():
    coords = sm.grid_coords((2, 3, 4))
    assert coords.shape == (24, 3) and coords.dtype == np.float32
    np.testing.assert_array_equal(coords[0], [0, 0, 0])
    np.testing.assert_array_equal(coords[5], [0, 1, 1])
    np.testing.assert_array_equal(coords[12 + 4 * 2 + 3], [1, 2, 3])


def test_rope_2d_rows_then_columns():
    coords = jnp.asarray(sm.grid_coords((1, 3, 5)))
    cos, sin = sm.rope_2d(coords, head_dim=8)
    assert cos.shape == (15, 4)
    inv_freq = 1.0 / 10000.0 ** (np.arange(2) / 2)
    angles = np.concatenate([np.asarray(coords[:, 1:2]) * inv_freq, np.asarray(coords[:, 2:3]) * inv_freq], -1)
    np.testing.assert_allclose(cos, np.cos(angles), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(sin, np.sin(angles), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="multiple of 4"):
        sm.rope_2d(coords, head_dim=6)


def _merged_state(grid, r, seed=0, steps=2):
    n = int(np.prod(grid))
    x = jax.random.normal(jax.random.key(seed), (2, n, 6))
    state = sm.init_state(2, grid)
    for _ in range(steps):
        x, state = sm.merge(x, x, state, min(r, sm.max_merge(state, sm.MergeConfig(sigma=1.5))), sm.MergeConfig(sigma=1.5))
    return state


def test_merged_rope_is_renormalised_mean_of_sources():
    grid = (1, 8, 8)
    state = _merged_state(grid, 20)
    cos0, sin0 = sm.rope_2d(jnp.asarray(sm.grid_coords(grid)), head_dim=16)
    cos, sin = sm.merged_rope(cos0, sin0, state)
    assert cos.shape == (2, state.num_tokens, 8)
    np.testing.assert_allclose(cos**2 + sin**2, 1.0, rtol=1e-5)
    for b in range(2):
        source = np.asarray(state.source[b])
        for j in range(state.num_tokens):
            c, s = np.asarray(cos0)[source == j].mean(0), np.asarray(sin0)[source == j].mean(0)
            norm = np.hypot(c, s)
            np.testing.assert_allclose(cos[b, j], c / norm, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(sin[b, j], s / norm, rtol=1e-5, atol=1e-5)


def test_unmerged_tokens_keep_their_rope():
    grid = (1, 4, 4)
    cos0, sin0 = sm.rope_2d(jnp.asarray(sm.grid_coords(grid)), head_dim=8)
    cos, sin = sm.merged_rope(cos0, sin0, sm.init_state(1, grid))
    np.testing.assert_allclose(cos[0], cos0, rtol=1e-6)
    np.testing.assert_allclose(sin[0], sin0, rtol=1e-6)


def test_tokens_at_one_place_keep_its_rope():
    """The same (y, x) in two frames rotates alike (t is not rotated): merging them changes nothing."""
    grid = (2, 3, 3)
    frame = jax.random.normal(jax.random.key(0), (1, 9, 8))
    x = jnp.concatenate([frame, frame], axis=1)  # each token's twin is its best match
    _, state = sm.merge(x, x, sm.init_state(1, grid), 9, sm.MergeConfig(stride=(2, 1, 1)))
    assert state.num_tokens == 9 and np.all(np.asarray(state.size) == 2)
    cos0, sin0 = sm.rope_2d(jnp.asarray(sm.grid_coords(grid)), head_dim=16)
    cos, sin = sm.merged_rope(cos0, sin0, state)
    root = np.asarray(state.root[0])
    np.testing.assert_allclose(cos[0], np.asarray(cos0)[root], atol=1e-6)
    np.testing.assert_allclose(sin[0], np.asarray(sin0)[root], atol=1e-6)


def test_cancelling_sources_fall_back_to_the_root():
    """Two sources half a period apart at a frequency average to ~0 there: keep the root's."""
    grid = (1, 1, 2)
    x = jnp.ones((1, 2, 3))
    _, state = sm.merge(x, x, sm.init_state(1, grid), 1, sm.MergeConfig(stride=(1, 1, 2)))
    assert int(state.root[0, 0]) == 1  # the anchor sits at the cell centre, patch 1
    angles = jnp.array([[0.0, 0.3], [jnp.pi, 0.5]])  # pair 0 cancels, pair 1 does not
    cos, sin = sm.merged_rope(jnp.cos(angles), jnp.sin(angles), state)
    assert np.all(np.isfinite(cos)) and np.all(np.isfinite(sin))
    np.testing.assert_allclose([cos[0, 0, 0], sin[0, 0, 0]], [-1.0, 0.0], atol=1e-6)  # the root's angle, pi
    np.testing.assert_allclose(np.arctan2(sin[0, 0, 1], cos[0, 0, 1]), 0.4, rtol=1e-5)


def test_merged_rope_bad_input():
    state = sm.init_state(2, (1, 2, 2))
    table = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="same shape"):
        sm.merged_rope(table, jnp.zeros((4, 2)), state)
    with pytest.raises(ValueError, match="N0=4"):
        sm.merged_rope(jnp.zeros((5, 3)), jnp.zeros((5, 3)), state)
    with pytest.raises(ValueError, match="floating"):
        sm.merged_rope(table.astype(jnp.int32), table.astype(jnp.int32), state)
    with pytest.raises(ValueError, match="eps"):
        sm.merged_rope(table, table, state, eps=0.0)


def test_sequence_index_of_merged_tokens():
    """A 1 x 2 x 3 grid merged to 3 tokens: {0, 1} anchored at 1, {2, 5} at 5, {3, 4} at 3 (centroids between)."""
    from stmerge_jax.positions import sequence_index

    root = jnp.array([[1, 5, 3]])
    pos = jnp.array([[[0, 0, 0.5], [0, 0.5, 2.0], [0, 1.0, 0.5]]])
    grid = (1, 2, 3)
    np.testing.assert_array_equal(sequence_index(root, pos, grid, "sequential")[0], [[0, 1, 2]])
    index, span = sequence_index(root, pos, grid, "anchor")
    np.testing.assert_array_equal(index, [[1, 5, 3]])
    assert span == 6
    index, span = sequence_index(root, pos, grid, "centroid")  # round half to even: x 0.5 -> 0, y 0.5 -> 0
    np.testing.assert_array_equal(index, [[0, 2, 3]])
    assert span == 6
    index, span = sequence_index(root, pos, grid, "sorted")
    np.testing.assert_array_equal(index, [[0, 1, 2]])
    assert span == 3
    index, _ = sequence_index(root[:, ::-1], pos[:, ::-1], grid, "sorted")  # order follows the centroids
    np.testing.assert_array_equal(index, [[2, 1, 0]])
    with pytest.raises(ValueError, match="mode must be one of"):
        sequence_index(root, pos, grid, "grid")
    with pytest.raises(ValueError, match="expected root \\(B, N\\) and pos \\(B, N, 3\\)"):
        sequence_index(root, pos[:, :2], grid, "anchor")
