"""openpi_patch against a stand-in of the openpi modules it touches (tests/openpi_standin)."""

import dataclasses
import importlib
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import openpi_patch
import stmerge_jax as sm

STANDIN = pathlib.Path(__file__).parent / "openpi_standin"
WRIST = "right_wrist_0_rgb"
ST_MERGE = sm.MergeConfig(sigma=1.5, window=2)


def _openpi_modules():
    return {k: v for k, v in sys.modules.items() if k == "openpi" or k.startswith("openpi.")}


@pytest.fixture
def openpi(monkeypatch):
    """The stand-in `openpi` package, imported fresh; the patch is off before and after."""
    saved = _openpi_modules()
    for name in saved:
        del sys.modules[name]
    monkeypatch.syspath_prepend(str(STANDIN))
    yield importlib.import_module("openpi")
    openpi_patch.disable()
    for name in _openpi_modules():
        del sys.modules[name]
    sys.modules.update(saved)


def _obs(resolution=224, wrist_mask=(False, False)):
    images = {k: jnp.asarray(np.random.default_rng(i).uniform(-1, 1, (2, resolution, resolution, 3)), jnp.float32)
              for i, k in enumerate(openpi_patch.IMAGE_KEYS)}
    masks = {k: jnp.ones(2, bool) for k in openpi_patch.IMAGE_KEYS} | {WRIST: jnp.asarray(wrist_mask)}
    from openpi.models import model

    return model.Observation(images=images, image_masks=masks, state=jnp.zeros((2, 8)))


def _build():
    from openpi.models import pi0

    return pi0.Pi0(width=48, rng=jax.random.key(0))


def test_models_built_after_enable_merge(openpi):
    before = _build()
    schedule = sm.keep_ratio_schedule((1, 16, 16), 0.25, ST_MERGE, [0])
    openpi_patch.enable(schedule)
    during = _build()
    assert jax.tree.map(np.shape, during.params) == jax.tree.map(np.shape, before.params)  # the same tree
    tokens, mask = during.embed_prefix(_obs())
    assert tokens.shape == (2, 3 * 64, 48) and mask.shape == (2, 3 * 64)
    assert before.embed_prefix(_obs())[0].shape == (2, 3 * 256, 48)
    openpi_patch.disable()
    assert _build().embed_prefix(_obs())[0].shape == (2, 3 * 256, 48)
    assert during.embed_prefix(_obs())[0].shape == (2, 3 * 64, 48)  # a model keeps what it was built with
    np.testing.assert_array_equal(*(jax.tree.leaves(m.params)[0] for m in (before, during)))


def test_resolution_follows_the_patch_and_keeps_the_tree(openpi):
    from openpi import transforms
    from openpi.models import model

    base = _build()
    with openpi_patch.enabled(resolution=(448, 448)):
        assert model.IMAGE_RESOLUTION == (448, 448)
        assert transforms.ResizeImages(224, 224) == transforms.ResizeImages(448, 448)
        assert transforms.ResizeImages(100, 120).height == 100
        high = _build()
        assert high.params["pos_embedding"].shape == base.params["pos_embedding"].shape == (1, 256, 32)
        tokens, _ = high.embed_prefix(_obs(448))
        assert tokens.shape == (2, 3 * 1024, 48)
        with pytest.raises(ValueError, match="would resize"):
            high.embed_prefix(_obs(224))
    assert model.IMAGE_RESOLUTION == (224, 224) and openpi_patch.settings() is None
    assert transforms.ResizeImages(224, 224).height == 224


def test_dropping_masked_cameras_is_exact(openpi):
    full_tokens, full_mask = _build().embed_prefix(_obs())
    with openpi_patch.enabled(masked_cameras=[WRIST]):
        model = _build()
        tokens, mask = model.embed_prefix(_obs())
        assert tokens.shape == (2, 2 * 256, 48)
        np.testing.assert_array_equal(tokens, full_tokens[:, :512])
        np.testing.assert_array_equal(mask, full_mask[:, :512])
        with pytest.raises(Exception, match="dropped by openpi_patch"):  # raised by a debug callback under jit
            jax.block_until_ready(jax.jit(model.embed_prefix)(_obs(wrist_mask=(False, True))))


def test_enabled_restores_the_previous_settings(openpi):
    first = openpi_patch.enable(sm.MergeSchedule.uniform(ST_MERGE, [0], [100]))
    with openpi_patch.enabled(resolution=(448, 448)) as inner:
        assert openpi_patch.settings() == inner and inner.schedule == sm.MergeSchedule()
    assert openpi_patch.settings() == first
    openpi_patch.disable()
    openpi_patch.disable()  # idempotent
    assert openpi_patch.settings() is None


def test_bad_arguments(openpi):
    with pytest.raises(ValueError, match="schedule must be a stmerge_jax MergeSchedule"):
        openpi_patch.enable({"layers": [0]})
    with pytest.raises(ValueError, match="resolution must be"):
        openpi_patch.enable(resolution=(224,))
    with pytest.raises(ValueError, match="not openpi image keys"):
        openpi_patch.enable(masked_cameras=["top"])
    with pytest.raises(ValueError, match="r=250 is above the cap"):
        openpi_patch.enable(sm.MergeSchedule.uniform(ST_MERGE, [0], [250]))
    assert openpi_patch.settings() is None  # nothing was switched on by a failed call


def test_without_openpi_the_error_says_how_to_get_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "openpi", None)
    with pytest.raises(ImportError, match="openpi is not on PyPI"):
        openpi_patch.enable()


@dataclasses.dataclass(frozen=True)
class _Pi05Config:  # the fields of openpi's Pi0Config that report reads (openpi need not be installed)
    paligemma_variant: str = "gemma_2b"
    action_expert_variant: str = "gemma_300m"
    max_token_len: int = 200
    action_dim: int = 32
    action_horizon: int = 10


def test_report_counts_tokens_and_flops():
    schedule = sm.keep_ratio_schedule((1, 73, 73), 0.1, ST_MERGE, [0, 1, 2])
    out = openpi_patch.report(_Pi05Config(), schedule, resolution=(1024, 1024))
    assert out["tokens_per_camera_unmerged"] == 5329 and out["tokens_per_camera"] == 533
    assert out["prefix_tokens"] == 3 * 533 + 200 and out["cameras"] == 3
    assert out["predicted_speedup"] > 8 and 0 < out["flops_saving"] < 1
    dropped = openpi_patch.report(_Pi05Config("gemma_2b_lora"), schedule, resolution=(1024, 1024),
                                  masked_cameras=[WRIST])
    assert dropped["cameras"] == 2 and dropped["tflops"] < out["tflops"]
    with pytest.raises(ValueError, match="needs an openpi Pi0Config"):
        openpi_patch.report(object())
    with pytest.raises(ValueError, match="not among cameras"):
        openpi_patch.report(_Pi05Config(), masked_cameras=["top"])
    with pytest.raises(ValueError, match="smaller than one 14x14 patch"):
        openpi_patch.report(_Pi05Config(), resolution=(8, 8))


def test_raster_output_reaches_openpis_prefix(openpi):
    """A schedule whose tokens leave SigLIP in raster order gives openpi's prefix the same tokens, reordered."""
    schedule = sm.keep_ratio_schedule((1, 16, 16), 0.3, ST_MERGE, [0])

    def tokens():
        model = _build()  # SigLIP's head starts at zero: give every weight some value
        leaves, tree = jax.tree.flatten(model.params)
        model.params = jax.tree.unflatten(tree, [p + 0.05 * jax.random.normal(jax.random.key(i), p.shape, p.dtype)
                                                 for i, p in enumerate(leaves)])
        return np.asarray(model.embed_prefix(_obs())[0])

    with openpi_patch.enabled(schedule):
        merged = tokens()
    with openpi_patch.enabled(dataclasses.replace(schedule, raster_output=True)):
        ordered = tokens()
    assert ordered.shape == merged.shape and not np.array_equal(ordered, merged)
    n = ordered.shape[1] // 3
    for cam in range(3):  # per camera a permutation of the same tokens
        a, b = (np.sort(t[:, cam * n:(cam + 1) * n].sum(-1), axis=1) for t in (merged, ordered))
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
