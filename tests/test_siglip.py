"""stmerge_jax.models.siglip: parity with openpi's SigLIP, merging inside it, resolution, views, errors."""

import json
import pathlib

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stmerge_jax as sm
from stmerge_jax.models import siglip
from stmerge_jax.schedule import MergeSchedule

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"
SMALL = dict(num_classes=32, patch_size=(14, 14), width=64, depth=6, mlp_dim=128, num_heads=4, pool_type="none")


@pytest.fixture(scope="module")
def fixture():
    data = np.load(FIXTURES / "openpi_siglip_small.npz")
    params = flax.traverse_util.unflatten_dict(
        {tuple(k.split("/")[1:]): data[k] for k in data.files if k.startswith("params/")}
    )
    return data, params


@pytest.mark.parametrize("scan", [True, False])
def test_reproduces_openpi_without_merging(fixture, scan):
    data, params = fixture
    model = siglip.Module(**SMALL, scan=scan)
    params = siglip.convert_layout(params, scan=scan)
    init = model.init(jax.random.key(0), data["images"][:1])["params"]
    assert jax.tree.structure(init) == jax.tree.structure(params)
    assert jax.tree.map(np.shape, init) == jax.tree.map(np.shape, params)
    tokens, out = jax.jit(model.apply)({"params": params}, data["images"])
    np.testing.assert_allclose(tokens, data["tokens"], rtol=1e-5, atol=1e-5)
    for layer in range(6):
        np.testing.assert_allclose(out["encoder"][f"block{layer:02d}"]["+mlp"], data[f"block{layer:02d}/+mlp"],
                                   rtol=1e-5, atol=1e-5)


def test_so400m_tree_is_openpis():
    reference = json.loads((FIXTURES / "openpi_siglip_so400m_params.json").read_text())
    model = siglip.Module(num_classes=2048, variant="So400m/14", pool_type="none", scan=True, dtype_mm="float32",
                          schedule=MergeSchedule.uniform(sm.MergeConfig(), [2], [128]))
    image = jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.float32)
    shapes = jax.eval_shape(model.init, jax.random.key(0), image)["params"]
    flat = {"/".join(k): list(v.shape) for k, v in flax.traverse_util.flatten_dict(shapes).items()}
    assert flat == {k: v["shape"] for k, v in reference["params"].items()}
    tokens, _ = jax.eval_shape(lambda p, x: model.apply({"params": p}, x), shapes, image)
    assert tokens.shape == (1, 128, 2048)


@pytest.fixture(scope="module")
def merged(fixture):
    data, params = fixture
    config = sm.MergeConfig(stride=(1, 2, 2), sigma=2.0, window=2)
    schedule = MergeSchedule.uniform(config, [1, 3], [100, 60])
    return data, params, schedule


def test_merging_static_shapes_and_layouts_agree(merged):
    data, params, schedule = merged
    scanned = siglip.Module(**SMALL, scan=True, schedule=schedule)
    looped = siglip.Module(**SMALL, scan=False, schedule=schedule)
    tokens, out = jax.jit(scanned.apply)({"params": params}, data["images"])
    tokens2, _ = jax.jit(looped.apply)({"params": siglip.convert_layout(params, scan=False)}, data["images"])
    assert tokens.shape == (2, 96, 32)
    np.testing.assert_allclose(tokens, tokens2, rtol=1e-6, atol=1e-6)
    state = out["merge_state"]
    np.testing.assert_array_equal(state.size.sum(1), [256, 256])
    assert [out["encoder"][f"block{i:02d}"]["+mlp"].shape[1] for i in range(6)] == [256, 156, 156, 96, 96, 96]
    # Layers before the first merge are the unmerged model's.
    plain, plain_out = siglip.Module(**SMALL, scan=True).apply({"params": params}, data["images"])
    np.testing.assert_allclose(out["encoder"]["block00"]["+mlp"], plain_out["encoder"]["block00"]["+mlp"], atol=1e-6)


def test_merging_under_vmap_grad_and_bfloat16(merged):
    data, params, schedule = merged
    model = siglip.Module(**SMALL, scan=True, schedule=schedule)
    tokens, _ = model.apply({"params": params}, data["images"])
    per_example = jax.vmap(lambda im: model.apply({"params": params}, im[None])[0][0])(jnp.asarray(data["images"]))
    np.testing.assert_allclose(per_example, tokens, rtol=1e-5, atol=1e-5)
    grads = jax.grad(lambda p: jnp.sum(model.apply({"params": p}, data["images"], train=True)[0] ** 2))(params)
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["Transformer"]["encoderblock"]["MlpBlock_0"]["Dense_0"]["kernel"]).sum()) > 0
    half = siglip.Module(**SMALL, scan=True, schedule=schedule, dtype_mm="bfloat16")
    tokens16, out16 = jax.jit(half.apply)({"params": params}, data["images"])
    assert tokens16.dtype == jnp.bfloat16 and tokens16.shape == tokens.shape
    assert np.isfinite(np.asarray(tokens16, np.float32)).all()


@pytest.mark.parametrize("proportional", [True, False])
def test_proportional_attention_makes_merged_duplicates_exact(fixture, proportional):
    """Two identical frames attend jointly like one; merging half of the copies at layer 0
    keeps that exact only if the merged keys weigh their size (ToMe's log-size bias)."""
    data, params = fixture
    image = data["images"][:1]
    single, _ = siglip.Module(**SMALL, scan=True).apply({"params": params}, image)
    config = sm.MergeConfig(stride=(2, 1, 1), proportional_attention=proportional)
    model = siglip.Module(**SMALL, scan=True, temporal=True, schedule=MergeSchedule.uniform(config, [0], [128]))
    tokens, out = model.apply({"params": params}, np.stack([image, image], axis=1))
    dense = np.asarray(sm.unmerge(tokens, out["merge_state"]))[0].reshape(2, 256, 32)
    error = np.abs(dense - np.asarray(single)[0]).max()
    assert (error < 1e-4) if proportional else (error > 1e-3)


def test_views_are_independent_images(fixture):
    data, params = fixture
    schedule = MergeSchedule.uniform(sm.MergeConfig(sigma=1.5), [0], [128])
    model = siglip.Module(**SMALL, scan=True, schedule=schedule)
    views = np.stack([data["images"][0], data["images"][1], data["images"][0][::-1]])[None]  # (1, 3, H, W, 3)
    tokens, out = model.apply({"params": params}, views)
    assert tokens.shape == (1, 3 * 128, 32) and out["merge_state"].size.shape == (3, 128)
    for v in range(3):
        alone, _ = model.apply({"params": params}, views[:, v])
        np.testing.assert_allclose(tokens[:, v * 128:(v + 1) * 128], alone, rtol=1e-5, atol=1e-5)


def test_frames_merge_over_time(fixture):
    data, params = fixture
    config = sm.MergeConfig(stride=(2, 2, 2), sigma=1.0, sigma_t=1.0, window=1)
    model = siglip.Module(**SMALL, scan=True, temporal=True, schedule=MergeSchedule.uniform(config, [1], [300]))
    frames = np.stack([data["images"][0]] * 3 + [data["images"][1]], axis=0).reshape(2, 2, 224, 224, 3)
    tokens, out = model.apply({"params": params}, frames)
    assert tokens.shape == (2, 512 - 300, 32)
    assert out["merge_state"].grid == (2, 16, 16)


def test_posemb_resampling(fixture):
    data, params = fixture
    posemb = jnp.asarray(params["pos_embedding"])
    np.testing.assert_array_equal(siglip.resample_posemb(posemb, (16, 16), (16, 16)), posemb)
    # A linear field stays linear under bilinear upsampling (half-pixel centres), away from the clamped border.
    yy, xx = np.meshgrid(np.arange(8.0), np.arange(8.0), indexing="ij")
    field = np.stack([2 * yy - 3 * xx + 1, yy + xx], -1).reshape(1, 64, 2)
    up = np.asarray(siglip.resample_posemb(jnp.asarray(field), (8, 8), (16, 16))).reshape(16, 16, 2)
    cy, cx = np.meshgrid((np.arange(16) + 0.5) / 2 - 0.5, (np.arange(16) + 0.5) / 2 - 0.5, indexing="ij")
    want = np.stack([2 * cy - 3 * cx + 1, cy + cx], -1)
    np.testing.assert_allclose(up[1:-1, 1:-1], want[1:-1, 1:-1], atol=1e-5)
    # A 224-px checkpoint runs at 448 px: on the fly equals the one-off transform.
    image = np.asarray(jax.image.resize(jnp.asarray(data["images"][:1]), (1, 448, 448, 3), "bilinear"))
    model = siglip.Module(**SMALL, scan=True)
    on_the_fly, _ = model.apply({"params": params}, image)
    resized = siglip.resample_posemb_params(params, (32, 32))
    assert resized["pos_embedding"].shape == (1, 1024, 64)
    one_off, _ = model.apply({"params": resized}, image)
    assert on_the_fly.shape == (1, 1024, 32)
    np.testing.assert_allclose(on_the_fly, one_off, rtol=1e-6, atol=1e-6)
    # Non-square: 224x448 px is a 16x32 grid; a remainder below one patch is dropped.
    tall, _ = model.apply({"params": params}, np.zeros((1, 230, 460, 3), np.float32))
    assert tall.shape == (1, 16 * 32, 32)


class TestBadInput:
    model = siglip.Module(**SMALL, scan=True)

    def _init(self, model, shape):
        return jax.eval_shape(model.init, jax.random.key(0), jax.ShapeDtypeStruct(shape, jnp.float32))

    def test_image_rank_and_channels(self):
        with pytest.raises(ValueError, match=r"\(B, H, W, 3\) or \(B, T, H, W, 3\), got shape \(224, 224, 3\)"):
            self._init(self.model, (224, 224, 3))
        with pytest.raises(ValueError, match=r"got shape \(1, 224, 224, 4\)"):
            self._init(self.model, (1, 224, 224, 4))
        with pytest.raises(ValueError, match="smaller than one 14x14 patch"):
            self._init(self.model, (1, 10, 224, 3))
        with pytest.raises(ValueError, match="temporal=True needs frames"):
            self._init(siglip.Module(**SMALL, temporal=True), (1, 224, 224, 3))

    def test_schedule_errors(self):
        over = MergeSchedule.uniform(sm.MergeConfig(), [0, 1], [150, 150])
        with pytest.raises(ValueError, match=r"layer 1: r=150 is above the cap 42"):
            self._init(siglip.Module(**SMALL, schedule=over), (1, 224, 224, 3))
        late = MergeSchedule.uniform(sm.MergeConfig(), [6], [10])
        with pytest.raises(ValueError, match="merge layer 6 is out of range for an encoder of depth 6"):
            self._init(siglip.Module(**SMALL, schedule=late), (1, 224, 224, 3))
        with pytest.raises(ValueError, match="strictly increasing"):
            MergeSchedule.uniform(sm.MergeConfig(), [2, 1], [10, 10])
        with pytest.raises(ValueError, match="schedule must be a MergeSchedule"):
            self._init(siglip.Module(**SMALL, schedule="layer 1, r 10"), (1, 224, 224, 3))

    def test_variants(self):
        assert siglip.decode_variant("So400m/14") == {"width": 1152, "depth": 27, "mlp_dim": 4304, "num_heads": 16,
                                                      "patch_size": (14, 14)}
        with pytest.raises(ValueError, match="unknown variant 'So500m/14'"):
            siglip.Module(variant="So500m/14")
        with pytest.raises(ValueError, match="unknown variant 'B/x'"):
            siglip.Module(variant="B/x")

    def test_convert_layout_needs_a_siglip_tree(self):
        with pytest.raises(ValueError, match="'Transformer' entry"):
            siglip.convert_layout({"PaliGemma": {}}, scan=True)

    def test_unsupported_options(self):
        with pytest.raises(ValueError, match="pool_type 'map' is not supported"):
            self._init(siglip.Module(**{**SMALL, "pool_type": "map"}), (1, 224, 224, 3))
        with pytest.raises(ValueError, match=r"posemb must be \(1, 16\*16, D\)"):
            siglip.resample_posemb(jnp.zeros((1, 100, 4)), (16, 16), (8, 8))
        with pytest.raises(ValueError, match="not a square grid"):
            siglip.resample_posemb_params({"pos_embedding": jnp.zeros((1, 12, 4))}, (4, 4))
