"""The video QA model: the RoPE ViT of `stmerge_jax.models.qwen_vit` and a small answer transformer.

As in Qwen2.5-VL, the encoder's output tokens (one per 2 x 2 group, or per merged group) go to a
language model before the question; here that is a small decoder over [visual tokens; question
tokens], and each question token's output is read out as that question's answer logits. As in a
causal decoder with the image first, visual tokens attend only to visual tokens and each question
token to the visual tokens and itself, so the clip's questions are answered in one pass and
independently of each other. Questions are templates (`video_data.QUESTIONS`), so a question token is
a learned embedding of the question's index.

Visual tokens carry where they are: Fourier features of their centroid (t, y, x) on the groups' grid
(the merge state's, so a merged token sits at the mean of its patches), and merged tokens weigh their
size in attention (proportional attention, log size in the logits).

Two diagnostic prefixes split merging's loss between the encoder and the decoder (as `Pi05Config.prefix` does
for pi0.5): "unmerged", the encoder merged, its tokens unmerged onto the groups' grid before the decoder (the
encoder's share: the decoder reads every group at its place); "averaged", the unmerged encoder's tokens
averaged over the groups the merge forms (the decoder's share: clean features, fewer tokens; the encoder runs
twice). "merged" (the default) is the method.

FastV-style pruning (`prune=(layer, keep)`, the paper's comparison inside the answer model), as FastV does it:
after `layer` layers of the decoder, the `keep` visual tokens that received the most attention in the layer before
(averaged over its heads and all its queries) stay, the rest are dropped for the later layers, so they compute
on fewer tokens (with each question choosing its own tokens, they would compute on more).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from stmerge_jax.merge import init_state, pool, unmerge
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import MergeSchedule

PREFIXES = ("merged", "unmerged", "averaged")  # `AnswerModel.prefix`


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    width: int = 128
    depth: int = 2
    num_heads: int = 4
    mlp_dim: int = 344
    fourier: int = 8  # frequencies per coordinate of the visual tokens' positions

    def __post_init__(self):
        for name in ("width", "depth", "num_heads", "mlp_dim", "fourier"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DecoderConfig.{name} must be an int >= 1, got {value!r}")
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")


def fourier_features(pos: jax.Array, grid, frequencies: int) -> jax.Array:
    """sin/cos of (t, y, x) scaled to [0, 1] over the grid, at octave frequencies: (..., 6 * frequencies)."""
    scale = jnp.asarray([max(g - 1, 1) for g in grid], jnp.float32)
    angles = (pos / scale)[..., None] * (np.pi * 2.0 ** np.arange(frequencies))
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1).reshape(*pos.shape[:-1], -1)


class DecoderLayer(nn.Module):
    config: DecoderConfig

    @nn.compact
    def __call__(self, x, bias):
        """x (B, L, W); bias (B, L, L) logit bias (-inf: masked). Returns x and the attention (B, heads, L, L)."""
        c = self.config
        b, n, _ = x.shape
        h = nn.RMSNorm(name="norm1")(x)
        q, k, v = jnp.moveaxis(nn.Dense(3 * c.width, name="qkv")(h).reshape(b, n, 3, c.num_heads, -1), 2, 0)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1]) + bias[:, None]
        weights = jax.nn.softmax(logits, axis=-1)
        x = x + nn.Dense(c.width, name="proj")(jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, n, -1))
        h = nn.RMSNorm(name="norm2")(x)
        gate = nn.Dense(c.mlp_dim, name="gate")(h)
        return x + nn.Dense(c.width, name="down")(nn.silu(gate) * nn.Dense(c.mlp_dim, name="up")(h)), weights


class AnswerModel(nn.Module):
    """video (B, T, H, W, 3) in [-1, 1], questions int (B, Q) -> answer logits (B, Q, num_answers), extras.

    extras: "tokens" (visual tokens into the decoder) and the encoder's extras (`qwen_vit.QwenViT`).
    """

    encoder: qwen_vit.Config
    decoder: DecoderConfig
    num_questions: int
    num_answers: int
    schedule: MergeSchedule = MergeSchedule()
    merge_unit: str = "group"
    prune: tuple[int, int] | None = None
    prefix: str = "merged"

    def check(self, video_shape, questions_shape) -> None:
        if len(tuple(questions_shape)) != 2 or tuple(questions_shape)[0] != tuple(video_shape)[0]:
            raise ValueError(f"questions must be (B, Q) for a video batch of {tuple(video_shape)[0]}, got "
                             f"{tuple(questions_shape)}")
        if self.prefix not in PREFIXES:
            raise ValueError(f"prefix must be one of {PREFIXES}, got {self.prefix!r}")
        if self.prefix != "merged" and self.merge_unit != "group":
            raise ValueError(f"prefix {self.prefix!r} splits the merging of 2 x 2 groups; merge_unit is "
                             f"{self.merge_unit!r}")
        if self.prune is not None:
            layer, keep = self.prune
            if not (isinstance(layer, int) and isinstance(keep, int) and 1 <= layer < self.decoder.depth and keep >= 1):
                raise ValueError(f"prune must be (layer, keep) with 1 <= layer < {self.decoder.depth} and keep >= 1, "
                                 f"got {self.prune}")

    @nn.compact
    def __call__(self, video, questions):
        self.check(jnp.shape(video), jnp.shape(questions))
        encoder = qwen_vit.QwenViT(self.encoder, self.schedule, self.merge_unit, name="encoder")
        tokens, state, extras = encoder(video)
        if self.prefix == "unmerged":
            tokens, state = unmerge(tokens, state), init_state(tokens.shape[0], state.grid)
        elif self.prefix == "averaged":
            clean = encoder.clone(parent=None, schedule=MergeSchedule())
            tokens = pool(clean.apply({"params": self.variables["params"]["encoder"]}, video)[0], state)
        c = self.decoder
        b, m, _ = tokens.shape
        q = questions.shape[1]
        if self.prune is not None and self.prune[1] > m:
            raise ValueError(f"prune keeps {self.prune[1]} visual tokens but the encoder gives {m}")
        place = fourier_features(state.pos, state.grid, c.fourier)
        visual = nn.Dense(c.width, name="visual_in")(tokens) + nn.Dense(c.width, name="visual_pos")(place)
        asked = nn.Embed(self.num_questions, c.width, name="question")(questions)
        x = jnp.concatenate([visual, asked], axis=1)
        log_size = jnp.log(state.size)  # (B, M)
        bias, weights = _bias(log_size, m, q), None
        for layer in range(c.depth):
            if self.prune is not None and layer == self.prune[0]:
                x, bias = fastv_prune(x, weights, log_size, m, q, self.prune[1])
            x, weights = DecoderLayer(c, name=f"layers_{layer}")(x, bias)
        out = x[:, -q:]
        return nn.Dense(self.num_answers, name="answer")(nn.RMSNorm(name="final_norm")(out)), {"tokens": tokens,
                                                                                                **extras}


def fastv_prune(x, weights, log_size, m: int, q: int, keep: int):
    """FastV as published: the `keep` visual tokens that receive the most attention in the layer before (weights
    (B, heads, L, L), averaged over its heads and every query), in their order, then the question tokens.

    x (B, M + Q, W) -> (B, keep + Q, W) and its logit bias (B, keep + Q, keep + Q), as the decoder's mask: visual
    tokens see visual tokens, question tokens them and themselves."""
    received = weights[:, :, :, :m].mean(axis=(1, 2))  # (B, M)
    top = jnp.sort(jax.lax.top_k(received, keep)[1], axis=-1)  # (B, keep), in sequence order
    visual = jnp.take_along_axis(x[:, :m], top[..., None], axis=1)
    sizes = jnp.take_along_axis(log_size, top, axis=1)
    return jnp.concatenate([visual, x[:, m:]], axis=1), _bias(sizes, keep, q)


def _bias(log_size, m: int, q: int):
    """The decoder's logit bias (B, M + Q, M + Q): visual tokens see the visual tokens, each question token them
    and itself; a visual token's logit gains the log of its size (proportional attention)."""
    sees = np.zeros((m + q, m + q), bool)
    sees[:, :m] = True
    sees[np.arange(m, m + q), np.arange(m, m + q)] = True
    b = log_size.shape[0]
    return jnp.where(sees, jnp.concatenate([log_size, jnp.zeros((b, q))], axis=1)[:, None, :], -jnp.inf)
