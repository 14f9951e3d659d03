"""Choose a merge schedule for a budget: the layers that merge and r in each, scored on calibration data.

The search space is every schedule that merges in at most `max_steps` of the allowed `layers`, each
step keeping one of the fractions `keeps` of the tokens that reach it (strides coarsened where a
step must remove more than its queues hold, `schedule.removal_schedule`). Costs are cheap (analytic
FLOPs, or a latency model fitted to a few measured calls), so every schedule is costed; scores are
not (each schedule is a new static shape: one compile and one forward pass over the calibration
set), so only the schedules on the frontier of the budget are scored: those that fit and that no
other fitting schedule dominates by keeping at least as many tokens in every layer. The frontier
is exact for any score that does not fall when tokens are kept (fidelity to the unmerged model is
such a score, up to noise); `max_scored` caps it, keeping its most expensive members.

    size = flops.ViTSize(...)                       # or model.size
    result = tune(score=fidelity(encode, images), cost=flops_cost(size, grid), budget=0.5,
                  grid=grid, depth=size.depth, config=method_config("st-merge", grid), layers=[0, 1, 2, 3])
    result.schedule                                 # static: r per layer fixed, ready for the model
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence

import jax
import numpy as np

from stmerge_jax.flops import ViTSize, vit_flops
from stmerge_jax.merge import unmerge
from stmerge_jax.schedule import MergeConfig, MergeSchedule, Triple, removal_schedule

KEEPS = (0.9, 0.75, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A schedule of the search space, its cost and (if it was on the scored frontier) its score."""

    schedule: MergeSchedule
    cost: float
    tokens: tuple[int, ...]  # tokens leaving each layer (after its merge)
    score: float | None = None


@dataclasses.dataclass(frozen=True)
class TuneResult:
    schedule: MergeSchedule  # the best scored schedule within the budget
    cost: float
    score: float
    budget: float
    candidates: tuple[Candidate, ...]  # the whole space, in search order (for plots)

    @property
    def scored(self) -> tuple[Candidate, ...]:
        return tuple(c for c in self.candidates if c.score is not None)


def search_space(grid: Triple, depth: int, config: MergeConfig, layers: Sequence[int],
                 keeps: Sequence[float] = KEEPS, max_steps: int = 2) -> list[MergeSchedule]:
    """Every distinct schedule merging in 1..max_steps of `layers`, each step keeping a fraction in `keeps`
    of the tokens that reach it (the unmerged schedule first)."""
    layers = sorted(set(_ints("layers", layers, 0)))
    if not layers or layers[-1] >= depth:
        raise ValueError(f"layers must name at least one layer in [0, {depth}), got {layers}")
    if not keeps or not all(isinstance(k, (int, float)) and not isinstance(k, bool) and 0 < k < 1 for k in keeps):
        raise ValueError(f"keeps must be fractions in (0, 1), got {keeps!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    n = math.prod(grid)
    out, seen = [MergeSchedule()], {()}
    for k in range(1, min(max_steps, len(layers)) + 1):
        for where in itertools.combinations(layers, k):
            for fractions in itertools.product(sorted(set(keeps), reverse=True), repeat=k):
                removals, tokens = [], n
                for f in fractions:
                    removals.append(tokens - max(1, round(f * tokens)))
                    tokens -= removals[-1]
                key = tuple(zip(where, removals))
                if key in seen:
                    continue
                try:
                    schedule = removal_schedule(grid, removals, config, where)
                    schedule.plan(grid, depth)
                except ValueError:
                    continue  # out of reach for this stride
                seen.add(key)
                out.append(schedule)
    return out


def tune(score: Callable[[MergeSchedule], float], cost: Callable[[MergeSchedule], float], budget: float, *,
         grid: Triple, depth: int, config: MergeConfig, layers: Sequence[int], keeps: Sequence[float] = KEEPS,
         max_steps: int = 2, max_scored: int = 16, progress: Callable | None = None) -> TuneResult:
    """The schedule with the best `score` among those whose `cost` is at most `budget`.

    score(schedule): higher is better (e.g. `fidelity`); cost(schedule): in the budget's units (e.g.
    `flops_cost`: a fraction of the unmerged FLOPs; `LatencyModel.cost`: ms). progress: an optional
    wrapper of an iterable (e.g. tqdm) around the scoring loop. ValueError, before any scoring, if no
    schedule of the space fits.
    """
    if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not budget > 0:
        raise ValueError(f"budget must be a positive number, got {budget!r}")
    if isinstance(max_scored, bool) or not isinstance(max_scored, int) or max_scored < 1:
        raise ValueError(f"max_scored must be an int >= 1, got {max_scored!r}")
    space = [Candidate(s, float(cost(s)), tuple(m for _, m in s.plan(grid, depth)))
             for s in search_space(grid, depth, config, layers, keeps, max_steps)]
    fits = [c for c in space if c.cost <= budget]
    if not fits:
        cheapest = min(space, key=lambda c: c.cost)
        raise ValueError(f"no schedule fits the budget {budget}: the cheapest of the {len(space)} in the space "
                         f"costs {cheapest.cost:.4g} (keep less, merge earlier, or allow more steps)")
    frontier = [c for c in fits if not any(_dominates(o, c) for o in fits)]
    frontier = sorted(frontier, key=lambda c: -c.cost)[:max_scored]
    chosen = {id(c) for c in frontier}
    scores = {}
    for c in (progress(frontier) if progress else frontier):
        scores[id(c)] = float(score(c.schedule))
    candidates = tuple(dataclasses.replace(c, score=scores[id(c)]) if id(c) in chosen else c for c in space)
    best = max((c for c in candidates if c.score is not None), key=lambda c: (c.score, -c.cost))
    return TuneResult(best.schedule, best.cost, best.score, float(budget), candidates)


def _dominates(a: Candidate, b: Candidate) -> bool:
    """a keeps at least as many tokens as b in every layer, and more in one."""
    return a.tokens != b.tokens and all(x >= y for x, y in zip(a.tokens, b.tokens))


def flops_cost(size: ViTSize, grid: Triple) -> Callable[[MergeSchedule], float]:
    """schedule -> the encoder's FLOPs as a fraction of the unmerged encoder's (`flops.vit_flops`)."""
    base = vit_flops(size, grid)["total"]
    return lambda schedule: vit_flops(size, grid, schedule)["total"] / base


@dataclasses.dataclass(frozen=True)
class LatencyModel:
    """ms = intercept + slope * (FLOPs fraction): a line through measured calls, to cost schedules in ms
    without timing each one (measure a few with `fit`, then check the chosen one by timing it)."""

    intercept: float
    slope: float
    flops: Callable[[MergeSchedule], float]

    @classmethod
    def fit(cls, flops: Callable[[MergeSchedule], float], schedules: Sequence[MergeSchedule],
            ms: Sequence[float]) -> LatencyModel:
        """Least squares over (flops(schedule), ms) of two or more measured schedules of different cost."""
        x = np.array([flops(s) for s in schedules], np.float64)
        y = np.asarray(ms, np.float64)
        if len(x) != len(y) or len(x) < 2 or np.ptp(x) == 0:
            raise ValueError(f"need two or more schedules of different FLOPs with one time each, got {len(x)} "
                             f"schedules ({np.unique(x).size} distinct costs) and {len(y)} times")
        if not np.all(np.isfinite(y)) or np.any(y <= 0):
            raise ValueError(f"times must be positive milliseconds, got {list(y)}")
        slope, intercept = np.polyfit(x, y, 1)
        return cls(float(intercept), float(slope), flops)

    def cost(self, schedule: MergeSchedule) -> float:
        return self.intercept + self.slope * self.flops(schedule)


def mean_cosine(a, b) -> float:
    """Mean cosine similarity of a and b along their last axis (float64)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} and {b.shape}")
    norms = np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return float(np.mean((a * b).sum(-1) / norms))


def fidelity(encode: Callable[[MergeSchedule], tuple[jax.Array, object]]) -> Callable[[MergeSchedule], float]:
    """schedule -> mean cosine similarity of the encoder's output tokens, unmerged onto the grid, with the
    unmerged encoder's on the same calibration inputs.

    encode(schedule) -> (tokens (B, M, D), merge state): the encoder with that schedule applied to the
    calibration set (e.g. `lambda s: siglip.Module(..., schedule=s).apply(params, images)` with its
    aux's "merge_state").
    """
    tokens, state = encode(MergeSchedule())
    base = np.asarray(unmerge(tokens, state))
    return lambda schedule: mean_cosine(unmerge(*encode(schedule)), base)


def _ints(name: str, values, minimum: int) -> list[int]:
    values = list(values)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= minimum for v in values):
        raise ValueError(f"{name} must be ints >= {minimum}, got {values!r}")
    return values
