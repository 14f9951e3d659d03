"""Video QA at the paper's scale, by the FLOPs model: Qwen2.5-VL-7B's vision tower and language model on a video.

The paper reports Qwen2.5-VL-7B at 55.07 TFLOPs unmerged and 28.11 with ST-Merge (0.51 of them) without naming
the input's frames and size here; the table therefore spans standard inputs, and for each gives what ST-Merge's
merge (in the first full-attention layer, as this project's video rows) costs at several keeps, and the keep at
which the model meets the paper's ratio.
"""

from __future__ import annotations

from stmerge_jax.flops import QWEN25_7B_LLM, vlm_prefill_flops
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import ablation_configs, keep_ratio_schedule

PAPER_TFLOPS = {"baseline": 55.07, "st-merge": 28.11}  # Qwen2.5-VL-7B, the paper's video table
ST_MERGE = ablation_configs(stride=(2, 2, 2))["+poscorr"]  # the video table's ST-Merge (its sigma leaves FLOPs alone)
INPUTS = ((16, 448), (32, 336), (32, 448), (64, 224), (64, 336))  # (frames, side in px)


def _ratio_keep(encoder, grid, layer, text_tokens, target: float) -> float:
    """The keep whose merged/unmerged FLOPs ratio is closest to `target` (bisection; the ratio grows with keep)."""
    base = vlm_prefill_flops(encoder, QWEN25_7B_LLM, grid, 4, text_tokens)["total"]
    lo, hi = 0.01, 1.0
    for _ in range(30):
        mid = (lo + hi) / 2
        schedule = keep_ratio_schedule(grid, mid, ST_MERGE, [layer])
        if vlm_prefill_flops(encoder, QWEN25_7B_LLM, grid, 4, text_tokens, schedule)["total"] / base < target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def table(keeps=(0.5, 0.3), text_tokens: int = 64, inputs=INPUTS) -> dict:
    """Rows per input: baseline and ST-Merge at each keep (whole 2 x 2 groups, merged in layer 7, the first
    full-attention layer; and single-token units, unmerged before the merger), TFLOPs of the encoder and the
    language model; and the keep that gives the paper's ratio."""
    encoder = qwen_vit.VARIANTS["7B"]
    layer = encoder.full_attention[0]
    target = PAPER_TFLOPS["st-merge"] / PAPER_TFLOPS["baseline"]
    rows = []
    for frames, side in inputs:
        shape = (1, frames, side, side, 3)
        groups, _ = qwen_vit.unit_grid(encoder, shape, "group")
        tokens, _ = qwen_vit.unit_grid(encoder, shape, "token")
        base = vlm_prefill_flops(encoder, QWEN25_7B_LLM, groups, 4, text_tokens)
        variants = [("baseline", groups, 4, None)]
        for keep in keeps:
            variants.append((f"st-merge {keep:.0%}", groups, 4,
                             keep_ratio_schedule(groups, keep, ST_MERGE, [layer])))
            variants.append((f"st-merge {keep:.0%}, single-token units", tokens, 1,
                             keep_ratio_schedule(tokens, keep, ST_MERGE, [layer])))
        for name, grid, per_unit, schedule in variants:
            f = vlm_prefill_flops(encoder, QWEN25_7B_LLM, grid, per_unit, text_tokens, schedule)
            rows.append({"frames": frames, "side": side, "method": name, "visual_tokens": f["visual_tokens"],
                         "encoder_tflops": f["encoder"] / 1e12, "llm_tflops": f["llm"] / 1e12,
                         "tflops": f["total"] / 1e12, "ratio": f["total"] / base["total"]})
        rows.append({"frames": frames, "side": side, "method": "keep at the paper's ratio",
                     "keep": _ratio_keep(encoder, groups, layer, text_tokens, target), "ratio": target})
    return {"paper_tflops": PAPER_TFLOPS, "paper_ratio": target, "layer": layer, "text_tokens": text_tokens,
            "encoder": "qwen_vit.VARIANTS['7B']", "llm": "Qwen2.5-7B (width 3584, 28 layers, 28 heads, 4 KV heads, "
            "MLP 18944)", "rows": rows}


def markdown(result: dict) -> str:
    lines = ["| frames x px | method | visual tokens | encoder TFLOPs | LLM TFLOPs | total TFLOPs | of the baseline |",
             "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        where = f"{r['frames']} x {r['side']}"
        if "keep" in r:
            lines.append(f"| {where} | ST-Merge keep that gives the paper's {r['ratio']:.2f} | {r['keep']:.0%} kept | "
                         "| | | |")
            continue
        lines.append(f"| {where} | {r['method']} | {r['visual_tokens']} | {r['encoder_tflops']:.2f} | "
                     f"{r['llm_tflops']:.2f} | {r['tflops']:.2f} | {r['ratio']:.2f} |")
    p = result["paper_tflops"]
    lines += ["", f"FLOPs model (`stmerge_jax.flops.vlm_prefill_flops`), not measured: {result['encoder']} and "
              f"{result['llm']}, one video and {result['text_tokens']} text tokens up to the first answer token; "
              f"ST-Merge merges in encoder layer {result['layer']} (the first full-attention layer), anchors on a "
              "(2, 2, 2) lattice of merge units. The paper: Qwen2.5-VL-7B "
              f"{p['baseline']} TFLOPs unmerged, {p['st-merge']} with ST-Merge ({result['paper_ratio']:.2f})."]
    return "\n".join(lines) + "\n"
