"""SigLIP ViT with openpi's parameter tree and ST-Merge between its layers.

The module names, parameter shapes and the factory call are those of openpi's
`openpi.models.siglip.Module` (big_vision's ViT), so its checkpoints load unchanged:
`embedding` (patch conv), `pos_embedding`, `Transformer/encoderblock[_i]/{LayerNorm_0,
MultiHeadDotProductAttention_0/{query,key,value,out}, LayerNorm_1, MlpBlock_0/{Dense_0,
Dense_1}}`, `Transformer/encoder_norm`, `head`. With no schedule it computes what
openpi's module computes.

Merging follows ToMe's placement: in a merging layer, after attention and before the
MLP, with that layer's attention keys. Later layers add log(size) to their attention
logits when the step's config asks for proportional attention; random anchor offsets
draw from the "merge" RNG stream (`apply(..., rngs={"merge": key})`). With `scan=True` the
parameters stay stacked on a leading depth axis under `encoderblock`; the layers run
as `lax.scan` segments between merging layers, each slicing those stacked parameters.

Input: images (B, H, W, 3), or (B, T, H, W, 3) for T camera views (each view is its
own image: views are folded into the batch, so they never attend to or merge into each
other; their tokens come out concatenated per example, as pi0 concatenates cameras) or,
with `temporal=True`, T frames of one camera (one sequence over the (T, h, w) grid, all
frames attending to each other, every frame with the same spatial position embedding).
The patch grid is (H // p, W // p): like openpi's VALID convolution, pixels beyond the
last whole patch are dropped.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.flops import ViTSize
from stmerge_jax.merge import attention_bias, init_state, merge, raster_order
from stmerge_jax.models.query_blocks import in_query_blocks
from stmerge_jax.schedule import MergeSchedule

# (width, depth, mlp_dim, num_heads) of big_vision's ViT variants (Table 2 of arXiv:2106.04560, So400m from SigLIP).
VARIANTS = {
    "mu": (32, 1, 128, 2),
    "Ti": (192, 12, 768, 3),
    "S": (384, 12, 1536, 6),
    "M": (512, 12, 2048, 8),
    "B": (768, 12, 3072, 12),
    "L": (1024, 24, 4096, 16),
    "So400m": (1152, 27, 4304, 16),
    "H": (1280, 32, 5120, 16),
    "g": (1408, 40, 6144, 16),
    "g-opt": (1536, 40, 6144, 16),
    "G": (1664, 48, 8192, 16),
    "G-opt": (1536, 48, 8192, 16),
    "e": (1792, 56, 15360, 16),
}


def decode_variant(variant: str | None) -> dict:
    """"So400m/14" -> {"width": 1152, "depth": 27, "mlp_dim": 4304, "num_heads": 16, "patch_size": (14, 14)}."""
    if variant is None:
        return {}
    if not isinstance(variant, str):
        raise ValueError(f"variant must be a string like 'So400m/14', got {variant!r}")
    name, _, patch = variant.partition("/")
    if name not in VARIANTS or (patch and not patch.isdigit()):
        raise ValueError(f"unknown variant {variant!r}: use NAME or NAME/PATCH with NAME in {sorted(VARIANTS)}")
    width, depth, mlp_dim, heads = VARIANTS[name]
    out = {"width": width, "depth": depth, "mlp_dim": mlp_dim, "num_heads": heads}
    if patch:
        out["patch_size"] = (int(patch), int(patch))
    return out


def resample_posemb(posemb: jax.Array, old_grid: tuple[int, int], new_grid: tuple[int, int]) -> jax.Array:
    """Bilinear resampling of a learned (1, h*w, D) position embedding to another patch grid.

    The embedding is treated as an (h, w) image with one channel per feature and resized
    with half-pixel centres (`jax.image.resize`, antialiased when shrinking), as
    big_vision does for high-resolution fine-tuning; the same grid returns it unchanged.
    """
    posemb = jnp.asarray(posemb)
    (h, w), (nh, nw) = tuple(old_grid), tuple(new_grid)
    if posemb.ndim != 3 or posemb.shape[:2] != (1, h * w):
        raise ValueError(f"posemb must be (1, {h}*{w}, D) for grid {old_grid}, got {posemb.shape}")
    if min(nh, nw) < 1:
        raise ValueError(f"new_grid must be positive, got {new_grid}")
    if (h, w) == (nh, nw):
        return posemb
    grid = posemb.reshape(h, w, -1).astype(jnp.float32)
    out = jax.image.resize(grid, (nh, nw, grid.shape[-1]), method="bilinear")
    return out.reshape(1, nh * nw, -1).astype(posemb.dtype)


def resample_posemb_params(params: dict, new_grid: tuple[int, int], old_grid: tuple[int, int] | None = None) -> dict:
    """One-off transform of a SigLIP parameter tree to another patch grid (square by default)."""
    posemb = params["pos_embedding"]
    if old_grid is None:
        old_grid = _square_grid(posemb.shape[1])
    return {**params, "pos_embedding": resample_posemb(posemb, old_grid, new_grid)}


def convert_layout(params: dict, scan: bool) -> dict:
    """Convert a parameter tree between the scan (stacked `encoderblock`) and per-layer layouts."""
    if not isinstance(params, dict) or not isinstance(params.get("Transformer"), dict):
        raise ValueError("params must be a SigLIP parameter tree with a 'Transformer' entry (the 'img' params)")
    tree = dict(params)
    transformer = dict(tree["Transformer"])
    if scan and "encoderblock" not in transformer:
        names = sorted((k for k in transformer if k.startswith("encoderblock_")), key=lambda k: int(k.split("_")[1]))
        blocks = [transformer.pop(k) for k in names]
        transformer["encoderblock"] = jax.tree.map(lambda *xs: jnp.stack(xs), *blocks)
    elif not scan and "encoderblock" in transformer:
        stacked = transformer.pop("encoderblock")
        depth = jax.tree.leaves(stacked)[0].shape[0]
        for i in range(depth):
            transformer[f"encoderblock_{i}"] = jax.tree.map(lambda x, i=i: x[i], stacked)
    tree["Transformer"] = transformer
    return tree


def _square_grid(length: int) -> tuple[int, int]:
    side = math.isqrt(length)
    if side * side != length:
        raise ValueError(f"pos_embedding has {length} positions, not a square grid: pass its grid explicitly")
    return side, side


class MlpBlock(nn.Module):
    """Transformer MLP (big_vision's): Dense, GELU (tanh form, flax's default), Dense."""

    mlp_dim: int | None = None
    dropout: float = 0.0
    dtype_mm: str = "float32"

    @nn.compact
    def __call__(self, x, deterministic=True):
        inits = {"kernel_init": nn.initializers.xavier_uniform(), "bias_init": nn.initializers.normal(stddev=1e-6)}
        d = x.shape[-1]
        x = nn.Dense(self.mlp_dim or 4 * d, dtype=self.dtype_mm, **inits)(x)
        x = nn.Dropout(rate=self.dropout)(nn.gelu(x), deterministic)
        return nn.Dense(d, dtype=self.dtype_mm, **inits)(x)


class Attention(nn.Module):
    """Self-attention with the parameters of flax's MultiHeadDotProductAttention; also returns the keys.

    query_chunk: queries per block of the softmax (`query_blocks.in_query_blocks`: the same result up to float
    rounding, logits of one block at a time); None: all at once, as openpi.
    """

    num_heads: int
    dtype_mm: str = "float32"
    query_chunk: int | None = None

    @nn.compact
    def __call__(self, x, bias=None):
        """x: (B, N, D); bias: (B, 1, 1, N) added to the logits. Returns (B, N, D) and keys (B, N, H, D/H)."""
        d = x.shape[-1]
        if d % self.num_heads:
            raise ValueError(f"width {d} is not divisible by num_heads {self.num_heads}")
        head_dim = d // self.num_heads
        dense = functools.partial(
            nn.DenseGeneral, features=(self.num_heads, head_dim), kernel_init=nn.initializers.xavier_uniform(),
            dtype=self.dtype_mm,
        )
        q, k, v = dense(name="query")(x), dense(name="key")(x), dense(name="value")(x)

        def attend(q):
            logits = jnp.einsum("bqhd,bkhd->bhqk", q / jnp.sqrt(head_dim).astype(q.dtype), k)
            if bias is not None:
                logits = logits + bias.astype(logits.dtype)
            weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
            return jnp.einsum("bhqk,bkhd->bqhd", weights, v)

        y = in_query_blocks(attend, self.query_chunk, q)
        out = nn.DenseGeneral(d, axis=(-2, -1), kernel_init=nn.initializers.xavier_uniform(), dtype=self.dtype_mm,
                              name="out")(y)
        return out, k


class Encoder1DBlock(nn.Module):
    """One pre-LN transformer layer, split at the merge point: `attend`, then `feed_forward`."""

    mlp_dim: int | None = None
    num_heads: int = 12
    dropout: float = 0.0
    dtype_mm: str = "float32"
    query_chunk: int | None = None

    def setup(self):
        self.LayerNorm_0 = nn.LayerNorm(dtype=self.dtype_mm)
        self.MultiHeadDotProductAttention_0 = Attention(self.num_heads, self.dtype_mm, self.query_chunk)
        self.LayerNorm_1 = nn.LayerNorm(dtype=self.dtype_mm)
        self.MlpBlock_0 = MlpBlock(self.mlp_dim, self.dropout, self.dtype_mm)
        self.drop = nn.Dropout(rate=self.dropout)

    def attend(self, x, bias=None, deterministic=True):
        y, keys = self.MultiHeadDotProductAttention_0(self.LayerNorm_0(x), bias)
        return x + self.drop(y, deterministic), keys

    def feed_forward(self, x, deterministic=True):
        return x + self.drop(self.MlpBlock_0(self.LayerNorm_1(x), deterministic), deterministic)

    def __call__(self, x, bias=None, deterministic=True):
        """(B, N, D) -> the layer's output (B, N, D) and its attention keys (B, N, H, D/H)."""
        x, keys = self.attend(x, bias, deterministic)
        return self.feed_forward(x, deterministic), keys


class Encoder(nn.Module):
    """The stack of layers with the merge steps of a schedule."""

    depth: int
    mlp_dim: int | None = None
    num_heads: int = 12
    dropout: float = 0.0
    scan: bool = False
    remat_policy: str = "nothing_saveable"
    dtype_mm: str = "float32"
    schedule: MergeSchedule = MergeSchedule()
    query_chunk: int | None = None

    @nn.compact
    def __call__(self, x, state, deterministic=True):
        kw = {"mlp_dim": self.mlp_dim, "num_heads": self.num_heads, "dropout": self.dropout, "dtype_mm": self.dtype_mm,
              "query_chunk": self.query_chunk}
        rng = None if deterministic or self.dropout == 0 else self.make_rng("dropout")
        if self.scan:
            if self.is_initializing():  # creates the stacked parameters with openpi's names and initialisers
                nn.scan(Encoder1DBlock, variable_axes={"params": 0}, split_rngs={"params": True, "dropout": True},
                        in_axes=nn.broadcast, length=self.depth)(name="encoderblock", **kw)(x, None)
            stacked = self.variables["params"]["encoderblock"]
            template = Encoder1DBlock(**kw, parent=None)

            def call(layer, method, *args):
                params = jax.tree.map(lambda p: jnp.asarray(p)[layer], stacked)
                rngs = None if rng is None else {"dropout": jax.random.fold_in(rng, layer)}
                return template.apply({"params": params}, *args, deterministic, method=method, rngs=rngs)
        else:
            blocks = [Encoder1DBlock(name=f"encoderblock_{i}", **kw) for i in range(self.depth)]

            def call(layer, method, *args):
                return getattr(blocks[layer], method)(*args, deterministic)

        out, bias, layer = {}, None, 0
        while layer < self.depth:
            step = self.schedule.at(layer)
            if step is not None:
                x, keys = call(layer, "attend", x, bias)
                key = self.make_rng("merge") if step.config.random_anchor else None
                x, state = merge(x, keys, state, step.r, step.config, rng=key)
                x = call(layer, "feed_forward", x)
                out[f"block{layer:02d}"] = {"+mlp": x, "keys": keys}
                bias = attention_bias(state).astype(self.dtype_mm) if step.config.proportional_attention else None
                layer += 1
                continue
            end = next((s.layer for s in self.schedule.steps if s.layer > layer and s.r > 0), self.depth)
            if self.scan:
                x, (xs, keys) = self._scan_segment(call, x, bias, layer, end, deterministic)
                out.update({f"block{i:02d}": {"+mlp": xs[i - layer], "keys": keys[i - layer]}
                            for i in range(layer, end)})
            else:
                for i in range(layer, end):
                    x, keys = call(i, "__call__", x, bias)
                    out[f"block{i:02d}"] = {"+mlp": x, "keys": keys}
            layer = end
        return nn.LayerNorm(name="encoder_norm", dtype=self.dtype_mm)(x), state, out

    def _scan_segment(self, call, x, bias, start, end, deterministic):
        """Layers [start, end) without merges as one lax.scan over their stacked parameters."""

        def body(x, layer):
            x, keys = call(layer, "__call__", x, bias)
            return x, (x, keys)

        if not deterministic:  # as openpi's nn.remat: recompute activations in the backward pass
            body = jax.checkpoint(body, prevent_cse=False, policy=getattr(jax.checkpoint_policies, self.remat_policy, None))
        return jax.lax.scan(body, x, jnp.arange(start, end))


class _Module(nn.Module):
    """ViT with ST-Merge; fields as openpi's `siglip._Module` plus `schedule`, `temporal`, `posemb_grid`,
    `query_chunk` (the attention's queries per block, `Attention`; None: as openpi).

    Returns (tokens, out) as openpi's; `out["encoder"]["block<i>"]` holds layer i's output ("+mlp") and its
    attention keys ("keys", (B, N, heads, head_dim): the merge metric's input, over the tokens the layer sees).
    """

    num_classes: int | None = None
    patch_size: Sequence[int] = (16, 16)
    width: int = 768
    depth: int = 12
    mlp_dim: int | None = None
    num_heads: int = 12
    posemb: str = "learn"
    rep_size: int | bool = False
    dropout: float = 0.0
    pool_type: str = "gap"
    head_zeroinit: bool = True
    scan: bool = False
    remat_policy: str = "nothing_saveable"
    dtype_mm: str = "float32"
    schedule: MergeSchedule = MergeSchedule()
    temporal: bool = False
    posemb_grid: tuple[int, int] | None = None
    query_chunk: int | None = None

    @property
    def size(self) -> ViTSize:
        return ViTSize(self.width, self.depth, self.mlp_dim or 4 * self.width, self.num_heads, tuple(self.patch_size),
                       self.num_classes or None)

    def grid(self, image_shape: Sequence[int]) -> tuple[int, int, int]:
        """The (T, h, w) token grid of one sequence for an input of this shape; validates it."""
        shape = tuple(image_shape)
        if len(shape) not in (4, 5) or shape[-1] != 3:
            raise ValueError(f"images must be (B, H, W, 3) or (B, T, H, W, 3), got shape {shape}")
        if self.temporal and len(shape) != 5:
            raise ValueError(f"temporal=True needs frames (B, T, H, W, 3), got shape {shape}")
        ph, pw = self.patch_size
        h, w = shape[-3] // ph, shape[-2] // pw
        if h < 1 or w < 1:
            raise ValueError(f"images of {shape[-3]}x{shape[-2]} px are smaller than one {ph}x{pw} patch")
        return (shape[1] if self.temporal else 1, h, w)

    def _check(self, image_shape):
        if self.pool_type not in ("none", "gap"):
            raise ValueError(f"pool_type {self.pool_type!r} is not supported with merging; use 'none' (pi0) or 'gap'")
        if self.rep_size:
            raise ValueError("rep_size (pre_logits) is not supported; openpi's pi0 does not use it")
        if self.posemb not in ("learn", "sincos2d"):
            raise ValueError(f"posemb must be 'learn' or 'sincos2d', got {self.posemb!r}")
        if not isinstance(self.schedule, MergeSchedule):
            raise ValueError(f"schedule must be a MergeSchedule, got {type(self.schedule).__name__}")
        grid = self.grid(image_shape)
        self.schedule.plan(grid, self.depth)
        return grid

    @nn.compact
    def __call__(self, image, *, train=False):
        grid = self._check(jnp.shape(image))
        out = {}
        image = jnp.asarray(image, jnp.float32)
        batch = image.shape[0]
        frames = image.reshape((-1,) + image.shape[-3:])  # views or frames into the batch for the patch conv
        x = out["stem"] = nn.Conv(self.width, tuple(self.patch_size), strides=tuple(self.patch_size), padding="VALID",
                                  name="embedding", dtype=jnp.float32)(frames)
        n, h, w, c = x.shape
        x = x.reshape(n, h * w, c) + self._posemb((h, w), c)
        x = x.reshape(batch, -1, c) if self.temporal else x
        x = out["with_posemb"] = nn.Dropout(rate=self.dropout)(x, not train).astype(self.dtype_mm)

        state = init_state(x.shape[0], grid)
        x, state, out["encoder"] = Encoder(
            depth=self.depth, mlp_dim=self.mlp_dim, num_heads=self.num_heads, dropout=self.dropout, scan=self.scan,
            remat_policy=self.remat_policy, dtype_mm=self.dtype_mm, schedule=self.schedule,
            query_chunk=self.query_chunk, name="Transformer",
        )(x, state, deterministic=not train)
        if self.schedule.raster_output and self.schedule.steps:
            x, state = raster_order(x, state)
        out["encoded"], out["merge_state"] = x, state
        if self.pool_type == "gap":  # size-weighted: the mean over the original patches
            weights = state.size / state.size.sum(axis=1, keepdims=True)
            x = jnp.einsum("bn,bnd->bd", weights.astype(x.dtype), x)
        if self.num_classes:
            kw = {"kernel_init": nn.initializers.zeros} if self.head_zeroinit else {}
            x = nn.Dense(self.num_classes, dtype=self.dtype_mm, name="head", **kw)(x)
        if image.ndim == 5 and not self.temporal:
            x = x.reshape(batch, -1, x.shape[-1])  # per example: the views' tokens (or pooled views) in turn
        out["logits"] = x
        return x, out

    def _posemb(self, grid_hw, width):
        if self.posemb == "sincos2d":
            return posemb_sincos_2d(*grid_hw, width)
        # A checkpoint's embedding may be for another grid than the input's: read it as it is, resample.
        if self.has_variable("params", "pos_embedding"):
            posemb = self.get_variable("params", "pos_embedding")
        else:
            posemb = self.param("pos_embedding", nn.initializers.normal(stddev=1 / np.sqrt(width)),
                                (1, math.prod(self.posemb_grid or grid_hw), width), jnp.float32)
        length = posemb.shape[1]
        if self.posemb_grid is not None:
            param_grid = tuple(self.posemb_grid)
        else:
            param_grid = grid_hw if length == math.prod(grid_hw) else _square_grid(length)
        return resample_posemb(posemb, param_grid, grid_hw)


def posemb_sincos_2d(h: int, w: int, width: int, temperature: float = 10_000.0) -> jax.Array:
    """Fixed 2-D sin-cos position embedding (MoCo v3), (1, h*w, width)."""
    if width % 4:
        raise ValueError(f"width must be a multiple of 4 for sincos2d, got {width}")
    y, x = np.mgrid[:h, :w]
    omega = 1.0 / temperature ** (np.arange(width // 4) / max(width // 4 - 1, 1))
    y, x = np.outer(y.ravel(), omega), np.outer(x.ravel(), omega)
    return jnp.asarray(np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1), jnp.float32)[None]


def Module(num_classes=None, *, variant=None, **kw):  # noqa: N802  (openpi's factory name)
    """openpi's factory: `Module(num_classes=..., variant="So400m/14", pool_type="none", scan=True, ...)`.

    Extra keyword arguments: `schedule` (a MergeSchedule), `temporal`, `posemb_grid`, `query_chunk`.
    """
    return _Module(num_classes, **{**decode_variant(variant), **kw})
