"""Analytic FLOPs of a ViT encoder under a merge schedule, and of a pi0.5 policy (2 FLOPs per multiply-add).

Per layer with n tokens entering attention and m entering the MLP (m = n - r where
the layer merges): Q, K, V and output projections 8 n D^2, attention logits and
weighted values 4 n^2 D, the MLP 4 m D M; plus the patch embedding, the head and the
merge step's matching (dense: 2 Nc Na C; local window: 2 Nc W C). Normalisation,
softmax and activations count one FLOP per element and step (LayerNorm ~8, softmax
~4 per logit, GELU ~8 per hidden unit): small beside the matrix products, but they
keep the model close to XLA's own count at small widths.

The decoder (Gemma, two experts with shared attention) per layer and expert with n
tokens: Q/K/V/output projections 2 n D H (2 N + 2 K), the gated MLP 6 n D M; attention
of T queries over S keys 4 T S N H. A policy is its cameras' encoders, one decoder pass
over the prefix (filling the KV cache) and num_steps passes of the action expert over the
action tokens against the cached prefix.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

from stmerge_jax.schedule import MergeSchedule, Triple, keep_ratio_schedule, step_matches


@dataclasses.dataclass(frozen=True)
class ViTSize:
    """The sizes that set a ViT's FLOPs."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch: tuple[int, int]
    num_classes: int | None = None
    channels: int = 3


def layer_flops(size: ViTSize, n: int, m: int) -> float:
    """One encoder layer: n tokens through attention, m through the MLP."""
    d, mlp = size.width, size.mlp_dim
    matmul = 8 * n * d * d + 4 * n * n * d + 4 * m * d * mlp
    elementwise = 8 * n * d + 8 * m * d + 4 * size.num_heads * n * n + 8 * m * mlp
    return float(matmul + elementwise)


def merge_flops(grid: Triple, n: int, config, key_dim: int) -> float:
    """Matching cost of one step on n tokens: every candidate against all anchors or its window."""
    candidates, anchors, window_cells = step_matches(grid, n, config)
    return float(2 * candidates * (anchors if window_cells is None else window_cells) * key_dim)


def vit_flops(size: ViTSize, grid: Triple, schedule: MergeSchedule | None = None) -> dict:
    """FLOPs of one forward pass of one example (all T frames of the grid in one sequence).

    Returns a dict with "total", "embed", "layers" (list), "merge", "head".
    """
    schedule = schedule or MergeSchedule()
    plan = schedule.plan(grid, size.depth)
    n0 = math.prod(grid)
    ph, pw = size.patch
    embed = 2.0 * n0 * ph * pw * size.channels * size.width
    layers = [layer_flops(size, n, m) for n, m in plan]
    merge = 0.0
    for step in schedule.steps:
        if step.r == 0:
            continue
        merge += merge_flops(grid, plan[step.layer][0], step.config, size.width // size.num_heads)
    out_tokens = plan[-1][1] if plan else n0
    head = 2.0 * out_tokens * size.width * size.num_classes if size.num_classes else 0.0
    final_norm = 8.0 * out_tokens * size.width
    total = embed + sum(layers) + merge + head + final_norm
    return {"total": total, "embed": embed, "layers": layers, "merge": merge, "head": head}


def rope_vit_flops(config, grid: Triple, per_unit: int, schedule: MergeSchedule | None = None) -> dict:
    """FLOPs of one forward pass of one example of the RoPE ViT (`models.qwen_vit`), as it computes them.

    config: the encoder's sizes (`qwen_vit.Config`); grid: its merge units' grid (slices, rows, cols),
    `per_unit` tokens each (4: merging whole 2 x 2 groups, 1: single tokens, unmerged before the merger).
    Attention runs blockwise (per slice, or per window where windows tile the grid) until the first merge,
    then densely over the example with a mask: 4 N C D for N queries over C keys. The gated MLP 6 N D M.
    Returns "total", "embed", "layers" (list), "merge", "merger".
    """
    schedule = schedule or MergeSchedule()
    plan = schedule.plan(grid, config.depth)
    d, m, heads = config.width, config.mlp_dim, config.num_heads
    side = config.merge_size if per_unit > 1 else 1
    window = config.window // side
    window_tiles = grid[1] % window == 0 and grid[2] % window == 0
    n0 = math.prod(grid) * per_unit
    embed = 2.0 * n0 * config.temporal_patch * config.patch**2 * 3 * d
    layers, merge, merged = [], 0.0, False
    for layer, (before, after) in enumerate(plan):
        n, kept = before * per_unit, after * per_unit
        full = layer in config.full_attention
        if merged or not (full or window_tiles):
            context = n
        else:
            context = math.prod(grid[1:]) * per_unit if full else window * window * per_unit
        matmul = 8 * n * d * d + 4 * n * context * d + 6 * kept * d * m
        elementwise = 14 * n * d + 4 * heads * n * context + 8 * kept * d + 4 * kept * m
        layers.append(float(matmul + elementwise))
        step = schedule.at(layer)
        if step is not None:
            merge += merge_flops(grid, before, step.config, per_unit * d // heads)
            # the masks of the later layers: keys' patches per slice, and per window, shared with each query
            blocks = grid[0] * (1 + -(-grid[1] // window) * -(-grid[2] // window))
            merge += 2.0 * after * after * blocks
            merged = True
    groups = (plan[-1][1] if plan and per_unit > 1 else math.prod(grid) * per_unit // config.merge_size**2)
    g = config.merge_size**2 * d
    merger = 2.0 * groups * g * (g + config.out_width) + 8.0 * groups * g + 8.0 * groups * g
    total = embed + sum(layers) + merge + merger
    return {"total": total, "embed": embed, "layers": layers, "merge": merge, "merger": merger}


def budget_schedule(size: ViTSize, grid: Triple, budget: float, config, layers) -> MergeSchedule:
    """The schedule that keeps the most tokens within `budget` x the unmerged encoder's FLOPs.

    Tokens are removed at `layers` as `schedule.keep_ratio_schedule` spreads them; the
    kept count is found by bisection (FLOPs grow with it).
    """
    if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not 0.0 < budget <= 1.0:
        raise ValueError(f"budget must be a fraction of the unmerged FLOPs in (0, 1], got {budget!r}")
    n = math.prod(grid)
    limit = budget * vit_flops(size, grid)["total"]

    def schedule_for(kept: int):
        try:
            return keep_ratio_schedule(grid, kept / n, config, layers)
        except ValueError:
            return None  # out of reach for this stride and these layers

    lo, hi, best = 1, n, None
    while lo <= hi:
        mid = (lo + hi) // 2
        schedule = schedule_for(mid)
        if schedule is None:  # too few tokens kept for the stride to reach
            lo = mid + 1
        elif vit_flops(size, grid, schedule)["total"] <= limit:
            best, lo = schedule, mid + 1
        else:
            hi = mid - 1
    if best is None:
        raise ValueError(f"no schedule at layers {list(layers)} with stride {config.stride} fits {budget} of the FLOPs")
    return best


def constant_r_schedule(grid: Triple, layers: Sequence[int], target_flops: float, config,
                        cost: Callable[[MergeSchedule], float]) -> tuple[int, MergeSchedule]:
    """ToMe's own schedule (its `model.r = r`): r in each of `layers` (ToMe: every layer; a RoPE ViT: its
    full-attention layers), cut to half of a layer's tokens where it has fewer than 2r (as ToMe's
    `bipartite_soft_matching` cuts it); the r whose `cost(schedule)` comes closest to `target_flops`
    (e.g. `vit_flops(...)["total"]` for the encoder, or a whole policy's). Returns (r, the schedule with each
    layer's actual r)."""
    if isinstance(target_flops, bool) or not isinstance(target_flops, (int, float)) or not target_flops > 0:
        raise ValueError(f"target_flops must be a number > 0, got {target_flops!r}")
    layers = list(layers)
    if not layers or sorted(set(layers)) != layers or layers[0] < 0:
        raise ValueError(f"layers must be distinct increasing layer indices >= 0, got {layers}")
    n = math.prod(grid)
    best = None
    for r in range(n // 2 + 1):
        removals, tokens = [], n
        for _ in layers:
            removals.append(min(r, tokens // 2))
            tokens -= removals[-1]
        schedule = MergeSchedule.uniform(config, layers, removals)
        gap = abs(cost(schedule) - target_flops)
        if best is None or gap < best[0]:
            best = (gap, r, schedule)
    return best[1], best[2]


@dataclasses.dataclass(frozen=True)
class DecoderSize:
    """A decoder-only language model's sizes (grouped-query attention, gated MLP), as `decoder_layer_flops` reads
    them."""

    width: int
    depth: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    mlp_dim: int


QWEN25_7B_LLM = DecoderSize(width=3584, depth=28, num_heads=28, num_kv_heads=4, head_dim=128, mlp_dim=18944)


def vlm_prefill_flops(encoder, llm, grid: Triple, per_unit: int, text_tokens: int,
                      schedule: MergeSchedule | None = None) -> dict:
    """FLOPs of one video through a Qwen2.5-VL-style model up to its first answer token: the RoPE ViT
    (`rope_vit_flops`, merging under `schedule`) and the language model's pass over the tokens the patch
    merger gives (one per remaining 2 x 2 group; all of them where single tokens were unmerged before it) and
    `text_tokens`. encoder: `qwen_vit.Config`; llm: a `DecoderSize`. Returns "encoder", "llm", "total",
    "visual_tokens"."""
    vision = rope_vit_flops(encoder, grid, per_unit, schedule)
    plan = (schedule or MergeSchedule()).plan(grid, encoder.depth)
    visual = plan[-1][1] if plan and per_unit > 1 else math.prod(grid) * per_unit // encoder.merge_size**2
    tokens = visual + text_tokens
    lm = llm.depth * decoder_layer_flops([(llm, tokens)], tokens)
    return {"encoder": vision["total"], "llm": lm, "total": vision["total"] + lm, "visual_tokens": visual}


def decoder_layer_flops(experts, keys: int) -> float:
    """One decoder layer: `experts` is a sequence of (GemmaConfig-like, n tokens); queries see `keys` keys."""
    total, queries = 0.0, 0
    for c, n in experts:
        d, h = c.width, c.head_dim
        matmul = 2 * n * d * h * (2 * c.num_heads + 2 * c.num_kv_heads) + 6 * n * d * c.mlp_dim
        elementwise = 16 * n * d + 10 * n * c.mlp_dim  # two RMSNorms and residuals; GELU and the gate
        total += matmul + elementwise
        queries += n
    first = experts[0][0]
    total += 4 * queries * keys * first.num_heads * first.head_dim + 4 * first.num_heads * queries * keys
    return float(total)


def policy_flops(vision: ViTSize, lm, expert, grid: Triple, cameras: int, prompt_len: int, action_dim: int,
                 horizon: int, num_steps: int, schedule: MergeSchedule | None = None) -> dict:
    """FLOPs of one pi0.5 `sample_actions` for one example.

    vision: the SigLIP size (num_classes = lm width); lm, expert: GemmaConfig-like sizes;
    grid: one camera's (1, h, w); cameras: cameras in the prefix; prompt_len: prompt
    tokens (max_token_len). Returns "vision" (all cameras), "prefix", "action_expert" (all
    steps), "tokens_per_camera", "prefix_tokens" and "total".
    """
    encoder = vit_flops(vision, grid, schedule)
    plan = (schedule or MergeSchedule()).plan(grid, vision.depth)
    per_camera = plan[-1][1] if plan else math.prod(grid)
    prefix_tokens = cameras * per_camera + prompt_len
    prefix = lm.depth * decoder_layer_flops([(lm, prefix_tokens)], prefix_tokens)
    w = expert.width
    step_io = 2 * horizon * w * 2 * action_dim + 2 * 2 * w * w + 2 * lm.depth * 2 * w * 3 * w  # projections, time MLP, adaRMS
    step = expert.depth * decoder_layer_flops([(expert, horizon)], prefix_tokens + horizon) + step_io
    action = num_steps * step
    total = cameras * encoder["total"] + prefix + action
    return {"vision": cameras * encoder["total"], "prefix": prefix, "action_expert": action,
            "tokens_per_camera": per_camera, "prefix_tokens": prefix_tokens, "total": total}
