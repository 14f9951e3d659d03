"""Merge configuration and schedules: how a step matches tokens, and which layers merge.

A `MergeConfig` is static Python data (hashable, fixed at trace time) that says how one
step partitions and matches tokens; a `MergeSchedule` says at which layers of an
encoder a step runs, with which config and how many tokens (r) it removes. The
static layout arithmetic (how many anchors a stride keeps) lives here too, so that a
schedule can be checked against a grid before anything is traced.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from stmerge_jax.positions import check_grid

Triple = tuple[int, int, int]


def _triple(name: str, value, minimum: int) -> Triple:
    """An int or a 3-sequence of ints, each >= minimum, as a (t, y, x) tuple."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}")
    if isinstance(value, int):
        value = (value, value, value)
    try:
        value = tuple(value)
    except TypeError:
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}") from None
    if len(value) != 3 or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise ValueError(f"{name} must be an int or three ints (t, y, x), got {value!r}")
    if min(value) < minimum:
        raise ValueError(f"{name} entries must be >= {minimum}, got {value!r}")
    return value


def _scale(name: str, value) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0 (or None for no prior), got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class MergeConfig:
    """How one merge step partitions and matches tokens.

    Attributes:
      stride: anchor spacing (st, sy, sx) in patches: the grid is cut into cells of
        st x sy x sx patches and one token per cell is an anchor (destination), the
        others are candidates (sources): K = st*sy*sx queues. Anchors never move, so
        the same config at every merge layer keeps the same anchors and lets the
        remaining candidates drain into them; a later step may coarsen the lattice
        with a multiple of the current stride (e.g. (1, 2, 2) then (1, 4, 4)).
        None: ToMe's bipartite split instead (Bolya et al., ICLR 2023), over the
        current token sequence whatever its order: even positions are sources, odd
        ones destinations, at most half the tokens merge, and the next order is
        [unmerged sources by falling score | destinations]; it re-splits at every
        layer, so no lattice step can follow it.
      random_anchor: draw the anchor's offset in its cell per call from the PRNG key
        given to `merge` (one offset for the whole batch) instead of the cell centre.
      sigma: spatial scale of the Gaussian prior in patches; None: no spatial prior.
      sigma_t: temporal scale of the prior in frames/views; None: no temporal prior.
      separate_frames: never merge tokens of different t (e.g. different cameras).
      window: radius (t, y, x) in anchor cells of the local-window matcher (each
        candidate scores only the anchors of the cells within this radius of its
        own); None: dense matching against every anchor. An int means the same
        radius on all three axes.
      proportional_attention: the model adds log(size) to attention logits (ToMe).
      positional_correction: RoPE models average merged tokens' cos/sin
        (`merge.merged_rope`); models without RoPE ignore it.
    """

    stride: Triple | None = (1, 2, 2)
    random_anchor: bool = False
    sigma: float | None = None
    sigma_t: float | None = None
    separate_frames: bool = False
    window: Triple | None = None
    proportional_attention: bool = True
    positional_correction: bool = True

    def __post_init__(self):
        stride = None if self.stride is None else _triple("stride", self.stride, 1)
        object.__setattr__(self, "stride", stride)
        if stride is None and (self.window is not None or self.random_anchor):
            raise ValueError("ToMe's bipartite split (stride None) has no anchor lattice: window must be None and "
                             f"random_anchor False, got window={self.window!r}, random_anchor={self.random_anchor!r}")
        if self.window is not None:
            object.__setattr__(self, "window", _triple("window", self.window, 0))
        object.__setattr__(self, "sigma", _scale("sigma", self.sigma))
        object.__setattr__(self, "sigma_t", _scale("sigma_t", self.sigma_t))
        if self.separate_frames and stride is not None and stride[0] != 1:
            raise ValueError(
                f"separate_frames=True needs stride[0] == 1 (every frame keeps its own anchors), got stride {stride}"
            )
        for flag in ("random_anchor", "separate_frames", "proportional_attention", "positional_correction"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be a bool, got {getattr(self, flag)!r}")

    @property
    def bipartite(self) -> bool:
        """ToMe's split (stride None) rather than an anchor lattice."""
        return self.stride is None

    @property
    def num_queues(self) -> int:
        """K: one anchor queue and K-1 candidate queues (ToMe's split: 2)."""
        return 2 if self.stride is None else math.prod(self.stride)


def tome_config() -> MergeConfig:
    """ToMe as published (facebookresearch/ToMe, `bipartite_soft_matching`): the alternating split of the
    current sequence, re-split at every layer, no prior, dense matching, size-weighted means and
    proportional attention."""
    return MergeConfig(stride=None, positional_correction=False)


def lattice_tome_config() -> MergeConfig:
    """ToMe's alternation frozen into an anchor lattice: stride (1, 1, 2), every second patch of a row an
    anchor, the same anchors in every layer. Not ToMe (it differs on odd widths and after one step); the
    ablation's bridge from ToMe to queue partitioning, one field away from the next stage."""
    return MergeConfig(stride=(1, 1, 2), positional_correction=False)


def ablation_configs(
    stride: Triple = (1, 2, 2), sigma: float = 2.0, sigma_t: float | None = None, window: Triple | int | None = None
) -> dict[str, MergeConfig]:
    """The stages of the paper's ablation, each one change away from the previous one.

    ToMe as published -> its split on a fixed lattice (stride (1, 1, 2)) -> + queue
    partitioning (stride) -> + spatio-temporal prior (sigma, sigma_t, and the local window
    it allows) -> + positional correction (RoPE).
    """
    lattice = lattice_tome_config()
    queues = dataclasses.replace(lattice, stride=stride)
    prior = dataclasses.replace(queues, sigma=sigma, sigma_t=sigma_t, window=window)
    return {
        "tome": tome_config(),
        "tome-lattice": lattice,
        "+queues": queues,
        "+prior": prior,
        "+poscorr": dataclasses.replace(prior, positional_correction=True),
    }


def lattice_stride(spacing: Triple | None, stride: Triple) -> Triple:
    """A step's stride on the current anchor lattice: stride / spacing per axis."""
    if spacing is None:
        raise ValueError(f"a lattice step (stride {stride}) cannot follow ToMe's bipartite split: ToMe reorders the "
                         "tokens, so no anchor lattice heads them any more")
    if any(s % p for s, p in zip(stride, spacing)):
        raise ValueError(
            f"stride {stride} must be a multiple of the current anchor spacing {spacing}: "
            "a later merge step keeps or coarsens the anchor lattice, it cannot refine it"
        )
    return tuple(s // p for s, p in zip(stride, spacing))


def anchor_count(grid: Triple, stride: Triple) -> int:
    """Anchors that a stride keeps on a grid: one per (possibly partial) cell."""
    return math.prod(-(-g // s) for g, s in zip(grid, stride))


def step_cap(grid: Triple, tokens: int, spacing: Triple | None, config: MergeConfig) -> tuple[int, Triple | None]:
    """The largest r of one step on `tokens` tokens (anchor spacing `spacing`; None after a ToMe step), and the
    spacing after it. ToMe's split merges at most half (its `(t - protected) // 2`); a lattice step every
    token but the anchors."""
    if config.bipartite:
        return tokens // 2, None
    lattice_stride(spacing, config.stride)
    return tokens - anchor_count(grid, config.stride), config.stride


def step_matches(grid: Triple, tokens: int, config: MergeConfig) -> tuple[int, int, int | None]:
    """What one step's matching compares on `tokens` tokens: (candidates, destinations, window cells per
    candidate or None for all destinations); for the FLOPs model."""
    if config.bipartite:
        return tokens - tokens // 2, tokens // 2, None
    anchors = anchor_count(grid, config.stride)
    lattice = tuple(-(-g // st) for g, st in zip(grid, config.stride))
    cells = None if config.window is None else math.prod(2 * w + 1 for w in window_radius(config.window, lattice))
    return tokens - anchors, anchors, cells


def window_radius(window: Triple, lattice: Triple) -> Triple:
    """The local window's radius per axis, clipped to the anchor lattice it scans."""
    return tuple(min(w, size - 1) for w, size in zip(window, lattice))


@dataclasses.dataclass(frozen=True)
class MergeStep:
    """Merge r tokens in `layer` (between its attention and its MLP) with `config`."""

    layer: int
    r: int
    config: MergeConfig

    def __post_init__(self):
        for name in ("layer", "r"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"MergeStep.{name} must be an int >= 0, got {value!r}")
        if not isinstance(self.config, MergeConfig):
            raise ValueError(f"MergeStep.config must be a MergeConfig, got {type(self.config).__name__}")


@dataclasses.dataclass(frozen=True)
class MergeSchedule:
    """Which layers merge, how many tokens each removes and how (static, hashable).

    raster_output: the merged tokens leave the encoder in the raster order of their centroids (`merge.raster_order`)
    instead of the order the merge leaves them in, for a decoder that reads them as a sequence (SigLIP only).
    """

    steps: tuple[MergeStep, ...] = ()
    raster_output: bool = False

    def __post_init__(self):
        if not isinstance(self.raster_output, bool):
            raise ValueError(f"raster_output must be a bool, got {self.raster_output!r}")
        steps = tuple(self.steps)
        if not all(isinstance(s, MergeStep) for s in steps):
            raise ValueError("MergeSchedule.steps must be MergeStep instances")
        layers = [s.layer for s in steps]
        if layers != sorted(set(layers)):
            raise ValueError(f"merge layers must be strictly increasing, got {layers}")
        object.__setattr__(self, "steps", steps)

    @classmethod
    def uniform(cls, config: MergeConfig, layers: Sequence[int], r: int | Sequence[int]) -> MergeSchedule:
        """The same config at each of `layers`, with one r for all or one r per layer."""
        layers = list(layers)
        rs = [r] * len(layers) if isinstance(r, int) else list(r)
        if len(rs) != len(layers):
            raise ValueError(f"got {len(rs)} values of r for {len(layers)} layers")
        return cls(tuple(MergeStep(layer, ri, config) for layer, ri in zip(layers, rs)))

    def to_dict(self) -> dict:
        """JSON-ready form: {"steps": [{"layer", "r", "config": {MergeConfig fields}}, ...]}, with "raster_output":
        true where set (absent otherwise, so that the dicts of schedules without it are what they were)."""
        out = {"steps": [{"layer": s.layer, "r": s.r, "config": dataclasses.asdict(s.config)} for s in self.steps]}
        return {**out, "raster_output": True} if self.raster_output else out

    @classmethod
    def from_dict(cls, data: dict) -> MergeSchedule:
        """Inverse of `to_dict`; every field is checked as in the constructors."""
        try:
            return cls(tuple(MergeStep(s["layer"], s["r"], MergeConfig(**s["config"])) for s in data["steps"]),
                       raster_output=data.get("raster_output", False))  # files from before the option lack it
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a merge schedule dict ({e}): {data!r}") from None

    def at(self, layer: int) -> MergeStep | None:
        """The step that runs in `layer`, if any."""
        return next((s for s in self.steps if s.layer == layer and s.r > 0), None)

    def plan(self, grid: Triple, depth: int) -> tuple[tuple[int, int], ...]:
        """Token counts (into attention, into the MLP) of every layer; checks every step.

        Raises ValueError for a layer outside [0, depth), r above a step's cap, a
        stride that would refine the anchor lattice, or a lattice step after ToMe's.
        """
        tokens, spacing = math.prod(grid), (1, 1, 1)
        for step in self.steps:
            if step.layer >= depth:
                raise ValueError(f"merge layer {step.layer} is out of range for an encoder of depth {depth}")
        counts = []
        for layer in range(depth):
            before = tokens
            step = self.at(layer)
            if step is not None:
                cap, after = step_cap(grid, tokens, spacing, step.config)
                if step.r > cap:
                    how = ("ToMe's split merges at most half" if step.config.bipartite else
                           f"{tokens - cap} anchors for stride {step.config.stride} on grid {grid}")
                    raise ValueError(f"layer {layer}: r={step.r} is above the cap {cap} ({tokens} tokens, {how})")
                tokens, spacing = tokens - step.r, after
            counts.append((before, tokens))
        return tuple(counts)


def keep_ratio_schedule(grid: Triple, keep: float, config: MergeConfig, layers: Sequence[int]) -> MergeSchedule:
    """A schedule that leaves round(keep * N) of the N = prod(grid) tokens after `layers`.

    The removal is split as evenly as possible over the layers (`removal_schedule`); with ToMe's
    split, with the smallest largest share that its cap of half the tokens a layer allows (the later
    layers take less where they cannot take an even share).
    """
    if isinstance(keep, bool) or not isinstance(keep, (int, float)) or not 0.0 < keep <= 1.0:
        raise ValueError(f"keep must be a fraction in (0, 1], got {keep!r}")
    layers = list(layers)
    if not layers:
        raise ValueError("layers must name at least one layer")
    n = math.prod(grid)
    remove = n - max(1, round(keep * n))
    if config.bipartite:
        shares = _halving_shares(n, remove, len(layers))
        if shares is None:
            need = next(k for k in range(1, n) if _most_removed(n, k) >= remove)
            raise ValueError(f"keep={keep} is out of reach for ToMe's split on grid {grid} in {len(layers)} layers: "
                             f"it removes at most half the tokens a layer, so it needs {need} layers")
    else:
        shares = [remove // len(layers) + (i < remove % len(layers)) for i in range(len(layers))]
    try:
        return removal_schedule(grid, shares, config, layers)
    except ValueError:
        raise ValueError(f"keep={keep} is out of reach for stride {config.stride} on grid {grid} in "
                         f"{len(layers)} layers") from None


def _most_removed(tokens: int, layers: int) -> int:
    """The most tokens ToMe's split can remove from `tokens` in `layers` layers (half, rounded down, each)."""
    left = tokens
    for _ in range(layers):
        left -= left // 2
    return tokens - left


def _halving_shares(tokens: int, remove: int, layers: int) -> list[int] | None:
    """`remove` split over `layers` with the smallest largest share that ToMe's cap (half the tokens a layer)
    allows, or None where no split can. For a bound M, taking min(M, cap, what is left) in every layer
    removes the most (a step's result grows with its input), so the smallest M that reaches `remove` that
    way gives the split."""
    if _most_removed(tokens, layers) < remove:
        return None
    for bound in range(-(-remove // layers), tokens // 2 + 1):
        shares, left, n = [], remove, tokens
        for _ in range(layers):
            r = min(bound, n // 2, left)
            shares.append(r)
            n, left = n - r, left - r
        if left == 0:
            return shares
    return None


def removal_schedule(grid: Triple, removals: Sequence[int], config: MergeConfig, layers: Sequence[int]) -> MergeSchedule:
    """`removals[i]` tokens merged away in `layers[i]`, with `config`.

    Where a step's stride cannot remove its share (too few candidates left), the stride is
    coarsened by the config's own stride (e.g. (1, 2, 2) -> (1, 4, 4); the lattice (1, 1, 2) ->
    (1, 1, 4)); ValueError where no coarsening can, and where a share is above half the tokens
    with ToMe's split (which has no lattice to coarsen).
    """
    grid = check_grid(grid)
    layers, removals = list(layers), list(removals)
    if len(layers) != len(removals):
        raise ValueError(f"got {len(removals)} removals for {len(layers)} layers")
    steps, tokens, stride = [], math.prod(grid), config.stride
    if config.bipartite:
        for layer, r in zip(layers, removals):
            if r > tokens // 2:
                raise ValueError(f"removing {r} of {tokens} tokens in layer {layer} is above ToMe's cap of half "
                                 f"the tokens, {tokens // 2}")
            tokens -= r
        return MergeSchedule.uniform(config, layers, removals)
    for layer, r in zip(layers, removals):
        while r > tokens - anchor_count(grid, stride):
            coarser = tuple(s * b for s, b in zip(stride, config.stride))
            if coarser == stride or anchor_count(grid, coarser) == anchor_count(grid, stride):
                raise ValueError(f"removing {r} of {tokens} tokens in layer {layer} is out of reach for stride "
                                 f"{config.stride} on grid {grid}")
            stride = coarser
        steps.append(MergeStep(layer, r, dataclasses.replace(config, stride=stride)))
        tokens -= r
    return MergeSchedule(tuple(steps))


def covering_window(config: MergeConfig, grid: Triple) -> Triple:
    """Smallest window with which `window_match` equals `dense_match` on a fresh grid.

    Beyond the window on an axis with a prior scale sigma_a an anchor is at least
    w_a * s_a + 1 patches away, and it cannot win once its prior penalty exceeds
    that of the candidate's own-cell anchor by more than the cosine range (2):
    (w_a s_a + 1)^2 / sigma_a^2 > 4 + sum_b ((s_b - 1) / sigma_b)^2. Axes without a
    prior need the whole anchor lattice; frames kept apart need radius 0 in t.
    """
    grid = check_grid(grid)
    if config.bipartite:
        raise ValueError("ToMe's bipartite split (stride None) has no anchor cells: it matches densely, no window")
    scales = (config.sigma_t, config.sigma, config.sigma)
    near = sum(((s - 1) / sc) ** 2 for s, sc in zip(config.stride, scales) if sc is not None)
    radius = []
    for axis, (size, step, scale) in enumerate(zip(grid, config.stride, scales)):
        cells = -(-size // step)
        if axis == 0 and config.separate_frames:
            radius.append(0)
        elif scale is None:
            radius.append(cells - 1)
        else:
            w = 0
            while (w * step + 1) ** 2 <= scale**2 * (4.0 + near):
                w += 1
            radius.append(min(w, cells - 1))
    return tuple(radius)


METHODS = ("tome", "st-merge")


def method_config(method: str, grid: Triple) -> MergeConfig:
    """The reference config of a method: ToMe's, or ST-Merge's (K = 4 queues, sigma 1.5, covering window)."""
    if method == "tome":
        return tome_config()
    if method == "st-merge":
        config = MergeConfig(stride=(1, 2, 2), sigma=1.5)
        return dataclasses.replace(config, window=covering_window(config, grid))
    raise ValueError(f"unknown merge method {method!r}: use one of {METHODS}")


def method_schedule(method: str, grid: Triple, keep: float, layers: Sequence[int], depth: int | None = None,
                    mergeable: Sequence[int] | None = None) -> MergeSchedule:
    """`keep_ratio_schedule` with a method's reference config.

    ToMe's split removes at most half the tokens a layer. With `depth` (the encoder's) given, where
    `layers` cannot reach `keep` ToMe goes on in the layers after the last of them, as few as it needs:
    the way to compare it with ST-Merge at equal tokens in shallow layers. `mergeable` names the layers
    it may go on into (e.g. a RoPE ViT's full-attention layers; default every layer up to depth - 1).
    Without depth, or beyond the encoder, ValueError.
    """
    config = method_config(method, grid)
    layers = list(layers)
    if depth is not None and config.bipartite and layers:
        n = math.prod(grid)
        remove = n - max(1, round(keep * n))
        later = [layer for layer in (range(depth) if mergeable is None else mergeable) if layer > layers[-1]]
        while _most_removed(n, len(layers)) < remove and later:
            layers.append(later.pop(0))
    return keep_ratio_schedule(grid, keep, config, layers)
