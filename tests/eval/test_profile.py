"""XLA's per-op times by category: the compiled module's instructions read right, a traced call's time put in them."""

import jax
import jax.numpy as jnp
import pytest

from stmerge_eval.report.profile import CATEGORIES, category, hlo_opcodes, op_profile

HLO = """HloModule jit_f, entry_computation_layout={(f32[4,8,8]{2,1,0})->(f32[2,8]{1,0}, f32[8,8]{1,0})}

%fused_slice (param_0: f32[4,8,8]) -> f32[8,8] {
  %param_0 = f32[4,8,8]{2,1,0} parameter(0)
  %slice.1 = f32[1,8,8]{2,1,0} slice(%param_0), slice={[1:2], [0:8], [0:8]}
  ROOT %bitcast.2 = f32[8,8]{1,0} bitcast(%slice.1)
}

%fused_softmax (param_0.1: f32[2,8]) -> f32[2,8] {
  %param_0.1 = f32[2,8]{1,0} parameter(0)
  ROOT %exponential.3 = f32[2,8]{1,0} exponential(%param_0.1)
}

ENTRY %main.9 (w.1: f32[4,8,8]) -> (f32[2,8], f32[8,8]) {
  %w.1 = f32[4,8,8]{2,1,0} parameter(0)
  %slice_bitcast_fusion = f32[8,8]{1,0} fusion(%w.1), kind=kLoop, calls=%fused_slice
  %constant.4 = f32[2,8]{1,0} constant({...})
  %dot.5 = f32[2,8]{1,0} dot(%constant.4, %slice_bitcast_fusion), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %exponential_fusion = f32[2,8]{1,0} fusion(%dot.5), kind=kLoop, calls=%fused_softmax
  %sort.6 = (f32[2,8]{1,0}, s32[2,8]{1,0}) sort(%exponential_fusion, %iota.7), dimensions={1}, to_apply=%compare
  %custom-call.7 = (f32[2,4]{1,0}, s32[2,4]{1,0}) custom-call(%exponential_fusion), custom_call_target="TopK"
  ROOT %tuple.8 = (f32[2,8]{1,0}, f32[8,8]{1,0}) tuple(%exponential_fusion, %slice_bitcast_fusion)
}
"""


def test_instructions_and_fusions_are_read_from_the_module_text():
    kinds = hlo_opcodes(HLO)
    assert kinds["slice_bitcast_fusion"] == {"parameter", "slice", "bitcast"}
    assert kinds["exponential_fusion"] == {"parameter", "exponential"}
    assert kinds["dot.5"] == {"dot"} and kinds["sort.6"] == {"sort"}  # a tuple-typed instruction's opcode too
    assert kinds["custom-call.7"] == {"custom-call:TopK"}
    assert [category(kinds[n]) for n in ("slice_bitcast_fusion", "dot.5", "exponential_fusion", "sort.6")] == [
        "data movement", "matmul", "other", "merge bookkeeping"]


@pytest.mark.parametrize("opcodes, expected", [
    ({"while"}, None), ({"dot", "add"}, "matmul"), ({"convolution"}, "matmul"), ({"gather", "add"}, "merge bookkeeping"),
    ({"custom-call:TopK"}, "merge bookkeeping"), ({"custom-call:__onednn$matmul"}, "matmul"),
    ({"custom-call"}, "merge bookkeeping"),
    ({"parameter", "dynamic-slice", "bitcast"}, "data movement"), ({"add", "slice"}, "other")])
def test_categories(opcodes, expected):
    assert category(opcodes) == expected


def test_a_traced_call_puts_its_time_in_the_categories():
    def f(w, x):  # a layer's weights cut out of a stack, a product, a softmax and a top-k
        y = jax.nn.softmax(x @ w[1])
        return jax.lax.top_k(y, 4)[0].sum() + y.sum()

    w, x = jnp.ones((3, 256, 256)), jnp.ones((64, 256))
    result = op_profile(jax.jit(f).lower(w, x).compile(), w, x, calls=2, top=20)
    categories = result["categories"]
    assert set(categories) == set(CATEGORIES) and all(c["ms"] > 0 for c in categories.values())
    assert {t["op"].split(".")[0]: t["category"] for t in result["top"]}["slice_bitcast_fusion"] == (
        "data movement")  # the weights cut out of the stack
    assert sum(c["ms"] for c in categories.values()) == pytest.approx(result["op_ms"])
    assert sum(c["share"] for c in categories.values()) == pytest.approx(1.0)
    assert len(result["top"]) <= 20 and result["top"][0]["ms"] >= result["top"][-1]["ms"]
    assert len(op_profile(jax.jit(f).lower(w, x).compile(), w, x, calls=1, top=3)["top"]) == 3
    assert result["traced_wall_ms"] > 0


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="calls must be >= 1"):
        op_profile(jax.jit(lambda x: x).lower(jnp.ones(2)).compile(), jnp.ones(2), calls=0)
    with pytest.raises(TypeError, match="compiled must be"):
        op_profile(lambda x: x, jnp.ones(2))
