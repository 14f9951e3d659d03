"""ST-Merge as static-shape JAX ops: queue partition, prior-weighted matching, top-r, merge.

Pure functions on arrays (no flax); every shape depends only on static Python values,
so a merge step runs under `jax.jit`, `jax.vmap` and `jax.grad` inside any model.

Token layout. After any number of merge steps the N tokens of an example are ordered
as [anchor lattice | free tokens]: the first L = prod(lattice) tokens are the anchors
of the previous steps, a regular lattice with lattice = ceil(grid / spacing) in raster
order; the rest are the candidates that stayed unmerged. At the start the lattice is
the patch grid itself (spacing 1, no free tokens).

One step with `MergeConfig.stride` s (the anchor spacing in patches, a multiple of
the current spacing; their ratio is the step's stride on the current lattice):
  1. Queue partition: the lattice is cut into cells of s / spacing lattice tokens; the
     token at the cell centre (or at a random offset) is an anchor (destination), all
     others, free tokens included, are candidates (sources). A border cell that the
     stride does not fill is partial and its anchor offset is clipped into it.
  2-3. Matching: each candidate picks the anchor with the highest `match_score`
     (cosine of head-averaged keys plus the log of the Gaussian prior), among all
     anchors (dense) or among the anchors of the cells within `window` of its own.
  4. Top-r: the r candidates with the best scores merge (`jax.lax.top_k`).
  5. Merge: each anchor becomes the size-weighted mean of itself and the candidates
     that chose it (scatter-add); sizes add up, positions become the centroid.
  6. The anchors form the next lattice (spacing s), the unmerged candidates the free
     tokens; the source map is composed.
Anchors stay and candidates move into them: that is what allows a one-to-many merge
that removes up to (K-1)/K of the tokens in one step (ToMe's bipartite split: 1/2).
With the same stride at every step the anchors stay the same and the candidates
drain into them over the layers.

ToMe as published (`MergeConfig(stride=None)`, `tome_config()`; Bolya et al., "Token
Merging: Your ViT but Faster", ICLR 2023, facebookresearch/ToMe `bipartite_soft_matching`)
has no lattice: each step splits the current sequence, whatever its order, into sources
(even positions) and destinations (odd positions), every source picks its most similar
destination, the r sources with the best scores merge, and the sequence becomes
[unmerged sources by falling score | destinations in order]. After such a step the state
has no anchor lattice (`spacing` None) and only ToMe steps can follow.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.positions import centroid_raster, check_grid, grid_coords
from stmerge_jax.schedule import MergeConfig, Triple, lattice_stride, step_cap, window_radius


@dataclasses.dataclass(frozen=True)
class MergeState:
    """What travels beside the tokens (a pytree; `grid` and `spacing` are static).

    Attributes:
      size: float32 (B, N) number of original patches each token stands for.
      pos: float32 (B, N, 3) size-weighted centroid (t, y, x) of those patches.
      root: int32 (B, N) raster index of the patch that anchors each token.
      source: int32 (B, N0) index of the token now holding each original patch.
      grid: (T, H, W) original patch grid, N0 = T*H*W.
      spacing: (t, y, x) spacing of the anchor lattice in patches (the stride of the
        last step that merged, (1, 1, 1) before any); None after a ToMe step, whose
        token order is no lattice.
    """

    size: jax.Array
    pos: jax.Array
    root: jax.Array
    source: jax.Array
    grid: Triple
    spacing: Triple | None = (1, 1, 1)

    @property
    def lattice(self) -> Triple | None:
        """Shape of the anchor lattice that heads the token sequence (None after a ToMe step)."""
        if self.spacing is None:
            return None
        return tuple(-(-g // s) for g, s in zip(self.grid, self.spacing))

    @property
    def num_tokens(self) -> int:
        return self.size.shape[1]


jax.tree_util.register_dataclass(
    MergeState, data_fields=["size", "pos", "root", "source"], meta_fields=["grid", "spacing"]
)


def init_state(batch: int, grid: Triple) -> MergeState:
    """The state of an unmerged (B, T*H*W) token sequence in raster order over `grid`."""
    grid = check_grid(grid)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an int >= 1, got {batch!r}")
    n0 = math.prod(grid)
    index = jnp.broadcast_to(jnp.arange(n0, dtype=jnp.int32), (batch, n0))
    return MergeState(
        size=jnp.ones((batch, n0), jnp.float32),
        pos=jnp.broadcast_to(jnp.asarray(grid_coords(grid)), (batch, n0, 3)),
        root=index,
        source=index,
        grid=grid,
    )


def queue_partition(lattice: Triple, num_tokens: int, stride: Triple, offset) -> tuple[jax.Array, jax.Array]:
    """Anchor and candidate slots of one step.

    Args:
      lattice: shape of the anchor lattice heading the sequence.
      num_tokens: N, lattice tokens plus free tokens.
      stride: cell size (st, sy, sx) in lattice tokens.
      offset: (3,) anchor offset inside each cell, each entry < stride (ints or an int array).
    Returns:
      anchors: int32 (Na,) slots, raster order over the new lattice ceil(lattice / stride).
      candidates: int32 (N - Na,) slots: the lattice's non-anchors in order, then the free tokens.
    """
    per_axis = [
        jnp.minimum(jnp.arange(-(-size // step)) * step + offset[axis], size - 1)
        for axis, (size, step) in enumerate(zip(lattice, stride))
    ]
    _, rows, cols = lattice
    at, ay, ax = per_axis
    anchors = ((at[:, None, None] * rows + ay[None, :, None]) * cols + ax[None, None, :]).ravel()
    num_lattice = math.prod(lattice)
    is_anchor = jnp.zeros(num_lattice, bool).at[anchors].set(True)
    others = jnp.nonzero(~is_anchor, size=num_lattice - anchors.size)[0]
    candidates = jnp.concatenate([others, jnp.arange(num_lattice, num_tokens)])
    return anchors.astype(jnp.int32), candidates.astype(jnp.int32)


def match_score(cos: jax.Array, delta: jax.Array, config: MergeConfig) -> jax.Array:
    """Score of merging a candidate into an anchor; the one place that defines matching.

    score = cos - dy^2 / (2 sigma^2) - dx^2 / (2 sigma^2) - dt^2 / (2 sigma_t^2)
          = log(exp(cos - 1) * w) + 1,   w = the Gaussian prior.
    The paper's S' = cos * w would let a negative cosine times a small w beat a
    near token, so we weight exp(cos - 1) instead: positive, increasing in cos and
    equal to cos to first order where it matters (cos near 1). Hence a nearer anchor
    never scores lower than a farther one with the same cosine. Pairs across frames
    score -inf when frames are kept apart; NaN scores (NaN or inf keys) count as -inf.

    Args:
      cos: (...) cosine similarity of the keys.
      delta: (..., 3) candidate position minus anchor position, (t, y, x).
    """
    score = cos
    if config.sigma is not None:
        score = score - (delta[..., 1] ** 2 + delta[..., 2] ** 2) / (2.0 * config.sigma**2)
    if config.sigma_t is not None:
        score = score - delta[..., 0] ** 2 / (2.0 * config.sigma_t**2)
    if config.separate_frames:
        score = jnp.where(delta[..., 0] != 0, -jnp.inf, score)
    return jnp.where(jnp.isnan(score), -jnp.inf, score)


def dense_match(kc, pc, ka, pa, config: MergeConfig) -> tuple[jax.Array, jax.Array]:
    """Best anchor of every candidate against all anchors, O(Nc * Na * C).

    Args:
      kc, pc: (Nc, C) unit keys and (Nc, 3) positions of the candidates.
      ka, pa: (Na, C), (Na, 3) of the anchors.
    Returns:
      best score (Nc,) and chosen anchor (Nc,) (lowest index among ties).
    """
    score = match_score(kc @ ka.T, pc[:, None, :] - pa[None, :, :], config)
    choice = jnp.argmax(score, axis=-1)
    return jnp.take_along_axis(score, choice[:, None], axis=-1)[:, 0], choice


def window_match(kc, pc, home, ka, pa, lattice: Triple, config: MergeConfig) -> tuple[jax.Array, jax.Array]:
    """Best anchor of every candidate among the anchors near its cell, O(Nc * window * C).

    Args:
      kc, pc, ka, pa: as in `dense_match`.
      home: int (Nc, 3) cell of each candidate in the anchor lattice.
      lattice: shape of the anchor lattice (Na = prod(lattice), raster order).
    Returns:
      as `dense_match`; the same result wherever the best anchor lies in the window.
    """
    radius = window_radius(config.window, lattice)
    offsets = np.stack(np.meshgrid(*[np.arange(-w, w + 1) for w in radius], indexing="ij"), -1).reshape(-1, 3)
    shape = np.asarray(lattice)
    cells = home[:, None, :] + offsets[None]
    inside = jnp.all((cells >= 0) & (cells < shape), axis=-1)
    cells = jnp.clip(cells, 0, shape - 1)
    near = (cells[..., 0] * shape[1] + cells[..., 1]) * shape[2] + cells[..., 2]  # (Nc, W), ascending where inside
    cos = jnp.einsum("nc,nwc->nw", kc, ka[near])
    score = jnp.where(inside, match_score(cos, pc[:, None, :] - pa[near], config), -jnp.inf)
    # A candidate that scores -inf everywhere (NaN keys) takes the first anchor inside its window.
    best = jnp.where(jnp.all(score == -jnp.inf, axis=-1), jnp.argmax(inside, axis=-1), jnp.argmax(score, axis=-1))
    best = best[:, None]
    return jnp.take_along_axis(score, best, axis=-1)[:, 0], jnp.take_along_axis(near, best, axis=-1)[:, 0]


def max_merge(state: MergeState, config: MergeConfig) -> int:
    """The largest r that one step with this config can take from this state."""
    return step_cap(state.grid, state.num_tokens, state.spacing, config)[0]


def merge(
    x: jax.Array, keys: jax.Array, state: MergeState, r: int, config: MergeConfig, rng: jax.Array | None = None
) -> tuple[jax.Array, MergeState]:
    """One merge step: remove r tokens by merging candidates into anchors (or ToMe's sources into its
    destinations, with `config.stride` None).

    Args:
      x: (B, N, D) float tokens.
      keys: (B, N, C) or (B, N, H, Dh) float attention keys of the same layer
        (averaged over heads, then L2-normalised; matching runs in float32).
      state: merge state of x.
      r: static number of tokens to remove, 0 <= r <= `max_merge(state, config)`.
      config: static `MergeConfig`.
      rng: PRNG key, required exactly when config.random_anchor.
    Returns:
      (B, N - r, D) tokens in x.dtype and the new state. r=0 returns the inputs.
    """
    _check_merge_args(x, keys, state, r, config, rng)
    if r == 0:
        return x, state
    if config.bipartite:
        return _bipartite_merge(x, keys, state, int(r), config)
    return _merge(x, keys, state, int(r), config, rng)


def unit_keys(keys: jax.Array) -> jax.Array:
    """(B, N, C) or (B, N, H, Dh) keys -> (B, N, C') float32, averaged over heads and L2-normalised."""
    metric = keys.astype(jnp.float32)
    if metric.ndim == 4:
        metric = metric.mean(axis=2)
    # A zero key has no direction: its cosine with everything is 0.
    return metric * jax.lax.rsqrt(jnp.maximum(jnp.sum(metric * metric, -1, keepdims=True), 1e-24))


def _weighted_merge(x, size, pos, src, dst, into):
    """One example's size-weighted means of the tokens `into` (destinations) with the tokens `src` merging
    into them (`dst`: their slots among `into`): float32 features, summed sizes, centroids."""
    weight = size[:, None]
    xw, pw = x.astype(jnp.float32) * weight, pos * weight
    sum_x = xw[into].at[dst].add(xw[src])
    sum_p = pw[into].at[dst].add(pw[src])
    sum_s = size[into].at[dst].add(size[src])
    return sum_x / sum_s[:, None], sum_s, sum_p / sum_s[:, None]


@functools.partial(jax.jit, static_argnames=("r", "config"))
def _bipartite_merge(x, keys, state: MergeState, r: int, config: MergeConfig):
    """ToMe's step after validation: sources at even positions, destinations at odd ones."""
    n = state.num_tokens
    sources, dests = jnp.arange(0, n, 2), jnp.arange(1, n, 2)
    metric = unit_keys(keys)

    def one(x, k, size, pos, root, source):
        score = match_score(k[sources] @ k[dests].T, pos[sources][:, None] - pos[dests][None], config)
        choice = jnp.argmax(score, axis=-1)  # the lowest destination among ties
        best = jnp.take_along_axis(score, choice[:, None], axis=-1)[:, 0]
        _, order = jax.lax.top_k(best, sources.size)  # falling score, the lowest source first among ties
        merged, unmerged = order[:r], order[r:]
        dst = choice[merged]
        mean_x, sum_s, mean_p = _weighted_merge(x, size, pos, sources[merged], dst, dests)
        kept = sources[unmerged]
        u = kept.size
        new_index = (
            jnp.zeros(n, jnp.int32)
            .at[kept].set(jnp.arange(u, dtype=jnp.int32))
            .at[dests].set(jnp.arange(u, u + dests.size, dtype=jnp.int32))
            .at[sources[merged]].set((u + dst).astype(jnp.int32))
        )
        return (
            jnp.concatenate([x[kept], mean_x.astype(x.dtype)]),
            jnp.concatenate([size[kept], sum_s]),
            jnp.concatenate([pos[kept], mean_p]),
            jnp.concatenate([root[kept], root[dests]]),
            new_index[source],
        )

    new_x, size, pos, root, source = jax.vmap(one)(x, metric, state.size, state.pos, state.root, state.source)
    return new_x, MergeState(size=size, pos=pos, root=root, source=source, grid=state.grid, spacing=None)


@functools.partial(jax.jit, static_argnames=("r", "config"))
def _merge(x, keys, state: MergeState, r: int, config: MergeConfig, rng):
    """`merge` after validation; compiled once per shape, r and config when called eagerly."""
    stride = lattice_stride(state.spacing, config.stride)
    if config.random_anchor:
        offset = jax.random.randint(rng, (3,), 0, jnp.asarray(stride))
    else:
        offset = jnp.asarray([s // 2 for s in stride])
    anchors, candidates = queue_partition(state.lattice, state.num_tokens, stride, offset)
    spacing = config.stride
    new_lattice = tuple(-(-g // s) for g, s in zip(state.grid, spacing))
    metric = unit_keys(keys)

    def one(x, k, size, pos, root, source):
        ka, pa, kc, pc = k[anchors], pos[anchors], k[candidates], pos[candidates]
        if config.window is None:
            best, choice = dense_match(kc, pc, ka, pa, config)
        else:
            root_tyx = jnp.stack(jnp.unravel_index(root[candidates], state.grid), -1)
            home = root_tyx // np.asarray(spacing)
            best, choice = window_match(kc, pc, home, ka, pa, new_lattice, config)
        _, merged = jax.lax.top_k(best, r)
        dst, src = choice[merged], candidates[merged]
        stays = jnp.ones(candidates.size, bool).at[merged].set(False)
        kept = candidates[jnp.nonzero(stays, size=candidates.size - r)[0]]

        mean_x, sum_s, mean_p = _weighted_merge(x, size, pos, src, dst, anchors)
        new_x = jnp.concatenate([mean_x.astype(x.dtype), x[kept]])
        new_index = (
            jnp.zeros(size.shape, jnp.int32)
            .at[anchors].set(jnp.arange(anchors.size, dtype=jnp.int32))
            .at[src].set(dst.astype(jnp.int32))
            .at[kept].set(jnp.arange(anchors.size, anchors.size + kept.size, dtype=jnp.int32))
        )
        return (
            new_x,
            jnp.concatenate([sum_s, size[kept]]),
            jnp.concatenate([mean_p, pos[kept]]),
            jnp.concatenate([root[anchors], root[kept]]),
            new_index[source],
        )

    new_x, size, pos, root, source = jax.vmap(one)(x, metric, state.size, state.pos, state.root, state.source)
    return new_x, MergeState(size=size, pos=pos, root=root, source=source, grid=state.grid, spacing=spacing)


def unmerge(x: jax.Array, state: MergeState) -> jax.Array:
    """Broadcast merged tokens back to the original grid: (B, N, ...) -> (B, N0, ...)."""
    if x.ndim < 2 or x.shape[:2] != state.size.shape:
        raise ValueError(f"x must be (B, N, ...) with (B, N) = {state.size.shape}, got {x.shape}")
    index = state.source.reshape(state.source.shape + (1,) * (x.ndim - 2))
    return jnp.take_along_axis(x, index, axis=1)


def pool(x0: jax.Array, state: MergeState) -> jax.Array:
    """Average features of the original patches over the merge's groups: (B, N0, ...) -> (B, N, ...).

    Token j gets the mean of the patches it holds (`source == j`); the inverse of `unmerge` on merged
    tokens (pool(unmerge(x, state), state) == x). Features of a clean (unmerged) model pooled this way
    are what merging would give if it changed nothing but the token count.
    """
    if x0.ndim < 2 or x0.shape[:2] != state.source.shape:
        raise ValueError(f"x0 must be (B, N0, ...) with (B, N0) = {state.source.shape}, got {x0.shape}")
    n = state.num_tokens
    sums = jax.vmap(lambda v, s: jax.ops.segment_sum(v.astype(jnp.float32), s, num_segments=n))(x0, state.source)
    return (sums / state.size.reshape(state.size.shape + (1,) * (x0.ndim - 2))).astype(x0.dtype)


def raster_order(x: jax.Array, state: MergeState) -> tuple[jax.Array, MergeState]:
    """The same tokens reordered by the raster index of their centroid's patch (ties keep their order).

    A lattice step leaves its anchors first and the surviving candidates after them, ToMe its own order; a model
    that reads the tokens as a sequence (a decoder's positions) expects the raster order its patches had.
    Args: x (B, N, ...) merged tokens and their state. Returns the permuted tokens and state (source remapped),
    so that unmerge and pool give what they gave.
    """
    if x.ndim < 2 or x.shape[:2] != state.size.shape:
        raise ValueError(f"x must be (B, N, ...) with (B, N) = {state.size.shape}, got {x.shape}")
    order = jnp.argsort(centroid_raster(state.pos, state.grid), axis=1, stable=True)  # (B, N): new slot -> old token
    rank = jnp.argsort(order, axis=1)  # old token -> new slot
    take = lambda a: jnp.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
    new = MergeState(size=take(state.size), pos=take(state.pos), root=take(state.root),
                     source=jnp.take_along_axis(rank, state.source, axis=1), grid=state.grid, spacing=None)
    return take(x), new


def attention_bias(state: MergeState) -> jax.Array:
    """Proportional attention (ToMe): log(size) added to the logits, (B, 1, 1, N)."""
    return jnp.log(state.size)[:, None, None, :]


def _check_merge_args(x, keys, state, r, config, rng) -> None:
    if not isinstance(config, MergeConfig):
        raise ValueError(f"config must be a MergeConfig, got {type(config).__name__}")
    if not isinstance(state, MergeState):
        raise ValueError(f"state must be a MergeState, got {type(state).__name__}")
    if getattr(x, "ndim", None) != 3 or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"x must be a floating (B, N, D) array, got {getattr(x, 'dtype', type(x))} {getattr(x, 'shape', '')}")
    if getattr(keys, "ndim", None) not in (3, 4) or not jnp.issubdtype(keys.dtype, jnp.floating):
        raise ValueError(
            f"keys must be a floating (B, N, C) or (B, N, H, Dh) array, got {getattr(keys, 'dtype', type(keys))} "
            f"{getattr(keys, 'shape', '')}"
        )
    if keys.shape[:2] != x.shape[:2]:
        raise ValueError(f"keys {keys.shape} and x {x.shape} must agree on (B, N)")
    if state.size.shape != x.shape[:2]:
        raise ValueError(f"state holds (B, N) = {state.size.shape} tokens but x is {x.shape}")
    b, n = x.shape[:2]
    expected = {"pos": (b, n, 3), "root": (b, n), "source": (b, math.prod(state.grid))}
    for name, shape in expected.items():
        if getattr(state, name).shape != shape:
            raise ValueError(f"state.{name} must be {shape} for x {x.shape} on grid {state.grid}, "
                             f"got {getattr(state, name).shape}")
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)):
        raise ValueError(f"r must be a static Python int, got {r!r}")
    cap = max_merge(state, config)
    if not 0 <= r <= cap:
        if config.bipartite:
            raise ValueError(f"r={r} is outside [0, {cap}]: ToMe's split merges at most half of the "
                             f"{state.num_tokens} tokens")
        raise ValueError(
            f"r={r} is outside [0, {cap}]: {state.num_tokens} tokens with stride {config.stride} on the "
            f"{state.lattice} anchor lattice keep {state.num_tokens - cap} anchors"
        )
    if config.random_anchor and rng is None:
        raise ValueError("config.random_anchor=True needs a PRNG key: merge(..., rng=key)")
    if not config.random_anchor and rng is not None:
        raise ValueError("rng was given but config.random_anchor is False; it would be ignored")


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
