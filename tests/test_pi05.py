"""stmerge_jax.models.pi05: parity with openpi's Pi0(pi05=True), merging, masked cameras, training, checkpoints."""

import dataclasses
import json
import pathlib

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import stmerge_jax as sm
from stmerge_jax import checkpoints
from stmerge_jax.flops import vit_flops
from stmerge_jax.models import gemma, pi05
from tests.openpi_fixtures import pi05_small

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"
WRIST = "right_wrist_0_rgb"


@pytest.fixture(scope="module")
def fixture():
    return pi05_small()


@pytest.fixture(scope="module")
def merging(fixture):
    """The fixture's policy with ST-Merge keeping 30% of each camera's tokens after layers 0 and 1."""
    _, config, params, obs = fixture
    schedule = sm.keep_ratio_schedule(config.grid, 0.3, sm.MergeConfig(sigma=2.0, window=2), [0, 1])
    return pi05.Pi05(dataclasses.replace(config, schedule=schedule))


def test_tree_is_openpis(fixture):
    _, config, params, _ = fixture
    init = pi05.Pi05(config).init(jax.random.key(0))
    assert jax.tree.structure(init) == jax.tree.structure(params)
    assert jax.tree.map(np.shape, init) == jax.tree.map(np.shape, params)


def test_reproduces_openpi_without_merging(fixture):
    data, config, params, obs = fixture
    policy = pi05.Pi05(config)
    tokens, mask, ar = policy.embed_prefix(params, obs)
    np.testing.assert_allclose(tokens, data["prefix/tokens"], atol=1e-4, rtol=0)
    np.testing.assert_array_equal(mask, data["prefix/mask"])
    np.testing.assert_array_equal(ar, data["prefix/ar_mask"])
    cache = policy.prefill(params, obs)
    v_t = policy.velocity(params, cache, data["velocity/x_t"], data["velocity/t"])
    np.testing.assert_allclose(v_t, data["velocity/v_t"], atol=1e-4, rtol=0)
    actions = policy.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    np.testing.assert_allclose(actions, data["sample/actions"], atol=1e-4, rtol=0)


def _flow_loss(policy, params, obs, actions, rng, samples):
    """The flow-matching loss written out as openpi's: `samples` (noise, time) pairs per example from openpi's
    draws, each |v(x_t, t) - (noise - actions)|^2 with the velocity from one joint pass over prefix and
    suffix (not the KV cache that compute_loss reuses), averaged over the pairs."""
    _, noise_rng, time_rng = jax.random.split(rng, 3)
    b = actions.shape[0]
    noise = jax.random.normal(noise_rng, (samples * b, *actions.shape[1:])).reshape(samples, b, *actions.shape[1:])
    t = (jax.random.beta(time_rng, 1.5, 1, (samples * b,)) * 0.999 + 0.001).reshape(samples, b)
    assert 0.001 <= t.min() and t.max() <= 1.0
    prefix, prefix_mask, prefix_ar = policy.embed_prefix(params, obs)
    losses = []
    for k in range(samples):
        x_t = t[k][:, None, None] * noise[k] + (1 - t[k][:, None, None]) * actions
        suffix, cond = policy._embed_suffix(params, x_t, t[k])
        mask = jnp.concatenate([prefix_mask, jnp.ones(suffix.shape[:2], bool)], axis=1)
        ar = jnp.concatenate([prefix_ar, policy._suffix_ar()])
        (_, out), _ = policy.llm.apply({"params": params["PaliGemma"]["llm"]}, [prefix, suffix],
                                       jnp.cumsum(mask, axis=1) - 1, pi05.make_attn_mask(mask, ar), [None, cond])
        v_t = pi05._linear(params["action_out_proj"], out)
        losses.append(jnp.mean(jnp.square(v_t - (noise[k] - actions)), axis=-1))
    return jnp.mean(jnp.stack(losses), axis=0)


def test_loss_on_the_cached_prefix_is_openpis_joint_pass(fixture):
    data, config, params, obs = fixture
    policy = pi05.Pi05(config)
    actions, rng = data["sample/actions"], jax.random.key(3)
    for samples in (1, 3):  # 1: openpi's loss; 3: pairs k * B + b of the same draws, averaged
        loss = policy.compute_loss(params, rng, obs, actions, noise_samples=samples)
        assert loss.shape == actions.shape[:2]
        np.testing.assert_allclose(loss, _flow_loss(policy, params, obs, actions, rng, samples), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="noise_samples must be an int >= 1, got 0"):
        policy.compute_loss(params, rng, obs, actions, noise_samples=0)


def test_bfloat16_as_openpi_runs_it(fixture):
    data, config, params, obs = fixture
    policy = pi05.Pi05(dataclasses.replace(config, dtype="bfloat16"))
    actions = policy.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    assert actions.dtype == jnp.float32  # the Euler update stays float32, as openpi's
    np.testing.assert_allclose(actions, data["sample/actions"], atol=0.05, rtol=0)


@pytest.mark.parametrize("merged", [False, True])
def test_query_chunks_keep_the_actions(fixture, merging, merged):
    """The decoder's queries in blocks (784 prefix queries: 3 blocks of 300, padded) and SigLIP's (256 a camera: 3
    blocks of 100; merged, the layers after the merge see 77: one block) give the actions of all at once."""
    data, config, params, obs = fixture
    config = merging.config if merged else config
    whole = pi05.Pi05(dataclasses.replace(config, query_chunk=None))
    for knob, chunk in (("query_chunk", 300), ("vision_query_chunk", 100)):
        chunked = pi05.Pi05(dataclasses.replace(config, **{"query_chunk": None, knob: chunk}))
        np.testing.assert_allclose(chunked.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                                   whole.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                                   atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="vision_query_chunk must be an int >= 1, got 0"):
        dataclasses.replace(config, vision_query_chunk=0)


def test_per_layer_parameters_act_as_openpis_stacked_tree(fixture, merging):
    """`layout="per-layer"` with openpi's tree converted: the merged policy's actions and gradients (SigLIP's merging
    layers and scan segments, the decoder's prefix pass and flow steps) are the stacked tree's."""
    data, _, params, obs = fixture
    per_layer = pi05.convert_layout(params, "per-layer")
    assert "encoderblock_0" in per_layer["PaliGemma"]["img"]["Transformer"] and "layers_0" in per_layer[
        "PaliGemma"]["llm"]
    assert jax.tree.structure(pi05.convert_layout(per_layer, "stacked")) == jax.tree.structure(params)
    unrolled = pi05.Pi05(dataclasses.replace(merging.config, layout="per-layer"))
    assert jax.tree.structure(jax.eval_shape(unrolled.init, jax.random.key(0))) == jax.tree.structure(per_layer)
    np.testing.assert_allclose(unrolled.sample_actions(per_layer, jax.random.key(0), obs, noise=data["sample/noise"]),
                               merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                               atol=2e-5, rtol=0)
    grads = [jax.grad(lambda p, pol=pol: pol.compute_loss(p, jax.random.key(3), obs, data["sample/actions"],
                                                          train=True).mean())(tree)
             for pol, tree in ((merging, params), (unrolled, per_layer))]
    for a, b in zip(jax.tree.leaves(pi05.convert_layout(grads[1], "stacked")), jax.tree.leaves(grads[0])):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
    # the flow steps' own view of a stacked tree: the action expert per layer, nothing else of the decoder
    flow_params = merging.flow_params(params)
    assert merging.flow.config.layout == "per-layer" and unrolled.flow is unrolled and unrolled.flow_params(
        per_layer) is per_layer
    assert set(flow_params["PaliGemma"]) == {"llm"} and "embedder" not in flow_params["PaliGemma"]["llm"]
    cache = merging.prefill(params, obs)
    x_t, time = data["sample/noise"], jnp.full((obs.state.shape[0],), 0.3)
    np.testing.assert_allclose(merging.flow.velocity(flow_params, cache, x_t, time),
                               merging.velocity(params, cache, x_t, time), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="'PaliGemma' entry holding 'llm'"):
        merging.flow_params(params["PaliGemma"])
    with pytest.raises(ValueError, match="layout must be one of"):
        pi05.convert_layout(params, "unrolled")
    with pytest.raises(ValueError, match="with a 'PaliGemma' entry"):
        pi05.convert_layout(params["PaliGemma"], "per-layer")


def test_dropping_a_masked_camera_is_exact(fixture):
    data, config, params, obs = fixture
    masks = {**obs.image_masks, WRIST: np.zeros(2, bool)}
    masked = obs.replace(image_masks=masks)
    dropped = pi05.Pi05(dataclasses.replace(config, masked_cameras=(WRIST,)))
    assert dropped.embed_prefix(params, masked)[0].shape == (2, 2 * 256 + 16, 64)
    full = pi05.Pi05(config).sample_actions(params, jax.random.key(0), masked, noise=data["sample/noise"])
    short = dropped.sample_actions(params, jax.random.key(0), masked, noise=data["sample/noise"])
    np.testing.assert_allclose(short, full, atol=2e-6, rtol=0)  # the same up to float32 summation order
    without = obs.replace(images={k: v for k, v in obs.images.items() if k != WRIST},
                          image_masks={k: v for k, v in masks.items() if k != WRIST})
    np.testing.assert_array_equal(dropped.sample_actions(params, jax.random.key(0), without, noise=data["sample/noise"]),
                                  short)
    with pytest.raises(ValueError, match="in masked_cameras but its image_mask is True"):
        dropped.sample_actions(params, jax.random.key(0), obs)  # the fixture's second example shows that camera
    with pytest.raises(Exception, match="in masked_cameras but its image_mask is True"):  # traced: at run time
        jax.block_until_ready(jax.jit(lambda o: dropped.sample_actions(params, jax.random.key(0), o))(obs))


def test_merging_shrinks_the_prefix_and_runs_for_any_batch(fixture, merging):
    data, _, params, obs = fixture
    n = merging.config.tokens_per_camera
    assert n == round(0.3 * 256)
    tokens, mask, _ = merging.embed_prefix(params, obs)
    assert tokens.shape == (2, 3 * n + 16, 64)
    np.testing.assert_array_equal(mask[:, 2 * n:3 * n], np.repeat(data[f"obs/image_masks/{WRIST}"][:, None], n, 1))
    both = merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    first = jax.tree.map(lambda x: x[:1], obs)
    one = merging.sample_actions(params, jax.random.key(0), first, noise=data["sample/noise"][:1])
    assert np.isfinite(both).all()
    np.testing.assert_allclose(one, both[:1], atol=1e-5)  # examples do not interact
    assert not np.allclose(both, data["sample/actions"], atol=1e-3)  # merging changes the tokens the LM sees


def test_image_keys_are_each_layers_attention_keys(fixture, merging):
    _, config, params, obs = fixture
    policy, v = pi05.Pi05(config), config.vision_size
    keys = policy.image_keys(params, obs)
    shape = (2, len(config.prefix_cameras), 256, v.num_heads, v.width // v.num_heads)
    assert len(keys) == v.depth and all(k.shape == shape for k in keys)
    # layer 0's by hand: its key projection of its first LayerNorm of the patches plus their position embedding
    checked = policy.check_observation(obs)
    views = jnp.stack([checked.images[k] for k in config.prefix_cameras], axis=1)
    img = params["PaliGemma"]["img"]
    _, out = policy.img.apply({"params": img}, views)
    block = jax.tree.map(lambda p: p[0], img["Transformer"]["encoderblock"])
    x = out["with_posemb"]
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    normed = (x - mean) / jnp.sqrt(var + 1e-6) * block["LayerNorm_0"]["scale"] + block["LayerNorm_0"]["bias"]
    key = block["MultiHeadDotProductAttention_0"]["key"]
    by_hand = jnp.einsum("bnd,dhk->bnhk", normed, key["kernel"]) + key["bias"]
    np.testing.assert_allclose(keys[0].reshape(by_hand.shape), by_hand, atol=1e-4)
    # merging in layers 0 and 1: each layer's keys are over the tokens it sees
    merged = merging.image_keys(params, obs)
    first = merging.config.schedule.steps[0]
    assert first.layer == 0 and [k.shape[2] for k in merged] == [256, 256 - first.r] + [
        merging.config.tokens_per_camera] * (v.depth - 2)
    np.testing.assert_allclose(merged[0], keys[0], atol=1e-6)


def test_loss_and_gradients_with_merging(fixture, merging):
    data, _, params, obs = fixture
    loss_fn = jax.jit(lambda p: merging.compute_loss(p, jax.random.key(1), obs, data["sample/actions"],
                                                     train=True).mean())
    loss, grads = jax.value_and_grad(loss_fn)(params)
    assert np.isfinite(loss)
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
    for path in [("PaliGemma", "img", "embedding", "kernel"), ("PaliGemma", "llm", "layers", "mlp", "linear"),
                 ("action_in_proj", "kernel"), ("time_mlp_in", "kernel")]:
        g = grads
        for key in path:
            g = g[key]
        assert np.abs(g).max() > 0, path


def test_orbax_round_trip_is_bit_identical(fixture, merging, tmp_path):
    data, _, params, obs = fixture
    path = checkpoints.save_params(tmp_path / "params", params)
    restored = checkpoints.restore_params(path)
    assert jax.tree.structure(restored) == jax.tree.structure(params)
    before = merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    after = merging.sample_actions(restored, jax.random.key(0), obs, noise=data["sample/noise"])
    np.testing.assert_array_equal(before, after)
    with pytest.raises(ValueError, match="never overwritten"):
        checkpoints.save_params(path, params)
    with pytest.raises(ValueError, match="no checkpoint directory"):
        checkpoints.restore_params(tmp_path / "missing")


def test_high_resolution_loads_224_weights(fixture):
    _, config, params, obs = fixture
    schedule = sm.keep_ratio_schedule((1, 36, 36), 0.1, sm.MergeConfig(sigma=2.0, window=2), [0, 1, 2])
    policy = pi05.Pi05(dataclasses.replace(config, resolution=(512, 512), schedule=schedule))
    images = {k: jnp.clip(jax.image.resize(v, (2, 512, 512, 3), "bilinear"), -1, 1) for k, v in obs.images.items()}
    tokens, _, _ = policy.embed_prefix(params, obs.replace(images=images))
    assert tokens.shape == (2, 3 * 130 + 16, 64)
    assert np.isfinite(policy.sample_actions(params, jax.random.key(0), obs.replace(images=images))).all()


def test_openpi_full_size_shapes():
    """pi0.5 as openpi ships it (So400m/14, gemma_2b, gemma_300m, bfloat16): tree and outputs, no allocation."""
    policy = pi05.Pi05(pi05.Pi05Config())
    params = jax.eval_shape(policy.init, jax.random.key(0))
    flat = {"/".join(k): v.shape for k, v in flax.traverse_util.flatten_dict(params).items()}
    expected = {  # openpi's shapes for these parameters
        "PaliGemma/llm/embedder/input_embedding": (257_152, 2048),
        "PaliGemma/llm/layers/attn/q_einsum/w": (18, 8, 2048, 256),
        "PaliGemma/llm/layers/attn/kv_einsum/w": (18, 2, 1, 2048, 256),
        "PaliGemma/llm/layers/attn/attn_vec_einsum_1/w": (18, 8, 256, 1024),
        "PaliGemma/llm/layers/mlp/gating_einsum": (18, 2, 2048, 16_384),
        "PaliGemma/llm/layers/mlp_1/linear": (18, 4096, 1024),
        "PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/kernel": (18, 1024, 3072),
        "PaliGemma/llm/final_norm_1/Dense_0/kernel": (1024, 3072),
        "PaliGemma/img/head/kernel": (1152, 2048),
        "PaliGemma/img/pos_embedding": (1, 256, 1152),
        "action_in_proj/kernel": (32, 1024),
        "time_mlp_out/kernel": (1024, 1024),
        "action_out_proj/kernel": (1024, 32),
    }
    assert {k: flat[k] for k in expected} == expected
    siglip_tree = json.loads((FIXTURES / "openpi_siglip_so400m_params.json").read_text())["params"]
    assert {k[len("PaliGemma/img/"):]: list(v) for k, v in flat.items() if k.startswith("PaliGemma/img/")} == {
        k: v["shape"] for k, v in siglip_tree.items()}
    assert sum(np.prod(s) for s in flat.values()) == pytest.approx(3.3e9, rel=0.05)  # pi0.5's ~3.3B parameters
    obs = _spec_observation(pi05.Pi05Config(), batch=1)
    actions = jax.eval_shape(lambda p, o: policy.sample_actions(p, jax.random.key(0), o), params, obs)
    assert actions.shape == (1, 50, 32)


def _spec_observation(config, batch):
    image = jax.ShapeDtypeStruct((batch, *config.resolution, 3), jnp.float32)
    return pi05.Observation(
        images=dict.fromkeys(config.cameras, image),
        image_masks=dict.fromkeys(config.cameras, jax.ShapeDtypeStruct((batch,), jnp.bool_)),
        state=jax.ShapeDtypeStruct((batch, config.action_dim), jnp.float32),
        tokenized_prompt=jax.ShapeDtypeStruct((batch, config.max_token_len), jnp.int32),
        tokenized_prompt_mask=jax.ShapeDtypeStruct((batch, config.max_token_len), jnp.bool_))


def test_uint8_dict_observations_as_openpi(fixture):
    data, config, params, obs = fixture
    images = {k: np.round((np.asarray(v) + 1) / 2 * 255).astype(np.uint8) for k, v in obs.images.items()}
    as_dict = {"image": images, "image_mask": obs.image_masks, "state": obs.state,
               "tokenized_prompt": obs.tokenized_prompt, "tokenized_prompt_mask": obs.tokenized_prompt_mask}
    policy = pi05.Pi05(config)
    tokens, _, _ = policy.embed_prefix(params, as_dict)
    np.testing.assert_allclose(tokens, data["prefix/tokens"], atol=0.5)  # 8-bit quantised images


def _rows(tokens, camera, n):
    """The distinct token vectors of one camera's block of the prefix, sorted (to compare as sets)."""
    block = np.round(np.asarray(tokens[0, camera * n:(camera + 1) * n]), 5)
    return np.unique(block, axis=0)


def test_diagnostic_prefixes_split_merging_into_the_encoders_and_the_lms_part(fixture, merging):
    """"unmerged" broadcasts the merged tokens onto the grid; "averaged" gives the clean encoder's tokens
    averaged over the same groups; "pooled" broadcasts those averages; without a schedule all are the model."""
    _, config, params, obs = fixture
    by_mode = {mode: pi05.Pi05(dataclasses.replace(merging.config, prefix=mode)) for mode in pi05.PREFIX_MODES}
    n, n0 = merging.config.tokens_per_camera, 256
    assert [p.config.tokens_per_camera for p in by_mode.values()] == [n, n0, n, n0]
    tokens = {mode: p.embed_prefix(params, obs)[0] for mode, p in by_mode.items()}
    assert [t.shape[1] for t in tokens.values()] == [3 * n + 16, 3 * n0 + 16, 3 * n + 16, 3 * n0 + 16]
    for camera in range(3):
        np.testing.assert_allclose(_rows(tokens["unmerged"], camera, n0), _rows(tokens["merged"], camera, n), atol=1e-4)
        np.testing.assert_allclose(_rows(tokens["pooled"], camera, n0), _rows(tokens["averaged"], camera, n), atol=1e-4)
    clean = pi05.Pi05(config).embed_prefix(params, obs)[0]
    assert not np.allclose(tokens["averaged"], tokens["merged"], atol=1e-3)  # clean features differ from merged ones
    # the averages of the clean tokens: their mean over a camera is the clean camera's mean (weights = group sizes)
    sizes = np.asarray([len(np.flatnonzero(np.all(np.isclose(tokens["pooled"][0, :n0], t, atol=1e-5), axis=1)))
                        for t in np.asarray(tokens["averaged"][0, :n])])
    np.testing.assert_allclose((sizes[:, None] * np.asarray(tokens["averaged"][0, :n])).sum(0) / n0,
                               np.asarray(clean[0, :n0]).mean(0), atol=1e-4)
    for mode in pi05.PREFIX_MODES:  # no schedule: every mode is the model
        plain = pi05.Pi05(dataclasses.replace(config, prefix=mode)).embed_prefix(params, obs)[0]
        np.testing.assert_allclose(plain, clean, atol=1e-6)
    flops = {mode: p.config.flops() for mode, p in by_mode.items()}
    base = config.flops()
    assert flops["unmerged"]["prefix"] == base["prefix"] and flops["unmerged"]["vision"] == flops["merged"]["vision"]
    assert flops["averaged"]["vision"] == pytest.approx(flops["merged"]["vision"] + base["vision"])
    assert flops["pooled"]["total"] == pytest.approx(base["total"] + flops["merged"]["vision"])
    restored = pi05.Pi05Config.from_dict(json.loads(json.dumps(by_mode["pooled"].config.to_dict())))
    assert restored.prefix == "pooled"
    assert pi05.Pi05Config.from_dict({k: v for k, v in config.to_dict().items() if k != "prefix"}).prefix == "merged"
    with pytest.raises(ValueError, match="prefix must be one of .*got 'tokens'"):
        dataclasses.replace(config, prefix="tokens")


def test_size_bias_is_proportional_attention_in_the_language_model(fixture, merging):
    """Without merging it changes nothing (log 1 = 0); with merging it weighs each image token by its patches,
    in the prefix pass and where the action expert reads the cached prefix, for sampling and the loss alike."""
    data, config, params, obs = fixture
    plain = pi05.Pi05(dataclasses.replace(config, size_bias=True))
    np.testing.assert_allclose(plain.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                               data["sample/actions"], atol=1e-4, rtol=0)
    biased = pi05.Pi05(dataclasses.replace(merging.config, size_bias=True))
    kv, mask, bias, _ = biased.prefill(params, obs)
    n = merging.config.tokens_per_camera
    assert bias.shape == mask.shape == (2, 3 * n + 16) and np.all(np.asarray(bias)[:, 3 * n:] == 0)
    assert np.exp(np.asarray(bias)[:, :n]).sum(axis=1) == pytest.approx([256, 256])  # a camera's patches
    assert merging.prefill(params, obs)[2] is None
    a = merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    b = biased.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"])
    assert np.isfinite(b).all() and not np.allclose(a, b, atol=1e-4)
    actions = jnp.asarray(data["sample/actions"])
    loss = biased.compute_loss(params, jax.random.key(2), obs, actions, noise_samples=2)
    assert loss.shape == (2, 10) and np.isfinite(loss).all()
    assert not np.allclose(loss, merging.compute_loss(params, jax.random.key(2), obs, actions, noise_samples=2))
    assert pi05.Pi05Config.from_dict(json.loads(json.dumps(biased.config.to_dict()))).size_bias is True
    with pytest.raises(ValueError, match="size_bias must be a bool, got 1"):
        dataclasses.replace(config, size_bias=1)


def test_lm_positions_keep_the_unmerged_places(fixture, merging):
    """Without merging every mode is openpi's model; under merging "anchor" and "centroid" give the prompt and the
    actions the positions they have unmerged (a masked camera takes none), "sequential" moves them up."""
    data, config, params, obs = fixture
    for mode in ("anchor", "centroid", "sorted"):
        plain = pi05.Pi05(dataclasses.replace(config, lm_positions=mode))
        np.testing.assert_allclose(plain.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                                   data["sample/actions"], atol=1e-4, rtol=0)
    prompt = np.asarray(obs.tokenized_prompt_mask).sum(axis=1)
    n = merging.config.tokens_per_camera
    masked = obs.replace(image_masks={**obs.image_masks, WRIST: jnp.array([True, False])})
    np.testing.assert_array_equal(merging.prefill(params, masked)[3], [3 * n + prompt[0], 2 * n + prompt[1]])
    actions = {}
    for mode in ("anchor", "centroid", "sorted"):
        placed = pi05.Pi05(dataclasses.replace(merging.config, lm_positions=mode))
        width = 256 if mode != "sorted" else n
        np.testing.assert_array_equal(placed.prefill(params, masked)[3],
                                      [3 * width + prompt[0], 2 * width + prompt[1]])
        actions[mode] = np.asarray(placed.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]))
        assert np.isfinite(actions[mode]).all()
        loss = placed.compute_loss(params, jax.random.key(2), obs, jnp.asarray(data["sample/actions"]), noise_samples=2)
        assert loss.shape == (2, 10) and np.isfinite(loss).all()
    sequential = np.asarray(merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]))
    for mode, a in actions.items():
        assert not np.allclose(a, sequential, atol=1e-4), mode
    assert pi05.Pi05Config.from_dict(json.loads(json.dumps(
        dataclasses.replace(merging.config, lm_positions="anchor").to_dict()))).lm_positions == "anchor"
    # The tokens leaving SigLIP in raster order read as the same tokens numbered in raster order: one prefix.
    ordered = pi05.Pi05(dataclasses.replace(
        merging.config, schedule=dataclasses.replace(merging.config.schedule, raster_output=True)))
    np.testing.assert_allclose(ordered.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]),
                               actions["sorted"], atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="lm_positions must be one of"):
        dataclasses.replace(config, lm_positions="grid")
    with pytest.raises(ValueError, match="the 'unmerged' prefix has every patch's token"):
        dataclasses.replace(merging.config, prefix="unmerged", lm_positions="anchor")


def test_policy_flops_add_up(fixture, merging):
    _, config, _, _ = fixture
    base, merged = config.flops(num_steps=10), merging.config.flops(num_steps=10)
    size = config.vision_size
    assert base["vision"] == pytest.approx(3 * vit_flops(size, config.grid)["total"])
    assert merged["vision"] == pytest.approx(3 * vit_flops(size, config.grid, merging.config.schedule)["total"])
    assert base["prefix_tokens"] == 3 * 256 + 16 and merged["prefix_tokens"] == 3 * 77 + 16
    assert merged["prefix"] < base["prefix"] / 2.5 and merged["action_expert"] < base["action_expert"]
    assert base["total"] == pytest.approx(base["vision"] + base["prefix"] + base["action_expert"])
    full = pi05.Pi05Config().flops()
    assert 0.7 < full["prefix"] / full["total"] < 0.9  # at 224 px the LM's prefix is most of pi0.5's compute


def _bad_inputs(data, obs):
    images = obs.images
    return [
        (dict(obs=obs.replace(images={k: v for k, v in images.items() if k != "base_0_rgb"})), "missing \\['base_0_rgb'\\]"),
        (dict(obs=obs.replace(images={**images, "top_rgb": images["base_0_rgb"]})), "unknown \\['top_rgb'\\]"),
        (dict(obs=obs.replace(images={**images, "base_0_rgb": images["base_0_rgb"][0]})), "must be \\(2, 224, 224, 3\\)"),
        (dict(obs=obs.replace(images={**images, "base_0_rgb": images["base_0_rgb"][:, :112]})), "configured resolution"),
        (dict(obs=obs.replace(images={**images, "base_0_rgb": images["base_0_rgb"] * 255})), "must be in \\[-1, 1\\]"),
        (dict(obs=obs.replace(images={**images, "base_0_rgb": images["base_0_rgb"].astype(np.int32)})), "float in"),
        (dict(obs=obs.replace(image_masks={**obs.image_masks, "base_0_rgb": np.ones(2, np.int32)})), "must be bool"),
        (dict(obs=obs.replace(state=obs.state[:, :8])), "state must be \\(B, 32\\)"),
        (dict(obs=obs.replace(tokenized_prompt=np.zeros((2, 20), np.int32),
                              tokenized_prompt_mask=np.ones((2, 20), bool))), "more than max_token_len=16"),
        (dict(obs=obs.replace(tokenized_prompt=obs.tokenized_prompt + 2000)), "token ids must be in \\[0, 1024\\)"),
        (dict(obs=obs.replace(tokenized_prompt_mask=None)), "must be given together"),
        (dict(noise=data["sample/noise"][:, :, :8]), "noise must be float \\(2, 10, 32\\)"),
        (dict(num_steps=0), "num_steps must be an int >= 1"),
    ]


def test_bad_inputs_raise_before_compute(fixture):
    data, config, params, obs = fixture
    policy = pi05.Pi05(config)
    for kwargs, message in _bad_inputs(data, obs):
        kwargs = {"obs": obs, **kwargs}
        with pytest.raises(ValueError, match=message):
            policy.sample_actions(params, jax.random.key(0), kwargs.pop("obs"), **kwargs)
    with pytest.raises(ValueError, match="actions must be float \\(2, 10, 32\\)"):
        policy.compute_loss(params, jax.random.key(0), obs, data["sample/actions"][:, :5])
    cache = policy.prefill(params, obs)
    with pytest.raises(ValueError, match="x_t must be float \\(2, 10, 32\\)"):
        policy.velocity(params, cache, data["velocity/x_t"][:, :5], data["velocity/t"])
    with pytest.raises(ValueError, match="time must be \\(2,\\)"):
        policy.velocity(params, cache, data["velocity/x_t"], data["velocity/t"][:1])


def test_bad_configs():
    with pytest.raises(ValueError, match="does not fit \\(224, 224\\) px"):
        pi05.Pi05Config(schedule=sm.MergeSchedule.uniform(sm.MergeConfig(), [0], [250]))
    with pytest.raises(ValueError, match="not among cameras"):
        pi05.Pi05Config(masked_cameras=("top",))
    with pytest.raises(ValueError, match="must share depth"):
        pi05.Pi05Config(action_expert_variant="dummy")
    with pytest.raises(ValueError, match="action expert's width must be even"):
        pi05.Pi05Config(paligemma_variant=gemma.GemmaConfig(64, 2, 128, 4, 1, 16),
                        action_expert_variant=gemma.GemmaConfig(33, 2, 128, 4, 1, 16))
    with pytest.raises(ValueError, match="dtype must be"):
        pi05.Pi05Config(dtype="float16")
    with pytest.raises(ValueError, match="layout must be one of"):
        pi05.Pi05Config(layout="scan")
    with pytest.raises(ValueError, match="needs a patch size"):
        pi05.Pi05Config(vision="So400m")


def test_policy_checkpoint_round_trip(fixture, merging, tmp_path):
    data, _, params, obs = fixture
    path = checkpoints.save_policy(tmp_path / "policy", merging.config, params)
    policy, restored = checkpoints.load_policy(path)
    assert policy == merging
    np.testing.assert_array_equal(policy.sample_actions(restored, jax.random.key(0), obs, noise=data["sample/noise"]),
                                  merging.sample_actions(params, jax.random.key(0), obs, noise=data["sample/noise"]))
    unmerged, _ = checkpoints.load_policy(path, schedule=sm.MergeSchedule())
    assert unmerged.config.tokens_per_camera == 256
    with pytest.raises(ValueError, match="not a policy checkpoint"):
        checkpoints.load_policy(tmp_path)
    with pytest.raises(ValueError, match="unknown Pi05Config fields \\['colour'\\]"):
        pi05.Pi05Config.from_dict({"colour": 1})
