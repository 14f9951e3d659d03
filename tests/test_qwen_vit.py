"""stmerge_jax.models.qwen_vit: Qwen2.5-VL's computation without merging, and ST-Merge inside it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stmerge_jax as sm
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import MergeSchedule
from tests.reference import qwen_vit_reference

SMALL = qwen_vit.Config(width=32, depth=4, num_heads=2, mlp_dim=48, out_width=24, patch=4, window=4,
                        full_attention=(1, 3))


def _video(shape, seed=0):
    return jax.random.uniform(jax.random.key(seed), shape, minval=-1.0, maxval=1.0)


def _params(video, model=None):
    model = model or qwen_vit.QwenViT(SMALL)
    params = model.init(jax.random.key(1), video)["params"]
    # RMSNorm scales start at one; other values make the test see them
    return jax.tree_util.tree_map_with_path(
        lambda path, a: a * (1 + 0.1 * jax.random.normal(jax.random.key(len(str(path))), a.shape))
        if path[-1].key == "scale" else a, params)


# 32 px: 8 x 8 patches in 2 x 2 whole windows (blockwise attention); 24 px: 6 x 6 patches, border windows partial
@pytest.mark.parametrize("side", [32, 24])
@pytest.mark.parametrize("unit", qwen_vit.MERGE_UNITS)
def test_reproduces_the_description_without_merging(side, unit):
    video = _video((1, 4, side, side, 3))
    params = _params(video)
    tokens, state, extras = qwen_vit.QwenViT(SMALL, merge_unit=unit).apply({"params": params}, video)
    expected = qwen_vit_reference(params, np.asarray(video[0]), SMALL)
    assert tokens.shape == (1, 2 * (side // 8) ** 2, 24) and state.num_tokens == tokens.shape[1]
    np.testing.assert_allclose(tokens[0], expected, rtol=1e-4, atol=1e-4)


def test_parameter_tree_has_the_published_names():
    video = _video((1, 2, 16, 16, 3))
    params = qwen_vit.QwenViT(SMALL).init(jax.random.key(0), video)["params"]
    shapes = jax.tree.map(lambda a: a.shape, params)
    assert shapes["patch_embed"] == {"proj": {"kernel": (2, 4, 4, 3, 32)}}  # Conv3d, no bias
    assert shapes["blocks_0"] == {
        "norm1": {"scale": (32,)}, "norm2": {"scale": (32,)},
        "attn": {"qkv": {"kernel": (32, 96), "bias": (96,)}, "proj": {"kernel": (32, 32), "bias": (32,)}},
        "mlp": {name: {"kernel": k, "bias": (k[1],)} for name, k in
                [("gate_proj", (32, 48)), ("up_proj", (32, 48)), ("down_proj", (48, 32))]},
    }
    assert shapes["merger"] == {"ln_q": {"scale": (32,)}, "mlp_0": {"kernel": (128, 128), "bias": (128,)},
                                "mlp_2": {"kernel": (128, 24), "bias": (24,)}}
    assert sorted(k for k in shapes if k.startswith("blocks_")) == [f"blocks_{i}" for i in range(4)]


@pytest.mark.parametrize("proportional", [True, False])
@pytest.mark.parametrize("unit", qwen_vit.MERGE_UNITS)
def test_merging_a_repeated_slice_is_exact(proportional, unit):
    """Frames (a, b, a, b): both slices compute the same. Merging half of slice 1 into slice 0 keeps the
    output exact only if a merged token counts, for each query, its patches in the query's slice."""
    video = _video((1, 2, 32, 32, 3))
    video = jnp.concatenate([video, video], axis=1)
    params = _params(video)
    single, _, _ = qwen_vit.QwenViT(SMALL, merge_unit=unit).apply({"params": params}, video[:, :2])
    grid, _ = qwen_vit.unit_grid(SMALL, video.shape, unit)
    per_slice = grid[1] * grid[2]
    config = sm.MergeConfig(stride=(2, 1, 1), proportional_attention=proportional)
    model = qwen_vit.QwenViT(SMALL, MergeSchedule.uniform(config, [1], [per_slice // 2]), merge_unit=unit)
    tokens, state, extras = model.apply({"params": params}, video)
    assert extras["encoded"].shape[1] == (2 * per_slice - per_slice // 2) * (4 if unit == "group" else 1)
    out = np.asarray(sm.unmerge(tokens, state) if unit == "group" else tokens)[0].reshape(2, -1, 24)
    error = np.abs(out - np.asarray(single)[0]).max()
    assert (error < 1e-4) if proportional else (error > 1e-3)


@pytest.mark.parametrize("correct", [True, False])
def test_merged_tokens_carry_corrected_rope(correct):
    video = _video((2, 2, 32, 32, 3))
    config = sm.MergeConfig(stride=(1, 2, 2), sigma=2.0, positional_correction=correct)
    model = qwen_vit.QwenViT(SMALL, MergeSchedule.uniform(config, [1], [9]))
    params = _params(video)
    _, _, extras = model.apply({"params": params}, video)
    state = extras["merge_state"]
    cos0, sin0 = qwen_vit.unit_rope(SMALL, state.grid, 2)
    if correct:
        cos, sin = sm.merged_rope(cos0, sin0, state)
    else:
        cos, sin = cos0[state.root], sin0[state.root]
    np.testing.assert_allclose(extras["rope"][0], cos.reshape(2, -1, 8), atol=1e-6)
    np.testing.assert_allclose(extras["rope"][1], sin.reshape(2, -1, 8), atol=1e-6)
    assert extras["rope"][0].shape == (2, (16 - 9) * 4, 8)


def test_merging_under_jit_and_grad():
    video = _video((2, 4, 32, 32, 3))
    config = sm.ablation_configs(stride=(1, 2, 2), sigma=1.5, sigma_t=1.0)["+poscorr"]
    schedule = MergeSchedule.uniform(config, [1, 3], [12, 8])
    model = qwen_vit.QwenViT(SMALL, schedule)
    params = _params(video)
    tokens, state, _ = jax.jit(model.apply)({"params": params}, video)
    assert tokens.shape == (2, 32 - 20, 24) and np.all(np.asarray(state.size).sum(1) == 32)
    grads = jax.grad(lambda p: model.apply({"params": p}, video)[0].sum())(params)
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))


class TestBadInput:
    def test_video_shape(self):
        model = qwen_vit.QwenViT(SMALL)
        for shape, message in [((1, 16, 16, 3), "must be \\(B, T, H, W, 3\\)"),
                               ((1, 3, 16, 16, 3), "positive multiple of 2 and sides of 8 px"),
                               ((1, 2, 12, 16, 3), "sides of 8 px")]:
            with pytest.raises(ValueError, match=message):
                model.init(jax.random.key(0), jnp.zeros(shape))

    def test_merges_only_in_full_attention_layers(self):
        schedule = MergeSchedule.uniform(sm.MergeConfig(), [0], [2])
        with pytest.raises(ValueError, match="merge layers \\[0\\] use window attention.*\\[1, 3\\]"):
            qwen_vit.QwenViT(SMALL, schedule).init(jax.random.key(0), jnp.zeros((1, 2, 16, 16, 3)))
        with pytest.raises(ValueError, match="above the cap"):
            qwen_vit.QwenViT(SMALL, MergeSchedule.uniform(sm.MergeConfig(), [1], [4])).init(
                jax.random.key(0), jnp.zeros((1, 2, 16, 16, 3)))
        with pytest.raises(ValueError, match="raster_output is SigLIP's"):
            qwen_vit.QwenViT(SMALL, MergeSchedule(MergeSchedule.uniform(sm.MergeConfig(), [1], [2]).steps,
                                                  raster_output=True)).init(jax.random.key(0), jnp.zeros((1, 2, 16, 16, 3)))

    def test_config(self):
        with pytest.raises(ValueError, match="whole multiple of 4"):
            qwen_vit.Config(width=30, num_heads=3)
        with pytest.raises(ValueError, match="window 7 must be a multiple of merge_size 2"):
            qwen_vit.Config(window=7)
        with pytest.raises(ValueError, match="full_attention must be distinct increasing layers in \\[0, 4\\)"):
            qwen_vit.Config(depth=4, full_attention=(3, 4))
        with pytest.raises(ValueError, match="merge_unit must be one of"):
            qwen_vit.unit_grid(SMALL, (1, 2, 16, 16, 3), "patch")

    def test_seven_b_sizes(self):
        c = qwen_vit.VARIANTS["7B"]
        assert (c.width, c.depth, c.num_heads, c.mlp_dim, c.out_width, c.head_dim) == (1280, 32, 16, 3420, 3584, 80)
        assert c.full_attention == (7, 15, 23, 31) and (c.patch, c.temporal_patch, c.window) == (14, 2, 8)
