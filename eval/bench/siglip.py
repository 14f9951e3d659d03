"""Benchmark: SigLIP encoder latency and fidelity with ToMe and ST-Merge, 224 to 1024 px.

In one process and one run, per resolution: the encoder on a batch of three camera
views (as pi0.5 feeds it) without merging, and with ToMe and ST-Merge schedules that
keep 50%, 30% and 10% of the tokens (removed in the first layers, as the paper merges
in shallow layers), every row compiled first and then timed in rounds that call each in turn
(a drifting load falls on all alike). For each: latency per batch, speed-up over the baseline, the
speed-up the FLOPs model predicts, and measured / predicted. Fidelity is measured
apart, with a trained encoder: the SigLIP of the shipped 128-px agent (`agents/ft128`,
8-px patches, its position embedding resampled) on structured tabletop images drawn at
the same patch grid as the benchmark's resolution (the same schedules): the mean cosine
similarity between the merged encoder's tokens, unmerged to the patch grid, and the
baseline's tokens. The timed encoder has random weights: latency does not depend on them.

  stmerge-bench-siglip                          # B/14 at 224, 512, 1024 px (~10 min)
  stmerge-bench-siglip --variant So400m/14 --resolutions 224 512
  stmerge-bench-siglip --smoke                  # tiny, for CI
  stmerge-bench-siglip --readme docs/models.md   # refresh the docs table
  stmerge-bench-siglip --variant So400m/14 --resolutions 224 512 --readme docs/models.md --block bench_siglip_so400m
  stmerge-bench-siglip --variant So400m/14 --layouts stacked per-layer   # openpi's scans against per-layer weights
  stmerge-bench-siglip --variant So400m/14 --resolutions 224 --profile   # plus XLA's per-op times of every row
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import functools
import math
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import positive_int
from stmerge_eval.bench.options import check_schedule_arguments, schedule_parser
from stmerge_eval.data.tabletop import tabletop
from stmerge_eval.policy.agent import load_agent
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.profile import CATEGORIES, op_profile
from stmerge_eval.report.stats import median_interval
from stmerge_eval.report.timing import describe_machine, machine_info, time_rounds
from stmerge_jax.flops import ViTSize, constant_r_schedule, vit_flops
from stmerge_jax.models import pi05, siglip
from stmerge_jax.schedule import METHODS, MergeSchedule, method_schedule, tome_config
from stmerge_jax.tuner import fidelity as fidelity_score

ROOT = pathlib.Path(__file__).resolve().parents[2]  # the repository (an editable install)
FIDELITY_AGENT = ROOT / "agents" / "ft128"


def methods(size: ViTSize, grid, keeps, layers, cost=None, own_schedule: bool = True) -> dict[str, MergeSchedule]:
    """name -> schedule: the baseline, then at each keep ratio ToMe and ST-Merge keeping it after `layers` (ToMe,
    which removes at most half a layer, in the layers after them as it needs), and, unless `own_schedule` is False,
    ToMe with its own schedule (r in every layer, ToMe's `model.r`, cut to half a layer's tokens as ToMe cuts it) at
    the FLOPs of the ST-Merge row: the encoder's, or those of `cost(schedule)` (e.g. the whole policy's)."""
    out = {"baseline": MergeSchedule()}
    cost = cost or (lambda schedule: vit_flops(size, grid, schedule)["total"])
    for keep in keeps:
        for method in METHODS:
            out[f"{method} {keep:.0%}"] = method_schedule(method, grid, keep, layers, depth=size.depth)
        if own_schedule:
            r, own = constant_r_schedule(grid, range(size.depth), cost(out[f"st-merge {keep:.0%}"]), tome_config(), cost)
            out[f"tome, own schedule r={r} (FLOPs of st-merge {keep:.0%})"] = own
    return out


def views(resolution: int, count: int) -> np.ndarray:
    """(1, count, res, res, 3) structured images in [-1, 1]: tabletops seen from different seeds."""
    return np.stack([tabletop(resolution, seed=v) * 2 - 1 for v in range(count)])[None].astype(np.float32)


_BLOCK_BYTES = 1 << 28  # a large leaf is drawn in blocks of rows of at most this size, into its own buffer


def random_tree(shapes, seed: int = 0, dtype=None):
    """Random values (normal, scale 0.02) for a tree of shapes (`jax.eval_shape` of an `init`: nothing computed),
    in `dtype`, else each leaf's own. Drawn a leaf at a time, each large one in blocks of rows written into its
    buffer in place, so that memory peaks at the tree and one block: drawn whole and all at once (dispatch does not
    wait), the full-size stacked tree's 4.8 GB leaves took the process past 23 GB. A timed model needs no trained or
    properly initialised weights: latency does not depend on their values."""
    leaves, treedef = jax.tree.flatten(shapes)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return treedef.unflatten([_random_leaf(k, leaf.shape, jnp.dtype(dtype or leaf.dtype))
                              for k, leaf in zip(keys, leaves)])


@functools.partial(jax.jit, static_argnums=(1, 2))
def _normal(key, shape, dtype):
    return 0.02 * jax.random.normal(key, shape, dtype)


@functools.partial(jax.jit, donate_argnums=0)
def _put_rows(buffer, rows, start):
    return jax.lax.dynamic_update_slice_in_dim(buffer, rows, start, 0)


def _random_leaf(key, shape: tuple[int, ...], dtype) -> jax.Array:
    row_bytes = math.prod(shape[1:]) * dtype.itemsize
    if not shape or shape[0] * row_bytes <= _BLOCK_BYTES:
        return jax.block_until_ready(_normal(key, shape, dtype))
    per = max(1, _BLOCK_BYTES // row_bytes)
    leaf = jnp.zeros(shape, dtype)
    for i, start in enumerate(range(0, shape[0], per)):
        rows = _normal(jax.random.fold_in(key, i), (min(per, shape[0] - start), *shape[1:]), dtype)
        leaf = jax.block_until_ready(_put_rows(leaf, rows, start))
    return leaf


def random_params(model, shape, seed=0):
    """Parameters of the right tree without running `init` (a forward pass at full size)."""
    return random_tree(jax.eval_shape(model.init, jax.random.key(seed),
                                      jax.ShapeDtypeStruct(shape, jnp.float32))["params"], seed)


def fidelity(agent, grid, schedules: dict, count: int) -> dict[str, float | None]:
    """Mean cosine similarity of unmerged merged tokens with the baseline's, through `agent`'s trained
    SigLIP on `count` tabletop images of the patch grid `grid` (1, h, w); None for a schedule that merges in
    a layer the agent's SigLIP does not have."""
    patch = agent.policy.config.vision_size.patch
    if patch[0] != patch[1] or grid[1] != grid[2]:
        raise ValueError(f"fidelity needs square patches and a square grid, got patch {patch}, grid {grid}")
    side = grid[1] * patch[0]
    images = views(side, count)[0]
    vision = agent.params["PaliGemma"]["img"]

    def encode(schedule):
        module = agent.with_config(schedule=schedule, resolution=(side, side)).policy.img
        tokens, aux = jax.jit(module.apply)({"params": vision}, images)
        return tokens, aux["merge_state"]

    score, depth = fidelity_score(encode), agent.policy.config.vision_size.depth
    return {name: score(schedule) if all(s.layer < depth for s in schedule.steps) else None
            for name, schedule in schedules.items()}


LAYOUTS = pi05.LAYOUTS  # layers stacked and run as scans (openpi's tree), or each with its own parameters


def run(variant: str, resolutions, keeps, layers, count: int, repeats: int, agent, agent_name: str,
        layouts=("stacked",), profile: bool = False) -> dict:
    """Timing rows of `variant` (random weights) with fidelity scored through `agent`'s SigLIP, every method in each
    parameter layout of `layouts` (a scan copies each layer's weights out of the stack on every call on CPU); with
    `profile`, each row also carries XLA's per-op times by category (`stmerge_eval.report.profile`)."""
    if not layouts or set(layouts) - set(LAYOUTS):
        raise ValueError(f"layouts must be some of {LAYOUTS}, got {layouts}")
    rows = []
    for resolution in tqdm(resolutions, desc="bench_siglip", unit="res"):
        probe = siglip.Module(variant=variant, pool_type="none", scan=True)
        grid = probe.grid((1, count, resolution, resolution, 3))
        images = jnp.asarray(views(resolution, count))
        schedules = methods(probe.size, grid, keeps, layers)
        stacked = random_params(probe, images.shape)
        trees = {"stacked": stacked}
        if "per-layer" in layouts:
            trees["per-layer"] = siglip.convert_layout(stacked, scan=False)
        scores = fidelity(agent, grid, schedules, count)
        runs = [(layout, name, schedule) for layout in layouts for name, schedule in schedules.items()]
        calls = []  # each row compiled once, before any is timed: timed, then profiled
        for layout, name, schedule in tqdm(runs, desc=f"{resolution}px compile", unit="row", leave=False):
            model = siglip.Module(variant=variant, pool_type="none", scan=layout == "stacked", schedule=schedule)
            calls.append((model, jax.jit(lambda p, x, model=model: model.apply({"params": p}, x)[0]).lower(
                trees[layout], images).compile()))
        # timed in rounds that call every row in turn, so the machine's drifting load falls on all rows alike
        rounds = np.asarray(time_rounds([lambda e=encode, p=trees[layout]: e(p, images)
                                         for (layout, _, _), (_, encode) in zip(runs, calls)], repeats))
        base, stacked_ms = {}, {}  # per layout its baseline (column of rounds, FLOPs); per method its stacked row's ms
        for (layout, name, schedule), (model, encode), times in zip(runs, calls, rounds.T):
            flops = count * vit_flops(model.size, grid, schedule)["total"]
            base_times, base_flops = base.setdefault(layout, (times, flops))
            ms = float(np.median(times))
            if layout == "stacked":
                stacked_ms[name] = ms
            tokens = schedule.plan(grid, model.depth)[-1][1]
            predicted = base_flops / flops
            # The speed-up of each round (the baseline's call over this row's, a few seconds apart): paired, so a
            # load that drifts between rounds cancels; its median with a distribution-free interval.
            speedup, low, high, coverage = median_interval(base_times / times)
            rows.append({
                "resolution": resolution, "method": name, "layout": layout, "tokens_per_view": tokens, "ms": ms,
                "over_stacked": stacked_ms[name] / ms if layout != "stacked" and name in stacked_ms else None,
                "speedup": speedup, "speedup_interval": [low, high], "interval_coverage": coverage,
                "predicted_speedup": predicted, "measured_over_predicted": speedup / predicted,
                "measured_over_predicted_interval": [low / predicted, high / predicted], "gflops": flops / 1e9,
                "cosine": scores[name], "schedule": [(s.layer, s.r, s.config.stride) for s in schedule.steps],
                "profile": op_profile(encode, trees[layout], images, calls=repeats) if profile else None,
            })
    return {"variant": variant, "views": count, "layers": list(layers), "repeats": repeats, "layouts": list(layouts),
            "fidelity_agent": agent_name, "profiled": profile, "interleaved": True, "paired_rounds": True,
            "machine": machine_info(), "rows": rows}


def markdown(result: dict) -> str:
    lines = ["| px | method | tokens/view | ms per 3 views | speed-up | predicted (FLOPs) | measured/predicted "
             "| cosine to baseline |", "|---|---|---|---|---|---|---|---|"]
    several = len(result.get("layouts", ["stacked"])) > 1
    for r in result["rows"]:
        method = f"{r['method']}, {r['layout']} ({r['over_stacked']:.2f}x the stacked row)" if several and r.get(
            "over_stacked") else r["method"]
        ratio = f"{r['measured_over_predicted']:.2f}"
        if r["method"] != "baseline":
            ratio += " ({:.2f}-{:.2f})".format(*r["measured_over_predicted_interval"])
        lines.append(f"| {r['resolution']} | {method} | {r['tokens_per_view']} | {r['ms']:.0f} | "
                     f"{r['speedup']:.2f}x | {r['predicted_speedup']:.2f}x | {ratio} | "
                     f"{'-' if r['cosine'] is None else format(r['cosine'], '.3f')} |")
    m = result["machine"]
    lines += ["", f"{result['variant']}, {result['views']} views per batch, float32, parameters "
              f"{' and '.join(result.get('layouts', ['stacked']))}, merges in layers "
              f"{result['layers']}; "
              f"compiled ahead of time, one untimed call each, then {result['repeats']} rounds that call every row of "
              "a resolution in turn: ms the median of a row's rounds, speed-up the median of its rounds' own "
              "(the baseline's call over the row's in the same round), in brackets a distribution-free interval of "
              f"that median ({min(r['interval_coverage'] for r in result['rows']):.0%} coverage or more); jax {m['jax']} on "
              f"{m['backend']} ({describe_machine(m)}), {m['date']}. Cosine: the trained SigLIP of "
              f"`{result['fidelity_agent']}` (position embedding resampled) on tabletop images at the same patch grid, "
              "merged tokens unmerged to the patch grid (-: the schedule merges in a layer that encoder lacks); the timed "
              "encoder has random weights. ToMe's own schedule: r in every layer, cut to half a layer's tokens where it has "
              "fewer than 2r, as ToMe does."]
    if result.get("profiled"):
        lines += ["", *profile_table(result)]
    return "\n".join(lines) + "\n"


def profile_table(result: dict) -> list[str]:
    """Markdown lines: each row's op time by category, and its matrix products' speed-up over its layout's baseline
    beside the FLOPs model's (how much of the prediction the matrix work alone reaches)."""
    lines = ["XLA's per-op times of each row (`--profile`: its ops traced over the timed calls, summed per call; ops on "
             "parallel threads add up, so the sum can exceed the call), by category (`stmerge_eval.report.profile`):",
             "", "| px | method | layout | op ms | " + " | ".join(CATEGORIES) + " | matmul speed-up | predicted (FLOPs) |",
             "|---|---|---|---|" + "---|" * len(CATEGORIES) + "---|---|"]
    base = {}
    for r in result["rows"]:
        p = r["profile"]
        matmul = p["categories"]["matmul"]["ms"]
        base_matmul = base.setdefault((r["resolution"], r["layout"]), matmul)
        shares = " | ".join(f"{p['categories'][c]['share']:.1%}" for c in CATEGORIES)
        lines.append(f"| {r['resolution']} | {r['method']} | {r['layout']} | {p['op_ms']:.0f} | {shares} | "
                     f"{base_matmul / matmul:.2f}x | {r['predicted_speedup']:.2f}x |")
    return lines


def main(argv=None) -> None:
    parser = schedule_parser("stmerge-bench-siglip", __doc__, keeps=[0.5, 0.3, 0.1])
    parser.add_argument("--variant", default="B/14", help="ViT variant, e.g. B/14, So400m/14 (default B/14)")
    parser.add_argument("--views", type=positive_int, default=3)
    parser.add_argument("--block", default="bench_siglip", help="name of the docs page's block (default bench_siglip)")
    parser.add_argument("--layouts", nargs="+", choices=LAYOUTS, default=["stacked"],
                        help="parameter layouts to time, each with every method: stacked (openpi's tree, layers as "
                             "scans; the default) and per-layer")
    parser.add_argument("--profile", action="store_true",
                        help="also trace every row's timed calls and report XLA's per-op times by category")
    parser.add_argument("--fidelity-agent", default=FIDELITY_AGENT, type=pathlib.Path,
                        help="agent directory whose trained SigLIP scores fidelity (default agents/ft128)")
    args = parser.parse_args(argv)
    if args.smoke:
        apply_smoke(args, "bench siglip")
    size = siglip.Module(variant=args.variant).size  # a clear error for an unknown variant before any compute
    check_schedule_arguments(args, size.depth, size.patch[0])
    try:
        agent = load_agent(args.fidelity_agent)
    except (ValueError, OSError) as e:
        raise SystemExit(f"--fidelity-agent: {e}") from None
    depth = agent.policy.config.vision_size.depth
    if max(args.layers) >= depth:
        raise SystemExit(f"--layers: the fidelity agent's SigLIP ({args.fidelity_agent}) has {depth} layers, "
                         f"so merge layers must be < {depth}; got {args.layers}")
    result = run(args.variant, args.resolutions, args.keeps, args.layers, args.views, args.repeats, agent,
                 os.path.relpath(args.fidelity_agent, ROOT), tuple(dict.fromkeys(args.layouts)), args.profile)
    stem = "bench_siglip_smoke" if args.smoke else args.block
    write_results(args.out, stem, result, markdown(result), args.readme, args.block)


if __name__ == "__main__":
    main()
