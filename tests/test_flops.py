"""stmerge_jax.flops against XLA's own count, and the schedule helpers that use it."""

import jax
import jax.numpy as jnp
import pytest

import stmerge_jax as sm
from stmerge_jax.flops import (
    QWEN25_7B_LLM,
    ViTSize,
    budget_schedule,
    constant_r_schedule,
    decoder_layer_flops,
    rope_vit_flops,
    vit_flops,
    vlm_prefill_flops,
)
from stmerge_jax.models import qwen_vit, siglip
from stmerge_jax.schedule import MergeSchedule, keep_ratio_schedule


def _xla_flops(model, shape):
    image = jnp.zeros(shape, jnp.float32)
    params = jax.eval_shape(model.init, jax.random.key(0), image)
    params = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), params)
    analysis = jax.jit(lambda p, x: model.apply(p, x)[0]).lower(params, image).compile().cost_analysis()
    return (analysis[0] if isinstance(analysis, list) else analysis)["flops"]


@pytest.mark.parametrize("schedule", ["none", "dense", "window"])
def test_model_matches_xla_cost_analysis(schedule):
    # Unrolled layers: XLA counts a scan's body once, whatever its trip count.
    grid = (1, 24, 24)
    steps = {
        "none": MergeSchedule(),
        "dense": MergeSchedule.uniform(sm.MergeConfig(sigma=1.0), [0, 2], [300, 100]),
        "window": MergeSchedule.uniform(sm.MergeConfig(sigma=1.0, window=1), [1], [400]),
    }[schedule]
    model = siglip.Module(num_classes=32, patch_size=(14, 14), width=128, depth=3, mlp_dim=512, num_heads=4,
                          pool_type="none", scan=False, schedule=steps)
    predicted = vit_flops(model.size, grid, steps)["total"]
    assert abs(predicted / _xla_flops(model, (1, 336, 336, 3)) - 1) < 0.10


def test_keep_ratio_schedule_hits_its_target_and_coarsens():
    grid = (1, 73, 73)
    for keep in (0.5, 0.3, 0.1):
        for config in (sm.MergeConfig(sigma=1.0), sm.tome_config()):
            schedule = keep_ratio_schedule(grid, keep, config, layers=[0, 1, 2, 3])
            plan = schedule.plan(grid, depth=6)
            assert plan[-1][1] == round(keep * 73 * 73)
    lattice = keep_ratio_schedule(grid, 0.1, sm.lattice_tome_config(), layers=[0, 1, 2, 3])
    assert [s.config.stride for s in lattice.steps] == [(1, 1, 2), (1, 1, 2), (1, 1, 4), (1, 1, 16)]
    with pytest.raises(ValueError, match="out of reach"):
        keep_ratio_schedule((1, 4, 4), 0.01, sm.MergeConfig(stride=(1, 1, 1)), layers=[0])
    with pytest.raises(ValueError, match=r"keep must be a fraction in \(0, 1\]"):
        keep_ratio_schedule(grid, 1.5, sm.MergeConfig(), layers=[0])


def test_budget_schedule_is_the_largest_that_fits():
    size = ViTSize(width=768, depth=12, mlp_dim=3072, num_heads=12, patch=(16, 16))
    grid = (1, 32, 32)
    base = vit_flops(size, grid)["total"]
    for budget in (0.6, 0.3):
        schedule = budget_schedule(size, grid, budget, sm.MergeConfig(stride=(1, 3, 3), sigma=1.0), layers=[0, 1])
        kept = schedule.plan(grid, 12)[-1][1]
        assert vit_flops(size, grid, schedule)["total"] <= budget * base
        bigger = keep_ratio_schedule(grid, (kept + 1) / 1024, sm.MergeConfig(stride=(1, 3, 3), sigma=1.0), [0, 1])
        assert vit_flops(size, grid, bigger)["total"] > budget * base
    with pytest.raises(ValueError, match="budget must be a fraction"):
        budget_schedule(size, grid, 0.0, sm.MergeConfig(), layers=[0])


@pytest.mark.parametrize("unit, merging", [("group", False), ("group", True), ("token", True)])
def test_rope_vit_matches_xla_cost_analysis(unit, merging):
    from stmerge_jax.flops import rope_vit_flops
    from stmerge_jax.models import qwen_vit

    config = qwen_vit.Config(width=64, depth=4, num_heads=2, mlp_dim=172, out_width=64, patch=4, window=4,
                             full_attention=(1, 3))
    shape = (1, 4, 48, 48, 3)
    grid, per_unit = qwen_vit.unit_grid(config, shape, unit)
    schedule = (MergeSchedule.uniform(sm.MergeConfig(sigma=1.0, sigma_t=1.0), [1], [sm.max_merge(
        sm.init_state(1, grid), sm.MergeConfig()) // 2]) if merging else MergeSchedule())
    model = qwen_vit.QwenViT(config, schedule, merge_unit=unit)
    predicted = rope_vit_flops(config, grid, per_unit, schedule)["total"]
    assert abs(predicted / _xla_flops(model, shape) - 1) < 0.10


def _cut(r, tokens=256, depth=6):
    """ToMe's `model.r = r`: r in every layer, cut to half of a layer's tokens."""
    out = []
    for _ in range(depth):
        out.append(min(r, tokens // 2))
        tokens -= out[-1]
    return out


def test_tomes_own_schedule_matches_a_flops_target():
    size = ViTSize(width=64, depth=6, mlp_dim=128, num_heads=4, patch=(14, 14))
    grid = (1, 16, 16)
    def cost(schedule):
        return vit_flops(size, grid, schedule)["total"]

    for keep in (0.5, 0.1):
        target = vit_flops(size, grid, keep_ratio_schedule(grid, keep, sm.MergeConfig(sigma=1.0), [0, 1]))["total"]
        r, own = constant_r_schedule(grid, range(6), target, sm.tome_config(), cost)
        assert [(s.layer, s.r) for s in own.steps] == list(enumerate(_cut(r)))
        flops = [vit_flops(size, grid, sm.MergeSchedule.uniform(sm.tome_config(), range(6), _cut(q)))["total"]
                 for q in (r - 1, r, r + 1)]
        assert abs(flops[1] - target) <= min(abs(flops[0] - target), abs(flops[2] - target))
    with pytest.raises(ValueError, match="target_flops must be a number > 0"):
        constant_r_schedule(grid, range(6), 0.0, sm.tome_config(), cost)
    with pytest.raises(ValueError, match="layers must be distinct increasing"):
        constant_r_schedule(grid, [3, 1], target, sm.tome_config(), cost)
    r, own = constant_r_schedule(grid, [1, 4], target, sm.tome_config(), cost)  # only where the encoder may merge
    assert [s.layer for s in own.steps] == [1, 4] and [s.r for s in own.steps] == _cut(r)[:2]


def test_vlm_prefill_flops_counts_the_tokens_the_merger_gives():
    encoder = qwen_vit.VARIANTS["7B"]
    groups, _ = qwen_vit.unit_grid(encoder, (1, 16, 448, 448, 3), "group")  # 8 slices of 16 x 16 groups
    tokens, _ = qwen_vit.unit_grid(encoder, (1, 16, 448, 448, 3), "token")
    base = vlm_prefill_flops(encoder, QWEN25_7B_LLM, groups, 4, 64)
    assert base["visual_tokens"] == 8 * 16 * 16
    assert base["llm"] == QWEN25_7B_LLM.depth * decoder_layer_flops([(QWEN25_7B_LLM, 2048 + 64)], 2048 + 64)
    assert base["encoder"] == rope_vit_flops(encoder, groups, 4)["total"]
    merged = vlm_prefill_flops(encoder, QWEN25_7B_LLM, groups, 4, 64,
                               keep_ratio_schedule(groups, 0.3, sm.MergeConfig(stride=(2, 2, 2)), [7]))
    assert merged["visual_tokens"] == round(0.3 * 2048) and merged["total"] < 0.5 * base["total"]
    single = vlm_prefill_flops(encoder, QWEN25_7B_LLM, tokens, 1, 64,
                               keep_ratio_schedule(tokens, 0.3, sm.MergeConfig(stride=(2, 2, 2)), [7]))
    assert single["visual_tokens"] == 2048 and single["llm"] == base["llm"]  # unmerged before the merger
    assert single["encoder"] < base["encoder"]
