"""stmerge_jax.merge against the NumPy reference, its invariants, transformations and errors."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import stmerge_jax as sm
from stmerge_jax.merge import dense_match, window_match
from tests.reference import ceil_div, reference_step, tome_reference


@st.composite
def merge_cases(draw, max_steps=3, prior=None, window=None):
    """A grid, a batch and a chain of (config, r) steps that are all valid."""
    grid = (draw(st.integers(1, 3)), draw(st.integers(1, 7)), draw(st.integers(2, 7)))
    case = {
        "grid": grid,
        "batch": draw(st.integers(1, 2)),
        "dim": draw(st.integers(1, 5)),
        "heads": draw(st.sampled_from([None, 2])),
        "seed": draw(st.integers(0, 2**31 - 1)),
        "steps": [],
    }
    spacing, n = (1, 1, 1), math.prod(grid)
    for _ in range(draw(st.integers(1, max_steps))):
        stride = tuple(p * draw(st.integers(1, 3)) for p in spacing)  # keep or coarsen the lattice
        use_prior = draw(st.booleans()) if prior is None else prior
        use_window = draw(st.booleans()) if window is None else window
        config = sm.MergeConfig(
            stride=stride,
            sigma=draw(st.floats(0.3, 4.0)) if use_prior else None,
            sigma_t=draw(st.none() | st.floats(0.3, 4.0)) if use_prior else None,
            separate_frames=draw(st.booleans()) if stride[0] == 1 else False,
            window=tuple(draw(st.integers(0, 2)) for _ in range(3)) if use_window else None,
        )
        lattice = [ceil_div(g, s) for g, s in zip(grid, spacing)]
        cap = n - math.prod(ceil_div(l, s // p) for l, s, p in zip(lattice, stride, spacing))
        r = draw(st.integers(0, cap))
        case["steps"].append((config, r))
        if r:
            spacing, n = stride, n - r
    return case


def _inputs(rng, batch, n, dim, heads):
    x = rng.standard_normal((batch, n, dim)).astype(np.float32)
    kshape = (batch, n, 3) if heads is None else (batch, n, heads, 2)
    return x, rng.standard_normal(kshape).astype(np.float32)


def _run_chain(case):
    """Run the case through JAX and the reference; yield both after every step."""
    rng = np.random.default_rng(case["seed"])
    batch, grid = case["batch"], case["grid"]
    state = sm.init_state(batch, grid)
    x, _ = _inputs(rng, batch, math.prod(grid), case["dim"], case["heads"])
    refs = [
        {"x": x[b], "size": np.ones(x.shape[1]), "pos": sm.grid_coords(grid), "root": np.arange(x.shape[1]),
         "source": np.arange(x.shape[1])}
        for b in range(batch)
    ]
    y, spacing = jnp.asarray(x), (1, 1, 1)
    for config, r in case["steps"]:
        _, keys = _inputs(rng, batch, y.shape[1], case["dim"], case["heads"])
        y, state = sm.merge(y, jnp.asarray(keys), state, r, config)
        new = []
        for b in range(batch):
            out, new_spacing = reference_step({**refs[b], "keys": keys[b]}, grid, spacing, r, config)
            new.append(out)
        refs, spacing = new, new_spacing
        yield x, y, state, refs, spacing


def _assert_same(y, state, refs, spacing):
    assert state.spacing == spacing
    for b, ref in enumerate(refs):
        np.testing.assert_array_equal(np.asarray(state.root[b]), ref["root"])
        np.testing.assert_array_equal(np.asarray(state.source[b]), ref["source"])
        np.testing.assert_allclose(np.asarray(state.size[b]), ref["size"], rtol=0, atol=0)
        np.testing.assert_allclose(np.asarray(state.pos[b]), ref["pos"], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(np.asarray(y[b]), ref["x"], rtol=1e-5, atol=1e-5)


def _assert_invariants(x0, y, state):
    """Mass and size are conserved, sizes count the source map, unmerge gives group means."""
    size, source = np.asarray(state.size), np.asarray(state.source)
    np.testing.assert_allclose((size[..., None] * np.asarray(y)).sum(1), x0.sum(1), rtol=1e-4, atol=1e-4)
    unmerged = np.asarray(sm.unmerge(y, state))
    pos0 = sm.grid_coords(state.grid)
    for b in range(len(x0)):
        np.testing.assert_array_equal(size[b], np.bincount(source[b], minlength=y.shape[1]))
        means = np.stack([x0[b][source[b] == j].mean(0) for j in range(y.shape[1])])
        np.testing.assert_allclose(unmerged[b], means[source[b]], rtol=1e-5, atol=1e-5)
        centroids = np.stack([pos0[source[b] == j].mean(0) for j in range(y.shape[1])])
        np.testing.assert_allclose(np.asarray(state.pos[b]), centroids, rtol=1e-5, atol=1e-5)
        # Every token holds its root patch.
        np.testing.assert_array_equal(source[b][np.asarray(state.root[b])], np.arange(y.shape[1]))


@given(merge_cases())
def test_matches_numpy_reference_and_invariants(case):
    for x0, y, state, refs, spacing in _run_chain(case):
        _assert_same(y, state, refs, spacing)
        _assert_invariants(x0, y, state)


def test_matches_reference_at_scale():
    """A pi0.5-sized step (16x16 patches, two views kept apart), a draining and a coarsening step."""
    cfg = sm.MergeConfig(stride=(1, 2, 2), sigma=2.0, separate_frames=True, window=2)
    case = {"grid": (2, 16, 16), "batch": 2, "dim": 8, "heads": 4, "seed": 7, "steps": [(cfg, 250), (cfg, 80),
                                                                                    (dataclasses.replace(cfg, stride=(1, 4, 4)), 60)]}
    for x0, y, state, refs, spacing in _run_chain(case):
        _assert_same(y, state, refs, spacing)
        _assert_invariants(x0, y, state)


def _tome_chain(grid, batch, rs, seed, dim=6, key_dim=64):
    """ToMe steps of `rs` through `merge` and `tome_reference`; yields (ours, state, references) per step.

    Each step's keys are random +-1 vectors: their norms are exact, so every cosine is a multiple of
    1/key_dim in float32 and float64 alike. The two implementations then see the same scores and the
    same exact ties (many, which the lowest-index rule settles), so the test asks for the same token
    order, not only the same groups; continuous keys would let rounding reorder near-ties.
    """
    rng = np.random.default_rng(seed)
    n0 = math.prod(grid)
    x = rng.standard_normal((batch, n0, dim)).astype(np.float32)
    state, y = sm.init_state(batch, grid), jnp.asarray(x)
    refs = [(x[b].astype(np.float64), np.ones(n0), np.eye(n0)) for b in range(batch)]
    for r in rs:
        keys = rng.choice([-1.0, 1.0], (batch, y.shape[1], key_dim)).astype(np.float32)
        y, state = sm.merge(y, jnp.asarray(keys), state, r, sm.tome_config())
        refs = [tome_reference(rx, keys[b], r, rsize, src) for b, (rx, rsize, src) in enumerate(refs)]
        yield y, state, refs


@pytest.mark.parametrize("grid, rs", [
    ((1, 14, 14), [98]), ((1, 14, 14), [40, 40, 30, 20]), ((1, 15, 15), [17]), ((1, 15, 15), [112, 56, 28]),
    ((1, 27, 27), [200, 150, 100]), ((1, 73, 73), [2664, 1332]), ((2, 16, 16), [256, 100, 60]),
])
def test_tome_is_tomes_algorithm(grid, rs):
    """ToMe as published, on odd and even grids over several layers: the same tokens in the same order,
    the same partition of the original patches and sizes, features to 1e-5."""
    for y, state, refs in _tome_chain(grid, 2, rs, seed=sum(grid) + len(rs)):
        assert state.spacing is None and state.lattice is None
        for b, (rx, rsize, rsource) in enumerate(refs):
            np.testing.assert_allclose(np.asarray(y[b]), rx, rtol=1e-5, atol=1e-5)
            np.testing.assert_array_equal(np.asarray(state.size[b]), rsize)
            np.testing.assert_array_equal(np.asarray(state.source[b]), rsource.argmax(0))
            assert (rsource.sum(0) == 1).all()  # every patch in exactly one token
            root = np.asarray(state.root[b])  # each token's root is one of its own patches
            assert (rsource[np.arange(len(root)), root] == 1).all()


def test_tome_ties_take_the_lowest_index():
    """Identical keys: every score ties, so the first r sources merge, each into the first destination."""
    x = jnp.arange(10.0).reshape(1, 10, 1)
    y, state = sm.merge(x, jnp.ones((1, 10, 4)), sm.init_state(1, (1, 2, 5)), 3, sm.tome_config())
    # sources 0 2 4 6 8, destinations 1 3 5 7 9: sources 0, 2, 4 merge into 1; 6 and 8 stay, in that order
    np.testing.assert_array_equal(np.asarray(state.source[0]), [2, 2, 2, 3, 2, 4, 0, 5, 1, 6])
    np.testing.assert_allclose(np.asarray(y[0, :, 0]), [6, 8, (0 + 1 + 2 + 4) / 4, 3, 5, 7, 9])


def test_tome_caps_and_errors():
    grid = (1, 15, 15)
    x = jnp.ones((1, 225, 4))
    with pytest.raises(ValueError, match=r"r=113 is outside \[0, 112\]: ToMe's split merges at most half of the 225"):
        sm.merge(x, x, sm.init_state(1, grid), 113, sm.tome_config())
    _, state = sm.merge(x, x, sm.init_state(1, grid), 112, sm.tome_config())
    with pytest.raises(ValueError, match="cannot follow ToMe's bipartite split"):
        sm.merge(x[:, :113], x[:, :113], state, 10, sm.MergeConfig())
    with pytest.raises(ValueError, match="has no anchor lattice: window must be None"):
        sm.MergeConfig(stride=None, window=1)
    with pytest.raises(ValueError, match="has no anchor lattice"):
        sm.MergeConfig(stride=None, random_anchor=True)
    with pytest.raises(ValueError, match="layer 1: r=57 is above the cap 56 .*ToMe's split merges at most half"):
        sm.MergeSchedule.uniform(sm.tome_config(), [0, 1], [112, 57]).plan(grid, 2)


def test_tome_under_jit_vmap_and_grad():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((3, 2, 35, 4)), jnp.float32)
    config, state = sm.tome_config(), sm.init_state(2, (1, 5, 7))
    step = jax.jit(lambda x: sm.merge(x, x, state, 12, config)[0])
    np.testing.assert_allclose(jax.vmap(step)(x)[1], step(x[1]), rtol=1e-6)
    grad = jax.grad(lambda x: step(x).sum())(x[0])
    assert grad.shape == x[0].shape and np.isfinite(np.asarray(grad)).all()
    np.testing.assert_allclose(np.asarray(grad).sum(), 2 * 23 * 4, rtol=1e-5)  # each output's mean: weights sum to 1
    y16 = sm.merge(x[0].astype(jnp.bfloat16), x[0], state, 12, config)[0]
    assert y16.dtype == jnp.bfloat16


def test_r_zero_is_identity():
    x = jax.random.normal(jax.random.key(0), (2, 12, 5))
    state = sm.init_state(2, (1, 3, 4))
    y, new = sm.merge(x, x, state, 0, sm.MergeConfig(sigma=1.0))
    assert y is x and new is state


@settings(max_examples=10)
@given(merge_cases(max_steps=2))
def test_independent_of_batch_neighbours(case):
    """Batched merging equals merging each example alone, and merge vmaps over an outer axis."""
    rng = np.random.default_rng(case["seed"])
    batch, grid = 3, case["grid"]
    x, _ = _inputs(rng, batch, math.prod(grid), case["dim"], case["heads"])
    keys_per_step = []
    together, state = jnp.asarray(x), sm.init_state(batch, grid)
    for config, r in case["steps"]:
        _, keys = _inputs(rng, batch, together.shape[1], case["dim"], case["heads"])
        keys_per_step.append(keys)
        together, state = sm.merge(together, jnp.asarray(keys), state, r, config)

    def alone(x1, keys_list):
        y, s = x1[None], sm.init_state(1, grid)
        for (config, r), k in zip(case["steps"], keys_list):
            y, s = sm.merge(y, k[None], s, r, config)
        return y[0], s.source[0]

    for b in range(batch):
        y, source = alone(jnp.asarray(x[b]), [jnp.asarray(k[b]) for k in keys_per_step])
        np.testing.assert_allclose(y, together[b], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(source, state.source[b])
    y, source = jax.vmap(alone)(jnp.asarray(x), [jnp.asarray(k) for k in keys_per_step])
    np.testing.assert_allclose(y, together, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(source, state.source)


@settings(max_examples=15)
@given(merge_cases(max_steps=1, prior=True, window=False), st.integers(1, 12))
def test_window_equals_dense_when_it_covers_the_prior(case, width):
    grid = (case["grid"][0], case["grid"][1] + width, case["grid"][2] + width)
    config, _ = case["steps"][0]
    state = sm.init_state(case["batch"], grid)
    rng = np.random.default_rng(case["seed"])
    x, keys = _inputs(rng, case["batch"], math.prod(grid), case["dim"], case["heads"])
    windowed = dataclasses.replace(config, window=sm.covering_window(config, grid))
    r = sm.max_merge(state, config) // 2
    yd, sd = sm.merge(jnp.asarray(x), jnp.asarray(keys), state, r, config)
    yw, sw = sm.merge(jnp.asarray(x), jnp.asarray(keys), state, r, windowed)
    np.testing.assert_array_equal(sd.source, sw.source)
    np.testing.assert_allclose(yd, yw, rtol=1e-6, atol=1e-6)


def test_window_is_local_and_smaller_than_dense():
    """A small window really restricts matching: it differs from dense without a prior."""
    grid = (1, 12, 12)
    state = sm.init_state(1, grid)
    x = jax.random.normal(jax.random.key(3), (1, 144, 8))
    dense = sm.MergeConfig(stride=(1, 2, 2))
    _, sd = sm.merge(x, x, state, 60, dense)
    _, sw = sm.merge(x, x, state, 60, dataclasses.replace(dense, window=0))
    assert not np.array_equal(sd.source, sw.source)
    # With radius 0 every patch stays inside its own 2x2 cell.
    coords = sm.grid_coords(grid)
    anchor = coords[np.asarray(sw.root[0])[np.asarray(sw.source[0])]]
    np.testing.assert_array_equal(anchor[:, 1:] // 2, coords[:, 1:] // 2)


@pytest.mark.parametrize("sigma", [0.4, 0.7])
def test_small_sigma_keeps_merges_local(sigma):
    """No merge reaches beyond the distance at which the prior outweighs any cosine gain."""
    grid = (1, 20, 20)
    state = sm.init_state(2, grid)
    x = jax.random.normal(jax.random.key(1), (2, 400, 16))
    config = sm.MergeConfig(stride=(1, 2, 2), sigma=sigma)
    y, state = sm.merge(x, x, state, 250, config)
    coords = sm.grid_coords(grid)
    # Own-cell anchor at <= sqrt(2) patches; a farther one needs d^2 < 2 + 4 sigma^2.
    bound = math.sqrt(2 + 4 * sigma**2)
    for b in range(2):
        reach = np.linalg.norm(coords - coords[np.asarray(state.root[b])[np.asarray(state.source[b])]], axis=-1)
        assert reach.max() <= bound + 1e-6
    # Without the prior the same merges reach much farther.
    _, free = sm.merge(x, x, sm.init_state(2, grid), 250, sm.MergeConfig(stride=(1, 2, 2)))
    reach = np.linalg.norm(coords - coords[np.asarray(free.root[0])[np.asarray(free.source[0])]], axis=-1)
    assert reach.max() > 3 * bound


def test_separate_frames_never_mix():
    grid = (3, 6, 6)
    x = jnp.tile(jax.random.normal(jax.random.key(2), (1, 1, 36, 4)), (1, 3, 1, 1)).reshape(1, 108, 4)
    config = sm.MergeConfig(stride=(1, 2, 2), separate_frames=True)
    _, state = sm.merge(x, x, sm.init_state(1, grid), 70, config)
    coords = sm.grid_coords(grid)
    anchor_t = coords[np.asarray(state.root[0])[np.asarray(state.source[0])], 0]
    np.testing.assert_array_equal(anchor_t, coords[:, 0])
    # Identical frames with a time-agnostic config merge across frames.
    _, mixed = sm.merge(x, x, sm.init_state(1, grid), 70, sm.MergeConfig(stride=(2, 2, 2)))
    anchor_t = coords[np.asarray(mixed.root[0])[np.asarray(mixed.source[0])], 0]
    assert (anchor_t != coords[:, 0]).any()


def test_random_anchor_offsets():
    """Each key draws one offset inside the cell; the result equals the reference with it."""
    grid = (1, 6, 9)
    config = sm.MergeConfig(stride=(1, 2, 3), random_anchor=True, sigma=1.5)
    rng = np.random.default_rng(0)
    x, keys = _inputs(rng, 1, 54, 4, None)
    seen = set()
    for seed in range(12):
        y, state = sm.merge(jnp.asarray(x), jnp.asarray(keys), sm.init_state(1, grid), 20, config, rng=jax.random.key(seed))
        matches = []
        for offset in np.ndindex(*config.stride):  # the first step's lattice is the grid
            example = {"x": x[0], "keys": keys[0], "size": np.ones(54), "pos": sm.grid_coords(grid),
                       "root": np.arange(54), "source": np.arange(54)}
            ref, _ = reference_step(example, grid, (1, 1, 1), 20, config, offset)
            if np.array_equal(ref["source"], np.asarray(state.source[0])):
                np.testing.assert_allclose(np.asarray(y[0]), ref["x"], rtol=1e-5, atol=1e-5)
                matches.append(offset)
        assert len(matches) == 1
        seen.add(matches[0])
    assert len(seen) > 2


def test_jit_grad_and_bfloat16():
    grid = (1, 6, 6)
    config = sm.MergeConfig(stride=(1, 2, 2), sigma=2.0, window=1)
    x = jax.random.normal(jax.random.key(0), (2, 36, 8))
    keys = jax.random.normal(jax.random.key(1), (2, 36, 2, 4))
    state = sm.init_state(2, grid)
    eager_y, eager_state = sm.merge(x, keys, state, 20, config)
    jit_y, jit_state = jax.jit(sm.merge, static_argnames=("r", "config"))(x, keys, state, 20, config)
    np.testing.assert_allclose(jit_y, eager_y, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(jit_state.source, eager_state.source)

    # d sum(w * merged) / dx_i = w[token of i] * size_i / size[token]: averaging weights.
    w = jax.random.normal(jax.random.key(2), (2, 16, 8))
    grad = jax.grad(lambda x: jnp.sum(w * sm.merge(x, keys, state, 20, config)[0]))(x)
    source = np.asarray(eager_state.source)
    share = 1.0 / np.take_along_axis(np.asarray(eager_state.size), source, 1)
    expected = np.take_along_axis(np.asarray(w), source[..., None], 1) * share[..., None]
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-6)

    y16, state16 = sm.merge(x.astype(jnp.bfloat16), keys.astype(jnp.bfloat16), state, 20, config)
    assert y16.dtype == jnp.bfloat16 and state16.size.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y16, np.float32), eager_y, rtol=0.02, atol=0.05)


def test_nan_keys_merge_last_and_attract_nothing():
    """Documented rule: NaN scores count as -inf."""
    grid = (1, 4, 8)
    x = jax.random.normal(jax.random.key(0), (1, 32, 4))
    keys = np.array(jax.random.normal(jax.random.key(1), (1, 32, 4)))
    config = sm.MergeConfig(stride=(1, 1, 2))  # anchors: odd columns
    state = sm.init_state(1, grid)
    bad_candidate, bad_anchor = 0, 3
    keys[0, bad_candidate] = np.nan
    keys[0, bad_anchor] = np.nan
    y, new = sm.merge(x, jnp.asarray(keys), state, 15, config)  # 15 of 16 candidates
    source = np.asarray(new.source[0])
    assert source[bad_candidate] >= 16  # the only candidate left unmerged
    assert (source == source[bad_anchor]).sum() == 1  # nobody merged into the NaN anchor
    assert np.isfinite(np.asarray(y)).all()
    # With every candidate merged, the NaN candidate falls back to the first anchor (dense).
    y, new = sm.merge(x, jnp.asarray(keys), state, 16, config)
    assert np.asarray(new.source[0])[bad_candidate] == 0
    assert np.isfinite(np.asarray(y)).all()


def test_nan_features_stay_in_their_group():
    """NaN in x does not change the matching (keys decide) and reaches only its own token."""
    x = np.array(jax.random.normal(jax.random.key(0), (1, 32, 4)))
    keys = jax.random.normal(jax.random.key(1), (1, 32, 4))
    state = sm.init_state(1, (1, 4, 8))
    _, clean = sm.merge(jnp.asarray(x), keys, state, 12, sm.MergeConfig())
    x[0, 5] = np.nan
    y, dirty = sm.merge(jnp.asarray(x), keys, state, 12, sm.MergeConfig())
    np.testing.assert_array_equal(clean.source, dirty.source)
    bad = np.isnan(np.asarray(y[0])).any(-1)
    assert np.flatnonzero(bad).tolist() == [int(dirty.source[0, 5])]


def test_matchers_agree_on_ties():
    """Both matchers take the lowest anchor index among equal scores."""
    kc = jnp.ones((3, 2)) / jnp.sqrt(2.0)
    ka = jnp.ones((4, 2)) / jnp.sqrt(2.0)
    pc = jnp.zeros((3, 3))
    pa = jnp.zeros((4, 3))
    config = sm.MergeConfig(window=(0, 1, 1))
    _, dense = dense_match(kc, pc, ka, pa, config)
    home = jnp.array([[0, 0, 0], [0, 1, 1], [0, 1, 0]])
    _, win = window_match(kc, pc, home, ka, pa, (1, 2, 2), config)
    np.testing.assert_array_equal(dense, [0, 0, 0])
    np.testing.assert_array_equal(win, [0, 0, 0])


def test_attention_bias_is_log_size():
    x = jax.random.normal(jax.random.key(0), (1, 16, 4))
    _, state = sm.merge(x, x, sm.init_state(1, (1, 4, 4)), 10, sm.MergeConfig())
    bias = sm.attention_bias(state)
    assert bias.shape == (1, 1, 1, 6)
    np.testing.assert_allclose(np.exp(bias[0, 0, 0]), state.size[0], rtol=1e-6)


def test_covering_window():
    assert sm.covering_window(sm.MergeConfig(stride=(1, 2, 2), sigma=1.0), (1, 16, 16)) == (0, 1, 1)
    # Without a prior the window must span the whole anchor lattice.
    assert sm.covering_window(sm.MergeConfig(stride=(1, 2, 2)), (2, 16, 16)) == (1, 7, 7)
    assert sm.covering_window(sm.MergeConfig(sigma=1.0, separate_frames=True), (3, 8, 8))[0] == 0


class TestBadInput:
    state = sm.init_state(2, (1, 4, 4))
    x = jnp.zeros((2, 16, 8))

    def test_r_above_cap_names_the_cap(self):
        with pytest.raises(ValueError, match=r"r=13 is outside \[0, 12\]"):
            sm.merge(self.x, self.x, self.state, 13, sm.MergeConfig())
        with pytest.raises(ValueError, match=r"r=-1"):
            sm.merge(self.x, self.x, self.state, -1, sm.MergeConfig())

    def test_r_must_be_static_int(self):
        with pytest.raises(ValueError, match="static Python int"):
            sm.merge(self.x, self.x, self.state, jnp.int32(3), sm.MergeConfig())
        with pytest.raises(ValueError, match="static Python int"):
            sm.merge(self.x, self.x, self.state, 2.0, sm.MergeConfig())

    def test_shapes_must_agree(self):
        with pytest.raises(ValueError, match="must agree on"):
            sm.merge(self.x, jnp.zeros((2, 15, 8)), self.state, 1, sm.MergeConfig())
        with pytest.raises(ValueError, match="state holds"):
            sm.merge(jnp.zeros((1, 16, 8)), jnp.zeros((1, 16, 8)), self.state, 1, sm.MergeConfig())
        with pytest.raises(ValueError, match=r"\(B, N, D\)"):
            sm.merge(jnp.zeros((16, 8)), jnp.zeros((16, 8)), self.state, 1, sm.MergeConfig())

    def test_state_coordinates_must_fit(self):
        bad = dataclasses.replace(self.state, pos=self.state.pos[:, :, :2])
        with pytest.raises(ValueError, match=r"state.pos must be \(2, 16, 3\)"):
            sm.merge(self.x, self.x, bad, 1, sm.MergeConfig())
        bad = dataclasses.replace(self.state, source=self.state.source[:, :10])
        with pytest.raises(ValueError, match=r"state.source must be \(2, 16\)"):
            sm.merge(self.x, self.x, bad, 1, sm.MergeConfig())

    def test_non_floating_inputs(self):
        with pytest.raises(ValueError, match="x must be a floating"):
            sm.merge(self.x.astype(jnp.int32), self.x, self.state, 1, sm.MergeConfig())
        with pytest.raises(ValueError, match="keys must be a floating"):
            sm.merge(self.x, self.x.astype(jnp.int32), self.state, 1, sm.MergeConfig())

    def test_rng_and_random_anchor_go_together(self):
        with pytest.raises(ValueError, match="needs a PRNG key"):
            sm.merge(self.x, self.x, self.state, 1, sm.MergeConfig(random_anchor=True))
        with pytest.raises(ValueError, match="would be ignored"):
            sm.merge(self.x, self.x, self.state, 1, sm.MergeConfig(), rng=jax.random.key(0))

    @pytest.mark.parametrize(
        "kwargs, message",
        [
            ({"sigma": 0.0}, "sigma must be a finite number > 0"),
            ({"sigma": -1.0}, "sigma must be a finite number > 0"),
            ({"sigma": float("inf")}, "sigma must be a finite number > 0"),
            ({"sigma_t": 0}, "sigma_t must be a finite number > 0"),
            ({"stride": (1, 0, 2)}, r"stride entries must be >= 1"),
            ({"stride": (2, 2)}, "stride must be an int or three ints"),
            ({"window": -1}, "window entries must be >= 0"),
            ({"stride": (2, 2, 2), "separate_frames": True}, r"needs stride\[0\] == 1"),
            ({"random_anchor": 1}, "random_anchor must be a bool"),
        ],
    )
    def test_config_errors(self, kwargs, message):
        with pytest.raises(ValueError, match=message):
            sm.MergeConfig(**kwargs)

    def test_stride_cannot_refine_the_lattice(self):
        x, state = sm.merge(self.x, self.x, self.state, 8, sm.MergeConfig(stride=(1, 2, 2)))
        with pytest.raises(ValueError, match=r"must be a multiple of the current anchor spacing \(1, 2, 2\)"):
            sm.merge(x, x, state, 1, sm.MergeConfig(stride=(1, 1, 2)))
        with pytest.raises(ValueError, match="multiple of the current anchor spacing"):
            sm.merge(x, x, state, 1, sm.MergeConfig(stride=(1, 3, 3)))

    def test_grid_and_batch(self):
        with pytest.raises(ValueError, match="grid must be three positive ints"):
            sm.init_state(1, (1, 0, 4))
        with pytest.raises(ValueError, match="grid must be three positive ints"):
            sm.init_state(1, (4, 4))
        with pytest.raises(ValueError, match="batch must be an int >= 1"):
            sm.init_state(0, (1, 4, 4))

    def test_unmerge_shape(self):
        with pytest.raises(ValueError, match="x must be"):
            sm.unmerge(jnp.zeros((2, 5, 3)), self.state)

    def test_pool_averages_each_tokens_patches(self):
        """pool inverts unmerge, and gives each token the plain mean of the patches it holds."""
        x = jax.random.normal(jax.random.key(0), (1, 64, 4))
        for config in (sm.MergeConfig(stride=(1, 2, 2), sigma=1.5), sm.tome_config()):
            merged, state = sm.merge(x, x, sm.init_state(1, (1, 8, 8)), 24, config)
            np.testing.assert_allclose(sm.pool(sm.unmerge(merged, state), state), merged, atol=1e-6)
            pooled, source = np.asarray(sm.pool(x, state))[0], np.asarray(state.source)[0]
            for j in (0, 7, 39):
                np.testing.assert_allclose(pooled[j], np.asarray(x)[0, source == j].mean(axis=0), atol=1e-6)
            grads = jax.grad(lambda v: sm.pool(v, state).sum())(x)  # each patch counts 1 / its group's size
            np.testing.assert_allclose(grads[0, :, 0], 1 / np.asarray(state.size)[0, source], atol=1e-6)
        with pytest.raises(ValueError, match="x0 must be"):
            sm.pool(jnp.zeros((1, 5, 3)), state)

    def test_non_dividing_stride_uses_partial_cells(self):
        """Documented padding rule: a 5x5 grid with stride 2 has 3x3 cells, border cells partial."""
        state = sm.init_state(1, (1, 5, 5))
        x = jax.random.normal(jax.random.key(0), (1, 25, 4))
        config = sm.MergeConfig(stride=(1, 2, 2))
        assert sm.max_merge(state, config) == 25 - 9
        _, new = sm.merge(x, x, state, 16, config)
        # Anchors at the centre offset 1 in full cells, clipped to the last row/column in partial ones.
        rows, cols = np.divmod(np.sort(np.asarray(new.root[0])), 5)
        assert set(rows.tolist()) == {1, 3, 4} and set(cols.tolist()) == {1, 3, 4}


def test_raster_order_permutes_tokens_and_state_together():
    """After ST-Merge (lattice first, candidates after) and after ToMe: the tokens come out in their centroids'
    raster order, unmerge and pool give what they gave, and nothing but the order changes."""
    grid = (1, 8, 8)
    key = jax.random.key(3)
    x = jax.random.normal(key, (2, 64, 6))
    keys = jax.random.normal(jax.random.fold_in(key, 1), (2, 64, 6))
    for config, r in [(sm.MergeConfig(sigma=2.0, window=2), 40), (sm.tome_config(), 20)]:
        merged, state = sm.merge(x, keys, sm.init_state(2, grid), r, config)
        ordered, new = sm.raster_order(merged, state)
        cell = np.round(np.asarray(new.pos)).astype(int)
        raster = cell[..., 1] * 8 + cell[..., 2]
        assert (np.diff(raster, axis=1) >= 0).all()
        np.testing.assert_array_equal(sm.unmerge(ordered, new), sm.unmerge(merged, state))
        np.testing.assert_allclose(sm.pool(sm.unmerge(merged, state), new), ordered, atol=1e-5)
        np.testing.assert_array_equal(np.sort(np.asarray(new.size), 1), np.sort(np.asarray(state.size), 1))
        assert new.spacing is None  # no lattice heads the sequence any more
    with pytest.raises(ValueError, match="x must be \\(B, N, ...\\)"):
        sm.raster_order(x[:, :10], state)
