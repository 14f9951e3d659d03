"""A Qwen2.5-VL-style vision encoder for video (a RoPE ViT) with ST-Merge in its full-attention layers.

Written from Qwen2.5-VL's published description (the 7B's vision tower is `VARIANTS["7B"]`):
  - patches over 2 frames x 14 x 14 px (a Conv3d without bias): T frames make T/2 temporal slices;
  - 2-D rotary embeddings in every head on the patch's (row, column): half of the frequency pairs
    rotate with the row, half with the column, theta 10000 (`positions.rope_2d`); the pairs are
    (i, i + head_dim/2) (the "rotate half" layout);
  - pre-norm blocks with RMSNorm (eps 1e-6), one qkv projection with bias, a SwiGLU MLP;
  - window attention (8 x 8 patches) in most layers, full attention in a few (7B: 7, 15, 23, 31);
  - the final 2 x 2 patch merger: RMSNorm, the four tokens of each 2 x 2 group concatenated, an MLP
    (Linear, GELU, Linear) to the language model's width.
Parameter names follow the published module names: `patch_embed/proj`, `blocks_{i}/{norm1, attn/{qkv,
proj}, norm2, mlp/{gate_proj, up_proj, down_proj}}`, `merger/{ln_q, mlp_0, mlp_2}`.

Across frames. As in Qwen2.5-VL, attention stays inside a temporal slice: full-attention layers attend
over the slice, window layers over a window of it; the language model is what relates the slices.
Merging may join tokens of different slices (the temporal prior), and a merged token then belongs to
every slice (and window) that its patches come from: it attends to, and is seen by, the tokens of all
of them. Proportional attention (ToMe's log-size bias) counts, for each query, only the key's patches
that lie in the query's slices (windows): a background patch merged over two slices still counts once
for a query of one slice, as it did before the merge, so merging duplicate slices is exact (tested).
Unmerged tokens belong to one slice and one window, so without merging this is exactly Qwen2.5-VL's
attention.

Merging (`MergeSchedule`) runs only in full-attention layers (window layers see one window and cannot
compare tokens across windows), between attention and MLP, matching on that layer's keys before the
rotation (their content, not their position). The unit a merge moves is set by `merge_unit`:
  - "group" (default): the 2 x 2 groups of the patch merger. Matching compares groups (the four
    tokens' keys side by side), a merged group is the size-weighted mean of its groups token by
    token, so groups stay whole through the later layers and the merger turns each remaining group
    into one output token: the language model receives the merged tokens.
  - "token": single patches. The merger needs whole groups, so the encoder's tokens are unmerged onto
    the patch grid before it: the encoder saves compute, the language model receives every group.
After a merge a token's rotary (cos, sin) are its sources' size-weighted mean renormalised per
frequency pair when the step's config has `positional_correction` (`merge.merged_rope`), and its
root (anchor) patch's otherwise (what merging a RoPE model naively gives); every later layer uses them.

Attention is computed blockwise while no token is merged (each slice or window one block, as a
varlen kernel would); after a merge the tokens no longer tile the grid, and attention is dense over
the example with the slice/window membership as a mask (`flops.rope_vit_flops` counts what is
computed).

Token layout: the units in raster order over the unit grid (T/2, rows, cols), the four tokens of a
group next to each other in (dy, dx) raster order, as Qwen2.5-VL orders its patches.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.merge import MergeState, init_state, merge, merged_rope, unmerge
from stmerge_jax.positions import rope_2d
from stmerge_jax.schedule import MergeSchedule, Triple

MERGE_UNITS = ("group", "token")


@dataclasses.dataclass(frozen=True)
class Config:
    """Sizes of the encoder (static).

    Attributes:
      width, depth, num_heads, mlp_dim: the transformer's; head_dim = width / num_heads, a multiple of 4.
      out_width: the language model's width (the patch merger's output).
      patch: spatial patch side in px; temporal_patch: frames per patch.
      merge_size: side of the patch merger's groups (2: 2 x 2 patches become one output token).
      window: side of the attention windows in patches, a multiple of merge_size.
      full_attention: the layers with full attention (the others use windows).
      theta: rotary base; eps: RMSNorm epsilon.
    """

    width: int = 1280
    depth: int = 32
    num_heads: int = 16
    mlp_dim: int = 3420
    out_width: int = 3584
    patch: int = 14
    temporal_patch: int = 2
    merge_size: int = 2
    window: int = 8
    full_attention: tuple[int, ...] = (7, 15, 23, 31)
    theta: float = 10000.0
    eps: float = 1e-6

    def __post_init__(self):
        for name in ("width", "depth", "num_heads", "mlp_dim", "out_width", "patch", "temporal_patch", "merge_size",
                     "window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"Config.{name} must be an int >= 1, got {value!r}")
        if self.width % self.num_heads or (self.width // self.num_heads) % 4:
            raise ValueError(f"width {self.width} / num_heads {self.num_heads} must be a whole multiple of 4 "
                             "(2-D RoPE splits each head's pairs between rows and columns)")
        if self.window % self.merge_size:
            raise ValueError(f"window {self.window} must be a multiple of merge_size {self.merge_size}")
        full = tuple(self.full_attention)
        if list(full) != sorted(set(full)) or any(not 0 <= i < self.depth for i in full):
            raise ValueError(f"full_attention must be distinct increasing layers in [0, {self.depth}), got {full}")
        object.__setattr__(self, "full_attention", full)

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


VARIANTS = {
    "7B": Config(),
    # Trained and evaluated on 2 CPU cores: a full-attention layer every third (the 7B: every eighth).
    "cpu": Config(width=128, depth=12, num_heads=4, mlp_dim=344, out_width=128, full_attention=(2, 5, 8, 11)),
    "smoke": Config(width=32, depth=4, num_heads=2, mlp_dim=64, out_width=32, patch=4, window=4,
                    full_attention=(1, 3)),
}


def unit_grid(config: Config, video_shape, merge_unit: str = "group") -> tuple[Triple, int]:
    """The merge units' grid (slices, rows, cols) and tokens per unit for a (B, T, H, W, 3) input; validates it."""
    if merge_unit not in MERGE_UNITS:
        raise ValueError(f"merge_unit must be one of {MERGE_UNITS}, got {merge_unit!r}")
    shape = tuple(video_shape)
    if len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"video must be (B, T, H, W, 3), got shape {shape}")
    _, t, h, w, _ = shape
    side = config.patch * config.merge_size
    if t % config.temporal_patch or h % side or w % side or min(t, h, w) == 0:
        raise ValueError(f"video of {t} frames of {h}x{w} px: frames must be a positive multiple of "
                         f"{config.temporal_patch} and sides of {side} px (patch {config.patch} x merge {config.merge_size})")
    slices, rows, cols = t // config.temporal_patch, h // config.patch, w // config.patch
    if merge_unit == "group":
        return (slices, rows // config.merge_size, cols // config.merge_size), config.merge_size**2
    return (slices, rows, cols), 1


def unit_rope(config: Config, grid: Triple, side: int) -> tuple[jax.Array, jax.Array]:
    """Rotary (cos, sin) of the units' tokens before any merge, float32 (N0, side^2 * head_dim/2).

    A unit is side x side patches (1: a patch, merge_size: a group); its tokens' tables side by side.
    """
    per_unit = side * side
    t, y, x = np.meshgrid(*[np.arange(g) for g in grid], indexing="ij")
    dy, dx = np.divmod(np.arange(per_unit), side)
    coords = np.stack(np.broadcast_arrays(t.reshape(-1, 1), y.reshape(-1, 1) * side + dy, x.reshape(-1, 1) * side + dx),
                      -1).astype(np.float32)  # (N0, per_unit, 3): each token's patch (t, row, col)
    cos0, sin0 = rope_2d(coords, config.head_dim, config.theta)
    return cos0.reshape(len(coords), -1), sin0.reshape(len(coords), -1)


def segments(grid: Triple, block: tuple[int, int]) -> np.ndarray:
    """int32 (N0,) the block (slice, window) of every unit in raster order; `block` is (rows, cols) in units."""
    t, y, x = np.meshgrid(*[np.arange(g) for g in grid], indexing="ij")
    per_row = -(-grid[2] // block[1])
    per_slice = -(-grid[1] // block[0]) * per_row
    return (t * per_slice + (y // block[0]) * per_row + x // block[1]).ravel().astype(np.int32)


def shared_patches(state: MergeState, seg0: np.ndarray) -> jax.Array:
    """float32 (B, N, N): the patches of key j in the blocks (slices or windows) where query i has patches.

    Zero where i and j share no block (they do not attend); log of it is the proportional-attention bias.
    seg0: int (N0,) the block of every original unit (`segments`).
    """
    b, n = state.size.shape
    count = jnp.zeros((b, n, int(seg0.max()) + 1), jnp.float32).at[jnp.arange(b)[:, None], state.source,
                                                                     seg0[None]].add(1.0)
    return jnp.einsum("bis,bjs->bij", (count > 0).astype(jnp.float32), count)


def rotate(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotary embedding of x (B, N, H, Dh) with cos, sin (B, N, Dh/2): pairs (i, i + Dh/2) turn by their angle."""
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    c, s = cos[:, :, None, :], sin[:, :, None, :]
    return jnp.concatenate([x1 * c - x2 * s, x2 * c + x1 * s], axis=-1).astype(x.dtype)


def blockwise_attention(q, k, v, grid: Triple, per_unit: int, block: tuple[int, int]) -> jax.Array:
    """Attention inside each (rows, cols) block of units of each slice, on unmerged tokens; (B, N, H, Dh)."""
    b, _, h, d = q.shape
    t, rows, cols = grid
    by, bx = block

    def split(a):  # (B, N, H, Dh) -> (B * blocks, tokens per block, H, Dh)
        a = a.reshape(b, t, rows // by, by, cols // bx, bx, per_unit, h, d).transpose(0, 1, 2, 4, 3, 5, 6, 7, 8)
        return a.reshape(-1, by * bx * per_unit, h, d)

    out = dense_attention(split(q), split(k), split(v))
    out = out.reshape(b, t, rows // by, cols // bx, by, bx, per_unit, h, d).transpose(0, 1, 2, 4, 3, 5, 6, 7, 8)
    return out.reshape(q.shape)


def dense_attention(q, k, v, bias=None) -> jax.Array:
    """Softmax attention (B, N, H, Dh) with an optional logit bias (B, N, N) (-inf: masked)."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / np.sqrt(q.shape[-1])
    if bias is not None:
        logits = logits + bias[:, None]
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", weights, v)


class PatchEmbed(nn.Module):
    """Conv3d over (temporal_patch, patch, patch) without bias: (B, T, H, W, 3) -> (B, T', rows, cols, D)."""

    config: Config

    @nn.compact
    def __call__(self, video):
        c = self.config
        size = (c.temporal_patch, c.patch, c.patch)
        return nn.Conv(c.width, size, strides=size, padding="VALID", use_bias=False, name="proj")(video)


class Attention(nn.Module):
    num_heads: int

    @nn.compact
    def __call__(self, x, cos, sin, attend):
        """x (B, N, D); attend(q, k, v) -> (B, N, H, Dh). Returns (B, N, D) and the keys before rotation."""
        b, n, d = x.shape
        q, k, v = jnp.moveaxis(nn.Dense(3 * d, name="qkv")(x).reshape(b, n, 3, self.num_heads, -1), 2, 0)
        y = attend(rotate(q, cos, sin), rotate(k, cos, sin), v)
        return nn.Dense(d, name="proj")(y.reshape(b, n, d)), k


class SwiGLU(nn.Module):
    mlp_dim: int

    @nn.compact
    def __call__(self, x):
        gate = nn.Dense(self.mlp_dim, name="gate_proj")(x)
        return nn.Dense(x.shape[-1], name="down_proj")(nn.silu(gate) * nn.Dense(self.mlp_dim, name="up_proj")(x))


class Block(nn.Module):
    """One pre-norm layer, split at the merge point: `attend`, then `feed_forward`."""

    config: Config

    def setup(self):
        self.norm1 = nn.RMSNorm(epsilon=self.config.eps)
        self.attn = Attention(self.config.num_heads)
        self.norm2 = nn.RMSNorm(epsilon=self.config.eps)
        self.mlp = SwiGLU(self.config.mlp_dim)

    def attend(self, x, cos, sin, attend):
        y, keys = self.attn(self.norm1(x), cos, sin, attend)
        return x + y, keys

    def feed_forward(self, x):
        return x + self.mlp(self.norm2(x))

    def __call__(self, x, cos, sin, attend):
        return self.feed_forward(self.attend(x, cos, sin, attend)[0])


class PatchMerger(nn.Module):
    """RMSNorm, each group's tokens concatenated, Linear-GELU-Linear: (B, M, g, D) -> (B, M, out_width)."""

    config: Config

    @nn.compact
    def __call__(self, groups):
        b, m, g, d = groups.shape
        x = nn.RMSNorm(epsilon=self.config.eps, name="ln_q")(groups).reshape(b, m, g * d)
        x = nn.gelu(nn.Dense(g * d, name="mlp_0")(x), approximate=False)
        return nn.Dense(self.config.out_width, name="mlp_2")(x)


class QwenViT(nn.Module):
    """The encoder: video (B, T, H, W, 3) in [-1, 1] -> (tokens (B, M, out_width), their MergeState, extras).

    The state of the output tokens is over the 2 x 2 groups' grid: its sizes (groups per token) and
    centroids are what a language model would place the tokens with. `extras` holds "encoded" (the
    encoder's tokens before the merger, (B, N, D)), "merge_state" (theirs, over the merge units), "rope"
    (their rotary (cos, sin), (B, N, head_dim/2) each) and "blocks" (each layer's output, unmerged onto
    the units' grid: (B, N0 * per_unit, D)).
    """

    config: Config = Config()
    schedule: MergeSchedule = MergeSchedule()
    merge_unit: str = "group"

    def check(self, video_shape) -> tuple[Triple, int]:
        """Validate the input shape and the schedule (merges in full-attention layers, within their caps)."""
        if not isinstance(self.schedule, MergeSchedule):
            raise ValueError(f"schedule must be a MergeSchedule, got {type(self.schedule).__name__}")
        if self.schedule.raster_output:
            raise ValueError("raster_output is SigLIP's: this encoder's tokens reach its merger as 2 x 2 groups")
        grid, per_unit = unit_grid(self.config, video_shape, self.merge_unit)
        window_layers = [s.layer for s in self.schedule.steps if s.r and s.layer not in self.config.full_attention]
        if window_layers:
            raise ValueError(f"merge layers {window_layers} use window attention; merging runs in the full-attention "
                             f"layers {list(self.config.full_attention)} (a window cannot compare tokens across windows)")
        self.schedule.plan(grid, self.config.depth)
        return grid, per_unit

    @nn.compact
    def __call__(self, video):
        c = self.config
        grid, per_unit = self.check(jnp.shape(video))
        video = jnp.asarray(video, jnp.float32)
        b = video.shape[0]
        x = PatchEmbed(c, name="patch_embed")(video)  # (B, T/2, rows, cols, D)
        side = c.merge_size if per_unit > 1 else 1
        t, gy, gx = grid
        x = x.reshape(b, t, gy, side, gx, side, c.width).transpose(0, 1, 2, 4, 3, 5, 6).reshape(b, -1, c.width)

        cos0, sin0 = unit_rope(c, grid, side)
        # the attention blocks in units: a slice in full-attention layers, a window in the others
        extent = {"full": (gy, gx), "window": (c.window // side, c.window // side)}
        seg0 = {kind: segments(grid, shape) for kind, shape in extent.items()}
        tiles = {kind: gy % by == 0 and gx % bx == 0 for kind, (by, bx) in extent.items()}
        state = init_state(b, grid)
        cos, sin = (jnp.broadcast_to(a.reshape(1, -1, c.head_dim // 2), (b, a.shape[0] * per_unit, c.head_dim // 2))
                    for a in (cos0, sin0))
        proportional, biases, extras = None, {}, {"blocks": {}}  # proportional: None until the first merge
        for layer in range(c.depth):
            kind = "full" if layer in c.full_attention else "window"
            if proportional is None and tiles[kind]:
                attend = functools.partial(blockwise_attention, grid=grid, per_unit=per_unit, block=extent[kind])
            else:
                if kind not in biases:
                    biases[kind] = _bias(shared_patches(state, seg0[kind]), bool(proportional), per_unit)
                attend = functools.partial(dense_attention, bias=biases[kind])
            block = Block(c, name=f"blocks_{layer}")
            x, keys = block.attend(x, cos, sin, attend)
            step = self.schedule.at(layer)
            if step is not None:
                n = x.shape[1] // per_unit
                unit_keys = keys.mean(axis=2).reshape(b, n, -1)  # heads averaged, the unit's tokens side by side
                units, state = merge(x.reshape(b, n, -1), unit_keys, state, step.r, step.config)
                x = units.reshape(b, -1, c.width)
                cos, sin = _unit_rope(cos0, sin0, state, step.config.positional_correction, b, c.head_dim)
                proportional, biases = step.config.proportional_attention, {}
            x = block.feed_forward(x)
            extras["blocks"][f"block{layer:02d}"] = unmerge(x.reshape(b, state.num_tokens, -1), state).reshape(b, -1, c.width)
        extras["encoded"], extras["merge_state"], extras["rope"] = x, state, (cos, sin)

        if self.merge_unit == "group":
            out_state = state
        else:  # whole 2 x 2 groups for the merger: back onto the patch grid, then grouped
            full = unmerge(x, state).reshape(b, t, gy // c.merge_size, c.merge_size, gx // c.merge_size, c.merge_size,
                                             c.width)
            x = full.transpose(0, 1, 2, 4, 3, 5, 6).reshape(b, -1, c.width)
            out_state = init_state(b, (t, gy // c.merge_size, gx // c.merge_size))
        groups = x.reshape(b, out_state.num_tokens, c.merge_size**2, c.width)
        return PatchMerger(c, name="merger")(groups), out_state, extras


def _bias(shared: jax.Array, proportional: bool, per_unit: int) -> jax.Array:
    """Logit bias (B, N, N) of the tokens from the units' shared patches (B, n, n): -inf where none."""
    bias = jnp.where(shared > 0, jnp.log(jnp.maximum(shared, 1.0)) if proportional else 0.0, -jnp.inf)
    return jnp.repeat(jnp.repeat(bias, per_unit, axis=1), per_unit, axis=2)


def _unit_rope(cos0, sin0, state: MergeState, correct: bool, batch: int, head_dim: int):
    """The tokens' (cos, sin) (B, N, head_dim/2) after a merge: corrected (merged_rope) or the root patch's."""
    if correct:
        cos, sin = merged_rope(cos0, sin0, state)
    else:
        cos, sin = jnp.asarray(cos0)[state.root], jnp.asarray(sin0)[state.root]
    return cos.reshape(batch, -1, head_dim // 2), sin.reshape(batch, -1, head_dim // 2)
