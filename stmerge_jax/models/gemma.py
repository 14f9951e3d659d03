"""The two-expert Gemma decoder of pi0 / pi0.5, with openpi's parameter tree.

Several experts (pi0.5: the PaliGemma LM and the action expert) each hold their own
weights but run as one transformer: every layer concatenates the experts' tokens for
one shared attention (GQA/MQA with RoPE), then gives each expert's tokens back to its own
norms and MLP. Expert 0's parameters carry Gemma's names (`attn/q_einsum`, `mlp`,
`pre_attention_norm`, ...), so a PaliGemma checkpoint loads into them; expert i > 0's carry
the suffix `_i`. Experts conditioned by adaRMS (pi0.5's action expert, on the flow-matching
time) replace each RMSNorm's `scale` with a zero-initialised `Dense_0` that yields scale,
shift and a gate on the residual branch.

Layers are stacked on a leading depth axis under `layers` (openpi's `nn.scan`) and are
rematerialised in the backward pass; with `scan=False` each has its own parameters under
`layers_<i>` (`convert_layout` maps one tree to the other): on CPU a scan copies each layer's
weights out of the stack on every call, which dominates where few tokens are computed (the action
expert's flow steps). The key/value cache is the per-layer (K, V) of the tokens seen so far,
(depth, B, S, num_kv_heads, head_dim) each, RoPE already applied, in either layout.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from stmerge_jax.models.query_blocks import in_query_blocks

PALIGEMMA_VOCAB_SIZE = 257_152


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """Sizes of one expert. Experts of one decoder share depth, heads and head_dim."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"GemmaConfig.{field.name} must be an int >= 1, got {value!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads {self.num_heads} must be a multiple of num_kv_heads {self.num_kv_heads}")
        if self.head_dim % 2:
            raise ValueError(f"head_dim must be even for RoPE, got {self.head_dim}")


# openpi's named shapes (`openpi.models.gemma.get_config`) and smaller ones of ours for CPU work.
VARIANTS = {
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    # A CPU-sized pair (stmerge_eval.bench.pi05's stack): MQA with heads x head_dim = the LM's width and mlp
    # 8x it, as gemma_2b; the expert at half the LM's width with mlp 4x, as gemma_300m.
    "cpu_lm": GemmaConfig(width=256, depth=4, mlp_dim=2048, num_heads=2, num_kv_heads=1, head_dim=128),
    "cpu_expert": GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=2, num_kv_heads=1, head_dim=128),
}


def get_config(variant: str | GemmaConfig) -> GemmaConfig:
    """A named variant's sizes (a GemmaConfig passes through)."""
    if isinstance(variant, GemmaConfig):
        return variant
    if variant not in VARIANTS:
        raise ValueError(f"unknown Gemma variant {variant!r}: use one of {sorted(VARIANTS)} or a GemmaConfig"
                         " (LoRA variants are not supported)")
    return VARIANTS[variant]


def _name(base: str, expert: int) -> str:
    return base if expert == 0 else f"{base}_{expert}"


def apply_rope(x: jax.Array, positions: jax.Array, max_wavelength: float = 10_000.0) -> jax.Array:
    """Rotary embedding of x (B, L, heads, H) at integer positions (B, L); halves pair up.

    Computed in float32 and returned in x's dtype.
    """
    half = x.shape[-1] // 2
    timescale = max_wavelength ** (jnp.arange(half, dtype=jnp.float32) * (2.0 / x.shape[-1]))
    angles = (positions[..., None].astype(jnp.float32) / timescale)[..., None, :]  # (B, L, 1, half)
    sin, cos = jnp.sin(angles), jnp.cos(angles)
    first, second = x[..., :half], x[..., half:]
    return jnp.concatenate([first * cos - second * sin, second * cos + first * sin], axis=-1).astype(x.dtype)


class RMSNorm(nn.Module):
    """RMSNorm with a learned (1 + scale), or adaRMS: (1 + scale) and shift from `cond`, plus a gate."""

    @nn.compact
    def __call__(self, x, cond):
        """x: (B, L, D); cond: (B, C) or None. Returns (normed x in x's dtype, gate (B, 1, D) or None)."""
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        normed = x * jax.lax.rsqrt(var + 1e-6)  # float32
        if cond is None:
            scale = self.param("scale", nn.initializers.zeros_init(), (x.shape[-1],))
            return (normed * (1 + scale)).astype(x.dtype), None
        modulation = nn.Dense(3 * x.shape[-1], kernel_init=nn.initializers.zeros, dtype=x.dtype)(cond)
        scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)
        return (normed * (1 + scale) + shift).astype(x.dtype), gate


class Embedder(nn.Module):
    """Token embedding table shared with the (unused here) output head."""

    vocab_size: int
    width: int

    @nn.compact
    def __call__(self, tokens):
        table = self.param("input_embedding", nn.initializers.normal(), (self.vocab_size, self.width))
        return table[tokens] * jnp.sqrt(float(self.width)).astype(table.dtype)


class _Weight(nn.Module):
    """A projection's weight `w` in the activations' dtype (Gemma's `*_einsum` modules hold one each)."""

    shape: tuple[int, ...]
    init: nn.initializers.Initializer

    @nn.compact
    def __call__(self, dtype):
        return self.param("w", self.init, self.shape).astype(dtype)


def _batched(x: jax.Array, head_dim: int) -> bool:
    """Whether x's (B, L, D) tokens take their head-major projections as products batched over the heads.

    A product over (heads, head_dim) at once makes XLA on CPU copy the weight into one matrix first, on every
    call: in the ten flow steps that is as many copies of the action expert's weights. Batched over heads it
    copies x instead (broadcast over the heads), which moves less when x has fewer tokens than head_dim (full size,
    two layers: a flow step's op time 122 -> 57 ms, its data movement 61 -> 2 ms).
    """
    return x.shape[1] < head_dim


def _batched_product(x: jax.Array, w: jax.Array) -> jax.Array:
    """x (B, L, D) by w (*heads, D, H) as one product batched over the heads (flattened, so that XLA keeps w's
    layout even where a head axis has size 1). Returns (*heads, B, L, H)."""
    heads, (d, h) = w.shape[:-2], w.shape[-2:]
    flat = w.reshape(-1, d, h)
    out = jnp.einsum("jbld,jdh->jblh", jnp.broadcast_to(x, (flat.shape[0], *x.shape)), flat)
    return out.reshape(*heads, *out.shape[1:])


def _attend_block(q, k, v, mask, key_bias=None):
    # Heads first, then (queries, head_dim): XLA's CPU matmuls and softmax are several times
    # faster in this layout than on the (B, T, K, G, H) one.
    q, k, v = q.transpose(0, 2, 3, 1, 4), k.transpose(0, 2, 1, 3), v.transpose(0, 2, 1, 3)
    logits = jnp.einsum("bkgth,bksh->bkgts", q, k, preferred_element_type=jnp.float32)
    if key_bias is not None:
        logits = logits + key_bias[:, None, None, None, :].astype(jnp.float32)
    logits = jnp.where(mask[:, None, None], logits, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bkgts,bksh->bkgth", probs, v).transpose(0, 3, 1, 2, 4)


def attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, query_chunk: int | None = None,
           key_bias: jax.Array | None = None) -> jax.Array:
    """Masked softmax attention, q (B, T, K, G, H) over k, v (B, S, K, H); mask (B, T, S). Returns (B, T, K, G, H).

    key_bias: (B, S) added to every query's logit of each key (None: nothing), e.g. log(size) of merged
    tokens for proportional attention.

    Logits and softmax are float32. With query_chunk, the queries go through in blocks of
    that many (`query_blocks.in_query_blocks`), so the logits never take more than
    (B, K, G, query_chunk, S) and a 16k-token prefix does not materialise 16k x 16k per head.
    """
    return in_query_blocks(lambda q, mask: _attend_block(q, k, v, mask, key_bias), query_chunk, q, mask)


class Attention(nn.Module):
    """Attention over the concatenated tokens of all experts, each with its own projections."""

    configs: tuple[GemmaConfig, ...]
    query_chunk: int | None = None

    @nn.compact
    def __call__(self, xs, positions, mask, kv_cache, key_bias=None):
        """xs: per expert (B, L_i, D_i) or None; positions (B, L); mask (B, 1, L, S_cache + L);
        key_bias (B, S_cache + L) or None (`attend`).

        Returns per expert (B, L_i, D_i) or None, and this layer's (K, V) over cache + new tokens.
        """
        lecun = nn.initializers.lecun_normal
        qs, ks, vs = [], [], []
        for i, (x, c) in enumerate(zip(xs, self.configs)):
            if x is None:
                continue
            batched = _batched(x, c.head_dim)
            if c.num_kv_heads == c.num_heads:
                w = _Weight((3, c.num_heads, c.width, c.head_dim), lecun(in_axis=-2, out_axis=-1, batch_axis=(0, 1)),
                            name=_name("qkv_einsum", i))(x.dtype)
                q, k, v = jnp.moveaxis(_batched_product(x, w), 1, 3) if batched else jnp.einsum("bld,sndh->sblnh", x, w)
            else:
                w = _Weight((c.num_heads, c.width, c.head_dim), lecun(in_axis=-2, out_axis=-1, batch_axis=(0,)),
                            name=_name("q_einsum", i))(x.dtype)
                q = jnp.moveaxis(_batched_product(x, w), 0, 2) if batched else jnp.einsum("bld,ndh->blnh", x, w)
                w = _Weight((2, c.num_kv_heads, c.width, c.head_dim), lecun(in_axis=-2, out_axis=-1, batch_axis=(0, 1)),
                            name=_name("kv_einsum", i))(x.dtype)
                k, v = jnp.moveaxis(_batched_product(x, w), 1, 3) if batched else jnp.einsum("bld,skdh->sblkh", x, w)
            qs.append(q), ks.append(k), vs.append(v)
        q, k, v = (jnp.concatenate(t, axis=1) for t in (qs, ks, vs))
        head_dim, kv_heads = self.configs[0].head_dim, self.configs[0].num_kv_heads
        q = apply_rope(q, positions) * jnp.asarray(head_dim**-0.5, q.dtype)
        k = apply_rope(k, positions)
        if kv_cache is not None:
            k = jnp.concatenate([kv_cache[0], k], axis=1)
            v = jnp.concatenate([kv_cache[1], v], axis=1)
        if mask.shape != (q.shape[0], 1, q.shape[1], k.shape[1]):
            raise ValueError(f"attention mask {mask.shape} does not fit {q.shape[1]} queries over {k.shape[1]} keys")

        b, length, heads, _ = q.shape
        q = q.reshape(b, length, kv_heads, heads // kv_heads, head_dim)  # query heads grouped by their kv head
        if key_bias is not None and key_bias.shape != (q.shape[0], k.shape[1]):
            raise ValueError(f"key_bias {key_bias.shape} does not fit {k.shape[1]} keys")
        encoded = attend(q, k, v, mask[:, 0], self.query_chunk, key_bias).reshape(b, length, heads, head_dim)

        out, start = [], 0
        for i, (x, c) in enumerate(zip(xs, self.configs)):
            if x is None:
                out.append(None)
                continue
            w = _Weight((c.num_heads, c.head_dim, c.width), lecun(in_axis=(-3, -2), out_axis=-1),
                        name=_name("attn_vec_einsum", i))(x.dtype)
            mine = encoded[:, start:start + x.shape[1]]
            out.append(jnp.einsum("blnh,nhd->nbld", mine, w).sum(0) if _batched(x, c.head_dim)
                       else jnp.einsum("blnh,nhd->bld", mine, w))
            start += x.shape[1]
        return out, (k, v)


class FeedForward(nn.Module):
    """Gated GELU MLP: gelu(x W_gate) * (x W_up), then W_down."""

    width: int
    hidden: int

    @nn.compact
    def __call__(self, x):
        lecun = nn.initializers.lecun_normal
        gating = self.param("gating_einsum", lecun(in_axis=-2, out_axis=-1, batch_axis=(0,)),
                            (2, self.width, self.hidden)).astype(x.dtype)
        down = self.param("linear", lecun(in_axis=-2, out_axis=-1), (self.hidden, self.width)).astype(x.dtype)
        # one product over the stacked kernel: on CPU, XLA copies each half out of it when sliced first (at full
        # size that halved a flow step's data movement, 1.8 -> 0.9 s of its 2.4 s of op time)
        gate, up = jnp.einsum("k...d,kdf->k...f", jnp.broadcast_to(x, (2, *x.shape)), gating)  # a batched product
        return (nn.gelu(gate) * up) @ down


def _residual(x, y, gate):
    if x is None:
        return None
    return x + y if gate is None else x + y * gate


class Block(nn.Module):
    """One decoder layer over all experts: norms, shared attention, gated residuals, per-expert MLPs."""

    configs: tuple[GemmaConfig, ...]
    query_chunk: int | None = None

    @nn.compact
    def __call__(self, xs, kv_cache, positions, mask, adarms_cond, key_bias=None):
        normed, gates = [], []
        for i, (x, cond) in enumerate(zip(xs, adarms_cond)):
            y, gate = (None, None) if x is None else RMSNorm(name=_name("pre_attention_norm", i))(x, cond)
            normed.append(y), gates.append(gate)
        attended, kv = Attention(self.configs, self.query_chunk, name="attn")(normed, positions, mask, kv_cache,
                                                                              key_bias)
        xs = [_residual(x, y, g) for x, y, g in zip(xs, attended, gates)]

        out = []
        for i, (x, c, cond) in enumerate(zip(xs, self.configs, adarms_cond)):
            if x is None:
                out.append(None)
                continue
            y, gate = RMSNorm(name=_name("pre_ffw_norm", i))(x, cond)
            out.append(_residual(x, FeedForward(c.width, c.mlp_dim, name=_name("mlp", i))(y), gate))
        return out, kv


class Module(nn.Module):
    """The decoder: `embed` turns tokens into expert 0's embeddings; `__call__` runs the experts.

    Attributes:
      configs: one GemmaConfig per expert (same depth, heads, kv heads and head_dim).
      adarms: per expert, whether its norms are adaRMS (conditioned) ones.
      embed_dtype: dtype of the activations ("float32" or "bfloat16").
      vocab_size: rows of the embedding table (PaliGemma's 257152).
      query_chunk: queries per attention block (`attend`); None: one block, as openpi.
      scan: layers stacked under `layers` and run as one scan (openpi's tree), or each under `layers_<i>`.
    """

    configs: tuple[GemmaConfig, ...]
    adarms: tuple[bool, ...]
    embed_dtype: str = "float32"
    vocab_size: int = PALIGEMMA_VOCAB_SIZE
    query_chunk: int | None = None
    scan: bool = True

    def setup(self):
        first = self.configs[0]
        for c in self.configs[1:]:
            if (c.depth, c.num_heads, c.num_kv_heads, c.head_dim) != (
                    first.depth, first.num_heads, first.num_kv_heads, first.head_dim):
                raise ValueError(f"experts must share depth, num_heads, num_kv_heads and head_dim, got {self.configs}")
        if len(self.adarms) != len(self.configs):
            raise ValueError(f"adarms needs one flag per expert, got {self.adarms} for {len(self.configs)} experts")
        self.embedder = Embedder(self.vocab_size, first.width)
        block = nn.remat(Block, prevent_cse=False, policy=jax.checkpoint_policies.nothing_saveable)
        if self.scan:
            self.layers = nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True},
                                  in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast),
                                  length=first.depth)(self.configs, self.query_chunk)
        else:
            self.layers = [block(self.configs, self.query_chunk) for _ in range(first.depth)]  # named layers_<i>
        self.final_norms = [RMSNorm(name=_name("final_norm", i)) for i in range(len(self.configs))]

    def embed(self, tokens: jax.Array) -> jax.Array:
        """(B, L) int token ids -> (B, L, D_0) embeddings scaled by sqrt(D_0)."""
        return self.embedder(tokens).astype(self.embed_dtype)

    def __call__(self, xs: Sequence[jax.Array | None], positions: jax.Array, mask: jax.Array,
                 adarms_cond: Sequence[jax.Array | None] | None = None, kv_cache=None, key_bias=None):
        """Run the experts whose tokens are given.

        Args:
          xs: per expert, its tokens (B, L_i, D_i) or None (not run this call).
          positions: (B, L) RoPE positions of the given tokens, L = sum of the L_i.
          mask: (B, L, S) bool, which of the S = cached + L keys each query sees.
          adarms_cond: per expert, (B, C) conditioning of its adaRMS norms or None.
          kv_cache: (K, V) from an earlier call, each (depth, B, S_cache, kv_heads, head_dim).
          key_bias: (B, S) float added to the attention logits of each key (`attend`), or None.

        Returns:
          per expert its output tokens (after the final norm) or None, and the (K, V) cache
          over cached + given tokens.
        """
        if adarms_cond is None:
            adarms_cond = [None] * len(self.configs)
        for i, (flag, cond) in enumerate(zip(self.adarms, adarms_cond)):
            if flag != (cond is not None) and xs[i] is not None:
                raise ValueError(f"expert {i} {'needs' if flag else 'takes no'} adarms_cond")
        xs = [None if x is None else jnp.asarray(x, self.embed_dtype) for x in xs]
        mask = jnp.asarray(mask)[:, None]
        if self.scan:
            xs, kv_cache = self.layers(xs, kv_cache, positions, mask, list(adarms_cond), key_bias)
        else:
            kv = []
            for i, layer in enumerate(self.layers):
                cache = None if kv_cache is None else (kv_cache[0][i], kv_cache[1][i])
                xs, layer_kv = layer(xs, cache, positions, mask, list(adarms_cond), key_bias)
                kv.append(layer_kv)
            kv_cache = tuple(jnp.stack(t) for t in zip(*kv))
        return [None if x is None else norm(x, c)[0] for norm, x, c in zip(self.final_norms, xs, adarms_cond)], kv_cache

    def init_all(self):
        """Touches every parameter (for `init(..., method="init_all")`)."""
        self.embed(jnp.zeros((1, 1), jnp.int32))
        n = len(self.configs)
        self([jnp.zeros((1, 1, c.width), self.embed_dtype) for c in self.configs], jnp.zeros((1, n), jnp.int32),
             jnp.ones((1, n, n), bool), [jnp.zeros((1, c.width)) if a else None for a, c in zip(self.adarms, self.configs)])


def expert_params(params: dict, expert: int) -> dict:
    """The entries of a decoder tree (either layout) that a call running `expert` alone reads: its projections,
    norms and MLP in every layer and its final norm (expert 0 also its embedder)."""
    if not isinstance(params, dict) or "layers" not in params and "layers_0" not in params:
        raise ValueError("params must be a decoder parameter tree with 'layers' or 'layers_<i>' entries, got keys "
                         f"{sorted(params) if isinstance(params, dict) else type(params).__name__}")
    if isinstance(expert, bool) or not isinstance(expert, int) or expert < 0:
        raise ValueError(f"expert must be an int >= 0 (an index into the decoder's configs), got {expert!r}")

    def mine(name: str) -> bool:  # `_name`'s suffixes
        return name.endswith(f"_{expert}") if expert else not re.search(r"_\d+$", name)

    tree = {}
    for key, value in params.items():
        if re.fullmatch(r"layers(_\d+)?", key):
            tree[key] = {k: ({n: w for n, w in v.items() if mine(n)} if k == "attn" else v)
                         for k, v in value.items() if k == "attn" or mine(k)}
        elif mine(key):
            tree[key] = value
    return tree


def convert_layout(params: dict, scan: bool) -> dict:
    """Convert a decoder parameter tree between the scan (stacked `layers`) and per-layer (`layers_<i>`) layouts."""
    if not isinstance(params, dict) or "layers" not in params and "layers_0" not in params:
        raise ValueError("params must be a decoder parameter tree with 'layers' or 'layers_<i>' entries (the 'llm' "
                         f"params), got keys {sorted(params) if isinstance(params, dict) else type(params).__name__}")
    tree = dict(params)
    if scan and "layers" not in tree:
        names = sorted((k for k in tree if k.startswith("layers_")), key=lambda k: int(k.split("_")[1]))
        tree["layers"] = jax.tree.map(lambda *xs: jnp.stack(xs), *[tree.pop(k) for k in names])
    elif not scan and "layers" in tree:
        stacked = tree.pop("layers")
        for i in range(jax.tree.leaves(stacked)[0].shape[0]):
            tree[f"layers_{i}"] = jax.tree.map(lambda x, i=i: x[i], stacked)
    return tree
