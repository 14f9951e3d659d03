"""Plain NumPy references of the merge algorithms, written from their definitions with loops.

Everything is float64 and per example; the JAX ops must reproduce these exactly
(same merges, features to float32 precision).
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def unit_keys(keys: np.ndarray) -> np.ndarray:
    """(N, C) or (N, H, Dh) keys -> (N, C) head-averaged, L2-normalised float64."""
    k = np.asarray(keys, np.float64)
    if k.ndim == 3:
        k = k.mean(axis=1)
    norms = np.sqrt((k * k).sum(-1, keepdims=True))
    return k / np.maximum(norms, 1e-12)


def reference_step(example: dict, grid, spacing, r: int, config, offset=None) -> tuple[dict, tuple]:
    """One merge step of one example.

    example: dict of x (N, D), keys, size (N,), pos (N, 3), root (N,), source (N0,).
    offset: anchor offset in the cell of the current lattice; None: the cell centre.
    Returns the new example dict and the new spacing.
    """
    x = np.asarray(example["x"], np.float64)
    size = np.asarray(example["size"], np.float64)
    pos = np.asarray(example["pos"], np.float64)
    root = np.asarray(example["root"])
    source = np.asarray(example["source"])
    n = len(x)
    if r == 0:
        return {**example, "x": x, "size": size, "pos": pos}, spacing
    lattice = [ceil_div(g, s) for g, s in zip(grid, spacing)]
    stride = [a // b for a, b in zip(config.stride, spacing)]  # on the current lattice
    assert all(a == b * c for a, b, c in zip(config.stride, spacing, stride))
    if offset is None:
        offset = [s // 2 for s in stride]
    new_lattice = [ceil_div(l, s) for l, s in zip(lattice, stride)]
    new_spacing = tuple(config.stride)

    anchors = []
    for cell in itertools.product(*[range(c) for c in new_lattice]):
        t, y, xx = (min(c * s + o, l - 1) for c, s, o, l in zip(cell, stride, offset, lattice))
        anchors.append((t * lattice[1] + y) * lattice[2] + xx)
    anchor_set = set(anchors)
    candidates = [i for i in range(math.prod(lattice)) if i not in anchor_set] + list(range(math.prod(lattice), n))

    k = unit_keys(example["keys"])
    best = np.empty(len(candidates))
    choice = np.empty(len(candidates), int)
    for ci, c in enumerate(candidates):
        home = [v // s for v, s in zip(np.unravel_index(root[c], grid), new_spacing)]
        best[ci], choice[ci] = -np.inf, -1
        for ai, a in enumerate(anchors):
            cell = np.unravel_index(ai, new_lattice)
            if config.window is not None and any(abs(h - q) > w for h, q, w in zip(home, cell, config.window)):
                continue
            d = pos[c] - pos[a]
            score = float(k[c] @ k[a])
            if config.sigma is not None:
                score -= (d[1] ** 2 + d[2] ** 2) / (2 * config.sigma**2)
            if config.sigma_t is not None:
                score -= d[0] ** 2 / (2 * config.sigma_t**2)
            if config.separate_frames and d[0] != 0:
                score = -np.inf
            if np.isnan(score):
                score = -np.inf
            if choice[ci] < 0 or score > best[ci]:
                best[ci], choice[ci] = score, ai
    order = np.argsort(-best, kind="stable")
    merged = set(order[:r].tolist())

    sum_x = [x[a] * size[a] for a in anchors]
    sum_p = [pos[a] * size[a] for a in anchors]
    sum_s = [size[a] for a in anchors]
    for ci in sorted(merged):
        c, a = candidates[ci], choice[ci]
        sum_x[a] = sum_x[a] + x[c] * size[c]
        sum_p[a] = sum_p[a] + pos[c] * size[c]
        sum_s[a] = sum_s[a] + size[c]
    kept = [c for ci, c in enumerate(candidates) if ci not in merged]
    new_index = {a: i for i, a in enumerate(anchors)}
    new_index.update({candidates[ci]: choice[ci] for ci in merged})
    new_index.update({c: len(anchors) + i for i, c in enumerate(kept)})
    out = {
        "x": np.concatenate([np.stack([sx / s for sx, s in zip(sum_x, sum_s)]), x[kept].reshape(-1, x.shape[1])]),
        "size": np.concatenate([np.asarray(sum_s), size[kept]]),
        "pos": np.concatenate([np.stack([sp / s for sp, s in zip(sum_p, sum_s)]), pos[kept].reshape(-1, 3)]),
        "root": np.concatenate([root[anchors], root[kept]]).astype(int),
        "source": np.asarray([new_index[int(s)] for s in source]),
    }
    return out, new_spacing


def tome_reference(x: np.ndarray, keys: np.ndarray, r: int, size: np.ndarray | None = None,
                   source: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of ToMe as published (facebookresearch/ToMe, tome/merge.py: `bipartite_soft_matching`,
    `merge_wavg`, `merge_source`), transcribed to NumPy for one sequence without class token.

    Sources are the tokens at even positions, destinations those at odd positions; each source takes
    its most similar destination (cosine of the keys), the r sources with the highest scores merge
    (ties: the lowest index first, where torch's unstable sort leaves the order open), and the output is
    [unmerged sources in falling score order | destinations]. Features are size-weighted means, sizes
    add up, and `source` (N, N0) is ToMe's 0/1 map of the original patches each token holds.
    Returns (x, size, source) after the step; float64.
    """
    n = len(x)
    if r > n // 2:
        raise ValueError(f"ToMe merges at most {n // 2} of {n} tokens, got r={r}")
    size = np.ones(n) if size is None else np.asarray(size, np.float64)
    source = np.eye(n) if source is None else np.asarray(source, np.float64)
    k = unit_keys(keys)
    scores = k[0::2] @ k[1::2].T
    node_max, node_idx = scores.max(-1), scores.argmax(-1)
    edge_idx = np.argsort(-node_max, kind="stable")
    unm_idx, src_idx = edge_idx[r:], edge_idx[:r]
    dst_idx = node_idx[src_idx]

    def merge(t: np.ndarray, reduce) -> np.ndarray:
        src, dst = t[0::2], t[1::2].copy()
        for s, d in zip(src_idx, dst_idx):
            dst[d] = reduce(dst[d], src[s])
        return np.concatenate([src[unm_idx], dst])

    weighted = merge(np.asarray(x, np.float64) * size[:, None], np.add)
    new_size = merge(size[:, None], np.add)
    return weighted / new_size, new_size[:, 0], merge(source, np.maximum)


def qwen_vit_reference(params: dict, video: np.ndarray, config) -> np.ndarray:
    """Qwen2.5-VL's vision encoder without merging, one example, float64, from its description.

    video (T, H, W, 3) -> (T/2 * rows/2 * cols/2, out_width): output tokens per temporal slice, groups in
    raster order. Every patch is handled by its (slice, row, col); attention runs per slice over explicit
    index sets (the slice in full-attention layers, its 8 x 8-patch window otherwise, partial at borders).
    """
    p = _float64_tree(params)
    c = config
    tp, ps, ms = c.temporal_patch, c.patch, c.merge_size
    t, h, w, _ = video.shape
    slices, rows, cols = t // tp, h // ps, w // ps
    kernel = p["patch_embed"]["proj"]["kernel"]  # (tp, ps, ps, 3, D)
    cells = [(s, i, j) for s in range(slices) for i in range(rows) for j in range(cols)]
    x = np.stack([np.einsum("abcd,abcde->e", video[s * tp:(s + 1) * tp, i * ps:(i + 1) * ps, j * ps:(j + 1) * ps],
                            kernel) for s, i, j in cells])
    dh = c.head_dim
    dim = dh // 2  # rotary of each head: dim/2 frequencies for the row, the same for the column
    inv_freq = 1.0 / c.theta ** (np.arange(0, dim, 2) / dim)
    angles = np.stack([np.concatenate([i * inv_freq, j * inv_freq]) for _, i, j in cells])
    emb = np.concatenate([angles, angles], axis=-1)  # (N, dh): rotate_half pairs i and i + dh/2
    cos, sin = np.cos(emb)[:, None], np.sin(emb)[:, None]

    def rms(v, scale):
        return v / np.sqrt((v * v).mean(-1, keepdims=True) + c.eps) * scale

    def rotate_half(v):
        return np.concatenate([-v[..., dh // 2:], v[..., :dh // 2]], axis=-1)

    def dense(v, layer):
        return v @ layer["kernel"] + layer["bias"]

    for layer in range(c.depth):
        block = p[f"blocks_{layer}"]
        full = layer in c.full_attention
        qkv = dense(rms(x, block["norm1"]["scale"]), block["attn"]["qkv"]).reshape(len(cells), 3, c.num_heads, dh)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        q, k = q * cos + rotate_half(q) * sin, k * cos + rotate_half(k) * sin
        group = [(s,) if full else (s, i // c.window, j // c.window) for s, i, j in cells]
        y = np.zeros_like(q)
        for g in set(group):
            idx = [n for n, other in enumerate(group) if other == g]
            logits = np.einsum("qhd,khd->hqk", q[idx], k[idx]) / math.sqrt(dh)
            weights = np.exp(logits - logits.max(-1, keepdims=True))
            weights /= weights.sum(-1, keepdims=True)
            y[idx] = np.einsum("hqk,khd->qhd", weights, v[idx])
        x = x + dense(y.reshape(len(cells), -1), block["attn"]["proj"])
        hidden = rms(x, block["norm2"]["scale"])
        gate = dense(hidden, block["mlp"]["gate_proj"])
        x = x + dense(gate / (1 + np.exp(-gate)) * dense(hidden, block["mlp"]["up_proj"]), block["mlp"]["down_proj"])

    merger = p["merger"]
    x = rms(x, merger["ln_q"]["scale"])
    index = {cell: n for n, cell in enumerate(cells)}
    groups = np.stack([np.concatenate([x[index[(s, gi * ms + a, gj * ms + b)]] for a in range(ms) for b in range(ms)])
                       for s in range(slices) for gi in range(rows // ms) for gj in range(cols // ms)])
    hidden = dense(groups, merger["mlp_0"])
    hidden = 0.5 * hidden * (1 + np.vectorize(math.erf)(hidden / math.sqrt(2)))
    return dense(hidden, merger["mlp_2"])


def _float64_tree(tree):
    if isinstance(tree, dict):
        return {k: _float64_tree(v) for k, v in tree.items()}
    return np.asarray(tree, np.float64)
