"""stmerge_jax.schedule: merge configs and the ablation presets."""

import dataclasses
import json

import pytest

import stmerge_jax as sm


def test_config_normalises_and_counts_queues():
    config = sm.MergeConfig(stride=[2, 3, 3], window=1, sigma=2)
    assert config.stride == (2, 3, 3) and config.window == (1, 1, 1) and config.sigma == 2.0
    assert config.num_queues == 18
    assert sm.tome_config().num_queues == 2
    hash(config)  # static under jit


def test_ablation_stages_add_one_thing_each():
    stages = sm.ablation_configs(stride=(2, 2, 2), sigma=1.5, sigma_t=1.0, window=2)
    assert list(stages) == ["tome", "tome-lattice", "+queues", "+prior", "+poscorr"]
    assert stages["tome"] == sm.tome_config() and stages["tome"].bipartite and stages["tome"].stride is None
    assert stages["tome-lattice"] == sm.lattice_tome_config() and stages["tome-lattice"].stride == (1, 1, 2)
    changed = []
    names = list(stages)
    for before, after in zip(names, names[1:]):
        a, b = dataclasses.asdict(stages[before]), dataclasses.asdict(stages[after])
        changed.append(sorted(k for k in a if a[k] != b[k]))
    assert changed == [["stride"], ["stride"], ["sigma", "sigma_t", "window"], ["positional_correction"]]


def test_tome_schedules_respect_its_cap_of_half_a_layer():
    grid = (1, 16, 16)
    with pytest.raises(ValueError, match="out of reach for ToMe's split on grid .* in 2 layers: .* needs 4 layers"):
        sm.keep_ratio_schedule(grid, 0.1, sm.tome_config(), [0, 1])
    schedule = sm.keep_ratio_schedule(grid, 0.1, sm.tome_config(), [0, 1, 2, 3])
    assert [s.r for s in schedule.steps] == [76, 76, 52, 26] and schedule.plan(grid, 4)[-1][1] == 26
    assert [s.r for s in sm.keep_ratio_schedule(grid, 0.5, sm.tome_config(), [0, 1]).steps] == [64, 64]
    # at equal tokens in shallow layers: ToMe goes on in the next layers as it needs, ST-Merge stays in [0, 1]
    tome = sm.method_schedule("tome", grid, 0.1, [0, 1], depth=12)
    assert [s.layer for s in tome.steps] == [0, 1, 2, 3] and tome.plan(grid, 12)[-1][1] == 26
    assert [s.layer for s in sm.method_schedule("st-merge", grid, 0.1, [0, 1], depth=12).steps] == [0, 1]
    with pytest.raises(ValueError, match="needs 4 layers"):
        sm.method_schedule("tome", grid, 0.1, [0, 1], depth=3)
    # only into the layers it may merge in (a RoPE ViT's full-attention layers)
    tome = sm.method_schedule("tome", grid, 0.1, [2], depth=12, mergeable=(2, 5, 8, 11))
    assert [s.layer for s in tome.steps] == [2, 5, 8, 11] and tome.plan(grid, 12)[-1][1] == 26
    with pytest.raises(ValueError, match="needs 4 layers"):
        sm.method_schedule("tome", grid, 0.1, [2], depth=12, mergeable=(2, 5, 8))
    with pytest.raises(ValueError, match="above ToMe's cap of half the tokens, 64"):
        sm.removal_schedule(grid, [128, 65], sm.tome_config(), [0, 1])
    with pytest.raises(ValueError, match="has no anchor cells"):
        sm.covering_window(sm.tome_config(), grid)


def test_bool_is_not_an_int():
    with pytest.raises(ValueError, match="stride must be an int or three ints"):
        sm.MergeConfig(stride=True)
    with pytest.raises(ValueError, match="sigma must be a finite number"):
        sm.MergeConfig(sigma=True)


def test_schedule_construction_errors():
    with pytest.raises(ValueError, match="got 1 values of r for 2 layers"):
        sm.MergeSchedule.uniform(sm.MergeConfig(), [0, 1], [3])
    with pytest.raises(ValueError, match=r"MergeStep.r must be an int >= 0, got -2"):
        sm.MergeSchedule.uniform(sm.MergeConfig(), [0], -2)
    with pytest.raises(ValueError, match="MergeStep.config must be a MergeConfig"):
        sm.MergeStep(0, 3, {"stride": 2})
    schedule = sm.MergeSchedule.uniform(sm.MergeConfig(), [1, 3], [10, 0])
    assert schedule.at(1).r == 10 and schedule.at(3) is None and schedule.at(0) is None
    assert schedule.plan((1, 8, 8), depth=4) == ((64, 64), (64, 54), (54, 54), (54, 54))


def test_schedule_dict_round_trip():
    config = sm.MergeConfig(sigma=1.5, window=2, random_anchor=True)
    schedule = sm.keep_ratio_schedule((1, 16, 16), 0.1, config, [0, 1, 2])
    assert sm.MergeSchedule.from_dict(json.loads(json.dumps(schedule.to_dict()))) == schedule
    ordered = dataclasses.replace(schedule, raster_output=True)
    assert ordered.to_dict() == {**schedule.to_dict(), "raster_output": True} and "raster_output" not in schedule.to_dict()
    assert sm.MergeSchedule.from_dict(json.loads(json.dumps(ordered.to_dict()))) == ordered != schedule
    with pytest.raises(ValueError, match="raster_output must be a bool, got 1"):
        sm.MergeSchedule(schedule.steps, raster_output=1)
    with pytest.raises(ValueError, match="not a merge schedule dict"):
        sm.MergeSchedule.from_dict({"steps": [{"layer": 0}]})
    with pytest.raises(ValueError, match="sigma must be"):
        sm.MergeSchedule.from_dict({"steps": [{"layer": 0, "r": 1, "config": {"sigma": -1.0}}]})


def test_removal_schedule_coarsens_and_refuses_what_it_cannot_reach():
    config = sm.MergeConfig(stride=(1, 2, 2), sigma=1.0)
    schedule = sm.removal_schedule((1, 8, 8), [40, 20], config, [0, 2])
    assert [(s.layer, s.r, s.config.stride) for s in schedule.steps] == [(0, 40, (1, 2, 2)), (2, 20, (1, 4, 4))]
    with pytest.raises(ValueError, match="got 1 removals for 2 layers"):
        sm.removal_schedule((1, 8, 8), [40], config, [0, 2])
    with pytest.raises(ValueError, match="removing 64 of 64 tokens in layer 0 is out of reach"):
        sm.removal_schedule((1, 8, 8), [64], config, [0])
