"""stmerge_jax.tuner: the search space, the budget, the frontier, the latency model and the fidelity score."""

import jax
import numpy as np
import pytest

import stmerge_jax as sm
from stmerge_jax import tuner
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import siglip
from stmerge_jax.schedule import MergeSchedule

SIZE = ViTSize(width=64, depth=4, mlp_dim=128, num_heads=4, patch=(8, 8))
GRID = (1, 8, 8)
CONFIG = sm.MergeConfig(stride=(1, 2, 2), sigma=1.5)


def _kept(schedule):
    """A score that grows with every token kept in every layer (what fidelity does, without noise)."""
    return float(sum(m for _, m in schedule.plan(GRID, SIZE.depth)))


@pytest.mark.parametrize("budget", [0.9, 0.6, 0.45])
def test_best_within_the_budget_is_found(budget):
    cost = tuner.flops_cost(SIZE, GRID)
    result = tuner.tune(_kept, cost, budget, grid=GRID, depth=SIZE.depth, config=CONFIG, layers=[0, 1, 2])
    result.schedule.plan(GRID, SIZE.depth)  # a valid static schedule
    assert all(isinstance(s.r, int) for s in result.schedule.steps)
    assert result.cost == pytest.approx(cost(result.schedule)) and result.cost <= budget
    # brute force over the whole space: nothing that fits scores higher
    space = tuner.search_space(GRID, SIZE.depth, CONFIG, [0, 1, 2])
    best = max(_kept(s) for s in space if cost(s) <= budget)
    assert result.score == best
    assert all(c.cost <= budget for c in result.scored)
    assert len(result.scored) < sum(cost(s) <= budget for s in space)  # the frontier spared most forward passes


def test_a_user_score_that_prefers_merging_still_respects_the_budget():
    cost = tuner.flops_cost(SIZE, GRID)
    result = tuner.tune(lambda s: -_kept(s), cost, 0.7, grid=GRID, depth=SIZE.depth, config=CONFIG, layers=[1, 3],
                        max_scored=3)
    assert result.cost <= 0.7 and len(result.scored) <= 3


def test_search_space_covers_layers_and_keeps():
    space = tuner.search_space(GRID, SIZE.depth, CONFIG, [0, 2], keeps=(0.5, 0.25), max_steps=2)
    keys = {tuple((s.layer, s.r) for s in schedule.steps) for schedule in space}
    assert () in keys and ((0, 32),) in keys and ((2, 48),) in keys and ((0, 32), (2, 16)) in keys
    assert len(keys) == len(space) == 1 + 2 * 2 + 4


def test_bad_input_is_refused_before_scoring():
    calls = []

    def score(schedule):
        calls.append(schedule)
        return 0.0

    cost = tuner.flops_cost(SIZE, GRID)
    args = dict(grid=GRID, depth=SIZE.depth, config=CONFIG)
    with pytest.raises(ValueError, match="no schedule fits the budget 0.01: the cheapest"):
        tuner.tune(score, cost, 0.01, layers=[0], **args)
    with pytest.raises(ValueError, match="budget must be a positive number"):
        tuner.tune(score, cost, 0, layers=[0], **args)
    with pytest.raises(ValueError, match=r"layers must name at least one layer in \[0, 4\)"):
        tuner.tune(score, cost, 0.5, layers=[4], **args)
    with pytest.raises(ValueError, match="keeps must be fractions"):
        tuner.tune(score, cost, 0.5, layers=[0], keeps=(1.5,), **args)
    with pytest.raises(ValueError, match="max_scored"):
        tuner.tune(score, cost, 0.5, layers=[0], max_scored=0, **args)
    assert calls == []


def test_latency_model_fits_a_line_and_refuses_too_little():
    cost = tuner.flops_cost(SIZE, GRID)
    schedules = [MergeSchedule(), sm.keep_ratio_schedule(GRID, 0.5, CONFIG, [0]),
                 sm.keep_ratio_schedule(GRID, 0.25, CONFIG, [0])]
    ms = [2.0 + 10.0 * cost(s) for s in schedules]
    model = tuner.LatencyModel.fit(cost, schedules, ms)
    assert model.intercept == pytest.approx(2.0) and model.slope == pytest.approx(10.0)
    assert model.cost(schedules[1]) == pytest.approx(ms[1])
    with pytest.raises(ValueError, match="two or more schedules of different FLOPs"):
        tuner.LatencyModel.fit(cost, schedules[:1], ms[:1])
    with pytest.raises(ValueError, match="positive milliseconds"):
        tuner.LatencyModel.fit(cost, schedules, [1.0, -1.0, 2.0])


def test_fidelity_of_the_unmerged_encoder_is_one_and_merging_lowers_it():
    images = jax.random.uniform(jax.random.key(0), (2, 32, 32, 3), minval=-1, maxval=1)
    kwargs = dict(num_classes=None, patch_size=(4, 4), width=32, depth=2, mlp_dim=64, num_heads=2, pool_type="none")
    params = siglip.Module(**kwargs).init(jax.random.key(1), images)

    def encode(schedule):
        tokens, aux = siglip.Module(**kwargs, schedule=schedule).apply(params, images)
        return tokens, aux["merge_state"]

    score = tuner.fidelity(encode)
    assert score(MergeSchedule()) == pytest.approx(1.0)
    grid = (1, 8, 8)
    mild, hard = (score(sm.keep_ratio_schedule(grid, k, CONFIG, [0])) for k in (0.75, 0.25))
    assert 1.0 > mild > hard


def test_mean_cosine():
    a = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert tuner.mean_cosine(a, a) == pytest.approx(1.0)
    assert tuner.mean_cosine(a, np.array([[0.0, 1.0], [0.0, 1.0]])) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="shapes differ"):
        tuner.mean_cosine(a, a[:1])
