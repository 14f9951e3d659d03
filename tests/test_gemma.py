"""stmerge_jax.models.gemma: openpi's named shapes, RoPE, the KV cache, the FLOPs model, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmerge_jax.flops import decoder_layer_flops
from stmerge_jax.models import gemma

LM = gemma.GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16)
EXPERT = gemma.GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16)


def test_named_shapes_are_openpis():
    # openpi.models.gemma.get_config
    assert gemma.get_config("gemma_2b") == gemma.GemmaConfig(2048, 18, 16_384, 8, 1, 256)
    assert gemma.get_config("gemma_300m") == gemma.GemmaConfig(1024, 18, 4096, 8, 1, 256)
    assert gemma.get_config("dummy") == gemma.GemmaConfig(64, 4, 128, 8, 1, 16)


def test_bad_configs():
    with pytest.raises(ValueError, match="unknown Gemma variant"):
        gemma.get_config("gemma_7b")
    with pytest.raises(ValueError, match="multiple of num_kv_heads"):
        gemma.GemmaConfig(64, 2, 128, 6, 4, 16)
    with pytest.raises(ValueError, match="width must be an int"):
        gemma.GemmaConfig(0, 2, 128, 4, 1, 16)
    module = gemma.Module((LM, gemma.GemmaConfig(32, 3, 64, 4, 1, 16)), adarms=(False, True))
    with pytest.raises(ValueError, match="must share depth"):
        module.init(jax.random.key(0), method="init_all")


def test_rope_scores_depend_on_relative_position_only():
    q, k = jax.random.normal(jax.random.key(0), (2, 1, 1, 1, 16))

    def score(i, j):
        return jnp.sum(gemma.apply_rope(q, jnp.array([[i]])) * gemma.apply_rope(k, jnp.array([[j]])))

    np.testing.assert_allclose(score(3, 1), score(12, 10), rtol=1e-5)
    np.testing.assert_allclose(gemma.apply_rope(q, jnp.zeros((1, 1), jnp.int32)), q)
    assert not np.allclose(score(3, 1), score(1, 3))


def _run(module, params, *args, **kw):
    return module.apply({"params": params}, *args, **kw)


def test_kv_cache_equals_one_joint_pass():
    """Prefix, then suffix against the prefix's cache == prefix and suffix in one pass (pi0's two call patterns)."""
    module = gemma.Module((LM, EXPERT), adarms=(False, True), vocab_size=100)
    params = module.init(jax.random.key(0), method="init_all")["params"]
    params = jax.tree.map(lambda p: p + 0.02 * jax.random.normal(jax.random.key(1), p.shape), params)  # adaRMS on
    keys = jax.random.split(jax.random.key(2), 3)
    prefix = jax.random.normal(keys[0], (2, 7, 64))
    suffix = jax.random.normal(keys[1], (2, 3, 32))
    cond = jax.random.normal(keys[2], (2, 32))
    prefix_mask = jnp.array([[1, 1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1, 1]], bool)
    n = 10
    visible = np.zeros((2, n, n), bool)
    visible[:, :7, :7] = prefix_mask[:, None, :] & prefix_mask[:, :, None]
    visible[:, 7:, :7] = prefix_mask[:, None, :]
    visible[:, 7:, 7:] = True
    mask = jnp.concatenate([prefix_mask, jnp.ones((2, 3), bool)], axis=1)
    positions = jnp.cumsum(mask, axis=1) - 1
    (_, joint), _ = _run(module, params, [prefix, suffix], positions, visible, [None, cond])
    _, cache = _run(module, params, [prefix, None], positions[:, :7], visible[:, :7, :7])
    assert cache[0].shape == (2, 2, 7, 1, 16)
    (none, cached), _ = _run(module, params, [None, suffix], positions[:, 7:], visible[:, 7:], [None, cond],
                             kv_cache=cache)
    assert none is None
    np.testing.assert_allclose(cached, joint, rtol=1e-5, atol=1e-5)


def test_per_layer_parameters_compute_what_the_stack_computes():
    """`scan=False` with the stacked tree converted to `layers_<i>`: the same outputs and KV cache, both call
    patterns, also from the action expert's entries alone; the conversion round-trips and a tree of neither
    layout is refused."""
    stacked = gemma.Module((LM, EXPERT), adarms=(False, True), vocab_size=100)
    unrolled = stacked.clone(scan=False)
    params = stacked.init(jax.random.key(0), method="init_all")["params"]
    params = jax.tree.map(lambda p: p + 0.02 * jax.random.normal(jax.random.key(1), p.shape), params)
    per_layer = gemma.convert_layout(params, scan=False)
    assert "layers" not in per_layer and {"layers_0", "layers_1"} <= set(per_layer)
    assert jax.tree.structure(per_layer) == jax.tree.structure(unrolled.init(jax.random.key(0), method="init_all")[
        "params"])
    again = gemma.convert_layout(per_layer, scan=True)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), again, params))
    keys = jax.random.split(jax.random.key(2), 3)
    prefix, suffix = jax.random.normal(keys[0], (2, 5, 64)), jax.random.normal(keys[1], (2, 3, 32))
    cond = jax.random.normal(keys[2], (2, 32))
    positions = jnp.broadcast_to(jnp.arange(8), (2, 8))
    causal = jnp.broadcast_to(jnp.tril(jnp.ones((8, 8), bool)), (2, 8, 8))
    _, cache = _run(stacked, params, [prefix, None], positions[:, :5], causal[:, :5, :5])
    _, cache_unrolled = _run(unrolled, per_layer, [prefix, None], positions[:, :5], causal[:, :5, :5])
    for a, b in zip(cache, cache_unrolled):
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
    (_, out), _ = _run(stacked, params, [None, suffix], positions[:, 5:], causal[:, 5:], [None, cond], kv_cache=cache)
    (_, out_unrolled), _ = _run(unrolled, per_layer, [None, suffix], positions[:, 5:], causal[:, 5:], [None, cond],
                                kv_cache=cache_unrolled)
    np.testing.assert_allclose(out_unrolled, out, rtol=1e-6, atol=1e-6)
    expert = gemma.expert_params(per_layer, 1)  # what the flow steps read: the action expert's entries alone
    assert "embedder" not in expert and "final_norm" not in expert and "final_norm_1" in expert
    assert set(expert["layers_0"]) == {"attn", "pre_attention_norm_1", "mlp_1", "pre_ffw_norm_1"}
    assert set(expert["layers_0"]["attn"]) == {"q_einsum_1", "kv_einsum_1", "attn_vec_einsum_1"}
    (_, out_expert), _ = _run(unrolled, expert, [None, suffix], positions[:, 5:], causal[:, 5:], [None, cond],
                              kv_cache=cache_unrolled)
    np.testing.assert_array_equal(out_expert, out_unrolled)
    assert set(gemma.expert_params(per_layer, 0)["layers_1"]["attn"]) == {"q_einsum", "kv_einsum", "attn_vec_einsum"}
    assert jax.tree.structure(gemma.convert_layout(gemma.expert_params(params, 1), scan=False)) == \
        jax.tree.structure(expert)  # cut from the stack first: the same entries
    with pytest.raises(ValueError, match="'layers' or 'layers_<i>'"):
        gemma.expert_params({"embedder": {}}, 1)
    with pytest.raises(ValueError, match="expert must be an int >= 0"):
        gemma.expert_params(per_layer, -1)
    with pytest.raises(ValueError, match="'layers' or 'layers_<i>'"):
        gemma.convert_layout({"embedder": {}}, scan=False)


@pytest.mark.parametrize("kv_heads", [1, 4])  # MQA (q_einsum + kv_einsum) and MHA (qkv_einsum)
def test_projections_batched_over_heads_compute_what_the_direct_ones_do(kv_heads, monkeypatch):
    """The flow step's form (few tokens: products batched over heads) is the prefix's, up to float rounding."""
    configs = tuple(gemma.GemmaConfig(c.width, 1, c.mlp_dim, c.num_heads, kv_heads, c.head_dim) for c in (LM, EXPERT))
    module = gemma.Module(configs, adarms=(False, False), vocab_size=100)
    params = module.init(jax.random.key(0), method="init_all")["params"]
    xs = [jax.random.normal(jax.random.key(1), (2, 5, 64)), jax.random.normal(jax.random.key(2), (2, 3, 32))]
    positions = jnp.broadcast_to(jnp.arange(8), (2, 8))
    visible = jnp.ones((2, 8, 8), bool)
    rule = gemma._batched
    assert rule(jnp.zeros((1, 10, 8)), 256) and not rule(jnp.zeros((1, 968, 8)), 256)  # flow step vs prefix
    outputs = {}
    for batched in (False, True):
        monkeypatch.setattr(gemma, "_batched", lambda x, head_dim, batched=batched: batched)
        outputs[batched] = _run(module, params, xs, positions, visible)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5), outputs[True], outputs[False])


@pytest.mark.parametrize("chunk", [1, 3, 4, 10])
def test_query_chunks_give_the_same_attention(chunk):
    keys = jax.random.split(jax.random.key(0), 3)
    q = jax.random.normal(keys[0], (2, 10, 1, 4, 16))
    k, v = jax.random.normal(keys[1], (2, 2, 12, 1, 16))
    mask = jax.random.bernoulli(keys[2], 0.7, (2, 10, 12)).at[:, :, 0].set(True)
    np.testing.assert_allclose(gemma.attend(q, k, v, mask, chunk), gemma.attend(q, k, v, mask), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("chunk", [None, 3])
def test_a_key_biased_by_log_k_attends_as_k_copies_of_it(chunk):
    """Proportional attention: one key with bias log(k) gives the softmax of k equal copies of that key."""
    keys = jax.random.split(jax.random.key(1), 3)
    q = jax.random.normal(keys[0], (2, 5, 1, 2, 8))
    k, v = jax.random.normal(keys[1], (2, 2, 6, 1, 8))
    copies = np.array([1, 3, 1, 2, 1, 4])  # key j stands for copies[j] equal ones
    expanded = [np.repeat(np.asarray(a), copies, axis=1) for a in (k, v)]
    mask = jnp.ones((2, 5, 6), bool)
    bias = jnp.broadcast_to(jnp.log(jnp.asarray(copies, jnp.float32)), (2, 6))
    np.testing.assert_allclose(gemma.attend(q, k, v, mask, chunk, key_bias=bias),
                               gemma.attend(q, *expanded, jnp.ones((2, 5, int(copies.sum())), bool), chunk),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gemma.attend(q, k, v, mask, chunk, key_bias=jnp.zeros((2, 6))),
                               gemma.attend(q, k, v, mask, chunk), rtol=0, atol=0)


def test_adarms_condition_is_required_where_configured():
    module = gemma.Module((LM, EXPERT), adarms=(False, True), vocab_size=100)
    params = module.init(jax.random.key(0), method="init_all")["params"]
    assert params["layers"]["pre_attention_norm_1"]["Dense_0"]["kernel"].shape == (2, 32, 96)
    assert params["layers"]["pre_attention_norm"]["scale"].shape == (2, 64)
    with pytest.raises(ValueError, match="expert 1 needs adarms_cond"):
        _run(module, params, [None, jnp.zeros((1, 3, 32))], jnp.zeros((1, 3), jnp.int32), jnp.ones((1, 3, 3), bool))


@pytest.mark.parametrize("prefix,suffix,cached", [(300, 0, 0), (0, 10, 300), (200, 10, 0)])
def test_layer_flops_match_xla(prefix, suffix, cached):
    block = gemma.Block((LM, EXPERT))
    xs = [jnp.zeros((1, prefix, 64)) if prefix else None, jnp.zeros((1, suffix, 32)) if suffix else None]
    cond = [None, jnp.zeros((1, 32)) if suffix else None]
    kv = (jnp.zeros((1, cached, 1, 16)),) * 2 if cached else None
    n = prefix + suffix
    args = (xs, kv, jnp.zeros((1, n), jnp.int32), jnp.ones((1, 1, n, n + cached), bool), cond)
    params = block.init(jax.random.key(0), *args)
    cost = jax.jit(lambda p: block.apply(p, *args)).lower(params).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    model = decoder_layer_flops([(c, t) for c, t in ((LM, prefix), (EXPERT, suffix)) if t], n + cached)
    assert cost["flops"] == pytest.approx(model, rel=0.05)
