"""Benchmark: end-to-end pi0.5 `sample_actions` latency with ToMe and ST-Merge, 224 to 1024 px.

In one process and one run, per resolution (its rows timed in rounds that call each in turn, so a
drifting load falls on all alike): the policy (three cameras as pi0.5, or two with the
masked one left out as in LIBERO; 10 flow steps; batch 1) without merging, and with ToMe and ST-Merge
schedules that keep a share of each camera's tokens after SigLIP's first layers (`--keeps`,
`--layers`), and ToMe with its own constant-r schedule at ST-Merge's FLOPs. For each: milliseconds
per `sample_actions`, speed-up over the baseline, the speed-up the FLOPs model predicts for this stack,
measured / predicted, the measured latency shares of SigLIP, the prefix pass and the action expert,
the process's peak memory, and the speed-up the FLOPs model predicts for the full-size pi0.5.

`--stack full` times openpi's pi0.5 at its real size (So400m/14 + gemma_2b + gemma_300m, 13.4 GB of
float32 parameters; a 224-px call takes about a minute on 2 cores, a 1024-px one much longer: run it in
the background); `--stack cpu` a scaled-down stack whose token costs keep pi0.5's proportions. Weights
are random: latency does not depend on their values (fidelity of the schedules is checked
by the evaluation, not here). `--dtypes float32 bfloat16` and `--layouts stacked per-layer` time every
row in each, one after the other in the same process; bfloat16 runs with bfloat16 parameters, as
openpi's `create_trained_policy` restores them for serving; per-layer gives SigLIP's and the decoder's
layers their own parameters (`Pi05Config.layout`). The results file is rewritten after each resolution.

  stmerge-bench-pi05                        # scaled stack at 224, 512, 1024 px (~15 min)
  stmerge-bench-pi05 --stack full --drop-masked --warmup 0 --stem bench_pi05_full_libero --readme docs/models.md
                                            # the real size, LIBERO's 2 cameras (about an hour)
  stmerge-bench-pi05 --resolutions 224 512 --keeps 0.3
  stmerge-bench-pi05 --stack full --resolutions 224 --dtypes float32 bfloat16 --stem bench_pi05_full_dtypes
  stmerge-bench-pi05 --stack full --resolutions 224 --layouts stacked per-layer --stem bench_pi05_full_layouts
  stmerge-bench-pi05 --smoke                # tiny, for CI
  stmerge-bench-pi05 --readme docs/models.md   # refresh the docs table
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import nonnegative_int, positive_int
from stmerge_eval.bench.options import check_schedule_arguments, schedule_parser
from stmerge_eval.bench.siglip import methods, random_tree, views
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import PeakRSS, describe_machine, machine_info
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import gemma, pi05

# The stacks timed. "full": openpi's pi0.5 (So400m/14 + gemma_2b + gemma_300m, pi05_libero's action shape and
# prompt length) at its real size, about 13.4 GB of float32 parameters. Scaled-down stacks: "cpu", an 8-layer
# SigLIP of width 128 and gemma's 4-layer "cpu_lm" / "cpu_expert" pair, so that an LM token costs about 4x a
# SigLIP token (pi0.5: 4.8x); "smoke", for CI.
STACKS = {
    "full": pi05.Pi05Config(action_dim=32, action_horizon=10, dtype="float32"),
    "cpu": pi05.Pi05Config(
        vision=ViTSize(128, 8, 512, 2, (14, 14)), paligemma_variant="cpu_lm", action_expert_variant="cpu_expert",
        action_dim=32, action_horizon=10, max_token_len=48, dtype="float32", vocab_size=1024),
    "smoke": pi05.Pi05Config(
        vision=ViTSize(32, 2, 64, 2, (14, 14)), paligemma_variant=gemma.GemmaConfig(32, 2, 64, 2, 1, 16),
        action_expert_variant=gemma.GemmaConfig(16, 2, 32, 2, 1, 16), action_dim=8, action_horizon=4,
        max_token_len=8, dtype="float32", vocab_size=64),
}
FULL = pi05.Pi05Config(action_horizon=10)  # openpi's pi05 sizes (pi05_libero's action horizon)
SHARES = ("vision", "prefix", "action_expert")
# The paper's measured pi0.5 speed-ups with ST-Merge (on a GPU, keeping 50 / 25 / 10% of SigLIP's tokens).
PAPER = {224: (1.7, 0.5), 512: (3.1, 0.25), 1024: (8.3, 0.1)}
MASKED_CAMERA = "right_wrist_0_rgb"  # LIBERO has no right wrist camera: openpi masks it


def observation(config: pi05.Pi05Config, seed: int = 0) -> pi05.Observation:
    """One example: tabletop views for every camera (the masked ones' masks False) and a prompt of half
    max_token_len tokens."""
    res = config.resolution[0]
    images = views(res, len(config.cameras))[0]
    length = config.max_token_len
    prompt = np.random.default_rng(seed).integers(0, config.vocab_size, (1, length), dtype=np.int32)
    return pi05.Observation(
        images={k: jnp.asarray(images[i][None]) for i, k in enumerate(config.cameras)},
        image_masks={k: jnp.full((1,), k not in config.masked_cameras) for k in config.cameras},
        state=jnp.zeros((1, config.action_dim), jnp.float32),
        tokenized_prompt=jnp.asarray(prompt), tokenized_prompt_mask=jnp.asarray(np.arange(length) < length // 2)[None])


def shares(flops: dict) -> dict[str, float]:
    return {k: flops[k] / flops["total"] for k in SHARES}


def compiled(fn, *args):
    """fn jitted and compiled ahead of time for args (nothing runs), and the seconds it took."""
    start = time.perf_counter()
    out = jax.jit(fn).lower(*args).compile()
    return out, time.perf_counter() - start


@dataclasses.dataclass
class Calls:
    """One schedule's calls, compiled ahead of time: `sample_actions` (batch 1), SigLIP with the prompt's embedding
    (`embed_prefix`) and one action-expert step on the cached prefix (`velocity`)."""

    policy: pi05.Pi05
    sample: object
    encode: object
    step: object
    compile_s: float
    xla_temp_gb: float | None


def prepare(policy: pi05.Pi05, params, obs, num_steps: int) -> Calls:
    rng = jax.random.key(0)
    sample, compile_s = compiled(lambda p, o: policy.sample_actions(p, rng, o, num_steps=num_steps), params, obs)
    memory = sample.memory_analysis()
    encode, _ = compiled(lambda p, o: policy.embed_prefix(p, o)[0], params, obs)
    cache = jax.eval_shape(policy.prefill, params, obs)
    x_t = jax.ShapeDtypeStruct((1, policy.config.action_horizon, policy.config.action_dim), jnp.float32)
    # the step as `sample_actions` runs it (`flow`: a stacked tree's action expert cut out per layer, once a call)
    step, _ = compiled(policy.flow.velocity, jax.eval_shape(policy.flow_params, params), cache, x_t,
                       jax.ShapeDtypeStruct((1,), jnp.float32))
    return Calls(policy, sample, encode, step, compile_s,
                 memory.temp_size_in_bytes / 2**30 if memory is not None else None)


def _ms(fn, *args) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) * 1e3


def measure(rows: list[Calls], params, obs, repeats: int, warmup: int, num_steps: int) -> list[dict]:
    """Every row's three calls in `warmup` untimed and `repeats` timed rounds, each round calling every row in turn
    (so the machine's drifting load falls on all rows alike): per row the median ms of `sample_actions`, the
    process's peak resident memory during its calls, XLA's planned temporary bytes, and the stages' shares of the
    call (SigLIP through `embed_prefix`; one action-expert step as `sample_actions` runs it x num_steps; the prefix
    pass the rest)."""
    times = [{"sample": [], "encode": [], "step": []} for _ in rows]
    peaks = [0] * len(rows)
    with tqdm(total=(warmup + repeats) * len(rows), desc="timing", unit="call", leave=False) as bar:
        for round_ in range(warmup + repeats):
            for i, row in enumerate(rows):
                bar.set_postfix(round=f"{round_ + 1}/{warmup + repeats}", warmup=round_ < warmup)
                with PeakRSS() as rss:
                    sample_ms = _ms(row.sample, params, obs)
                peaks[i] = max(peaks[i], rss.peak)
                encode_ms = _ms(row.encode, params, obs)
                # a cache of the prefill's shapes, not its values (latency does not depend on them): no prefix pass
                shapes = jax.eval_shape(row.policy.prefill, params, obs)
                cache = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), shapes)
                x_t = jnp.zeros((1, row.policy.config.action_horizon, row.policy.config.action_dim), jnp.float32)
                flow_params = row.policy.flow_params(params)
                step_ms = _ms(row.step, flow_params, cache, x_t, jnp.ones((1,), jnp.float32))
                del cache, flow_params  # one row's at a time: at 1024 px a cache is hundreds of MB
                if round_ >= warmup:
                    for key, ms in (("sample", sample_ms), ("encode", encode_ms), ("step", step_ms)):
                        times[i][key].append(ms)
                bar.update()
    out = []
    for row, t, peak in zip(rows, times, peaks):
        ms, encode_ms, step_ms = (statistics.median(t[k]) for k in ("sample", "encode", "step"))
        vision, action = encode_ms / ms, num_steps * step_ms / ms
        out.append({"ms": ms, "compile_s": row.compile_s, "peak_rss_gb": peak / 2**30, "xla_temp_gb": row.xla_temp_gb,
                    "measured_shares": {"vision": vision, "prefix": 1.0 - vision - action, "action_expert": action}})
    return out


def parameters(config: pi05.Pi05Config) -> dict:
    """Random parameters of openpi's tree in the config's layout and dtype: float32, or bfloat16 as openpi serves a
    policy (`create_trained_policy` restores them with dtype=bfloat16). Drawn a leaf at a time from the tree's
    shapes, so that memory peaks at the tree itself: `init` computes the whole tree in one program, whose
    temporaries come on top (the full-size per-layer variant was killed for memory at 24.4 GB that way)."""
    return random_tree(jax.eval_shape(pi05.Pi05(config).init, jax.random.key(0)), dtype=config.dtype)


def run(stack: str, resolutions, keeps, layers, repeats: int, num_steps: int, warmup: int = 1,
        dtypes=(None,), layouts=("stacked",), drop_masked: bool = False, vision_query_chunk: int | None = None,
        own_schedule: bool = True, on_resolution=None) -> dict:
    """Every schedule of `methods` at each resolution, in each dtype of `dtypes` (None: the stack's) and parameter
    layout of `layouts` (`Pi05Config.layout`), timed in one process, one (dtype, layout) after the other with its own
    random parameters (one tree in memory at a time); `on_resolution(result)` after each resolution
    with the rows so far (a long run leaves what it measured). vision_query_chunk: SigLIP's attention queries per
    block (`Pi05Config.vision_query_chunk`; None: all at once, as openpi). own_schedule: False leaves out ToMe's
    own-schedule rows."""
    dtypes = list(dict.fromkeys(d or STACKS[stack].dtype for d in dtypes))
    layouts = list(dict.fromkeys(layouts))
    if not dtypes or set(dtypes) - {"float32", "bfloat16"}:
        raise ValueError(f"dtypes must be some of float32, bfloat16; got {dtypes}")
    if not layouts or set(layouts) - set(pi05.LAYOUTS):
        raise ValueError(f"layouts must be some of {pi05.LAYOUTS}; got {layouts}")
    base_config = dataclasses.replace(STACKS[stack], dtype=dtypes[0], layout=layouts[0],
                                      masked_cameras=(MASKED_CAMERA,) if drop_masked else (),
                                      vision_query_chunk=vision_query_chunk)
    result = {"stack": stack, "config": _describe(base_config), "dtypes": dtypes, "layouts": layouts,
              "cameras": list(base_config.prefix_cameras), "vision_query_chunk": vision_query_chunk,
              "own_schedule": own_schedule,
              "layers": list(layers), "repeats": repeats,
              "warmup": warmup, "num_steps": num_steps, "interleaved": True, "shares": {}, "paper": PAPER, "machine": machine_info(),
              "rows": []}
    start = time.perf_counter()
    for dtype in dtypes:
        for layout in layouts:
            config = dataclasses.replace(base_config, dtype=dtype, layout=layout)
            params = parameters(config)
            for res in tqdm(resolutions, desc=f"bench_pi05 {dtype} {layout}", unit="res"):
                _resolution(result, dataclasses.replace(config, resolution=(res, res)), params, keeps, layers,
                            repeats, warmup, num_steps, own_schedule)
                result["seconds"] = time.perf_counter() - start
                if on_resolution is not None:
                    on_resolution(result)
            del params
    return result


def _resolution(result: dict, config: pi05.Pi05Config, params, keeps, layers, repeats, warmup, num_steps,
                own_schedule: bool = True) -> None:
    """Add the rows of every schedule at the config's resolution and dtype to `result`."""
    res = config.resolution[0]
    full = dataclasses.replace(FULL, resolution=(res, res), masked_cameras=config.masked_cameras)
    obs = observation(config)
    schedules = methods(config.vision_size, config.grid, keeps, layers,  # ToMe's own schedule at equal policy FLOPs
                        lambda s, c=config: dataclasses.replace(c, schedule=s).flops(num_steps)["total"], own_schedule)
    result["shares"][res] = {"flops": shares(config.flops(num_steps)), "full_flops": shares(full.flops(num_steps))}
    first = {(r["resolution"], r["method"]): r["ms"] for r in result["rows"]
             if (r["dtype"], r["layout"]) == (result["dtypes"][0], result["layouts"][0])}
    calls = [prepare(pi05.Pi05(dataclasses.replace(config, schedule=schedule)), params, obs, num_steps)
             for schedule in tqdm(schedules.values(), desc=f"{res}px compile", unit="method", leave=False)]
    base = None
    for name, schedule, row, timed in zip(schedules, schedules.values(), calls,
                                          measure(calls, params, obs, repeats, warmup, num_steps)):
        flops = row.policy.config.flops(num_steps)
        full_flops = dataclasses.replace(full, schedule=schedule).flops(num_steps)
        base = base or {"ms": timed["ms"], "flops": flops["total"], "full": full_flops["total"]}
        result["rows"].append({
            "resolution": res, "method": name, "dtype": config.dtype, "layout": config.layout,
            "tokens_per_camera": flops["tokens_per_camera"], "prefix_tokens": flops["prefix_tokens"], **timed,
            "speedup": base["ms"] / timed["ms"],
            "over_first": first[res, name] / timed["ms"] if (res, name) in first else None,
            "predicted_speedup": base["flops"] / flops["total"],
            "measured_over_predicted": (base["ms"] / timed["ms"]) / (base["flops"] / flops["total"]),
            "gflops": flops["total"] / 1e9, "flops_shares": shares(flops),
            "full_predicted_speedup": base["full"] / full_flops["total"], "full_tflops": full_flops["total"] / 1e12,
            "schedule": [(s.layer, s.r, s.config.stride) for s in schedule.steps],
        })


def _describe(config: pi05.Pi05Config) -> str:
    v, lm, ex = config.vision_size, config.lm, config.expert
    return (f"SigLIP width {v.width} x {v.depth} layers (patch {v.patch[0]}), LM width {lm.width} x {lm.depth} "
            f"(mlp {lm.mlp_dim}), action expert width {ex.width} (mlp {ex.mlp_dim}), {lm.num_heads} heads "
            f"(MQA, head_dim {lm.head_dim}), {len(config.prefix_cameras)} of {len(config.cameras)} cameras in the "
            f"prefix, prompt {config.max_token_len} tokens, "
            f"horizon {config.action_horizon}")


def encoder_speedups(result: dict) -> list[tuple[float, float]]:
    """Per row, SigLIP's own speed-up over its variant's baseline at the same resolution: measured (`embed_prefix`
    timed alone) and predicted (the FLOPs model's vision FLOPs), read from the rows' fields."""
    base, out = {}, []
    for r in result["rows"]:
        ms, flops = r["ms"] * r["measured_shares"]["vision"], r["gflops"] * r["flops_shares"]["vision"]
        base_ms, base_flops = base.setdefault((r["resolution"], r.get("dtype"), r.get("layout")), (ms, flops))
        out.append((base_ms / ms, base_flops / flops))
    return out


def markdown(result: dict) -> str:
    lines = ["| px | method | tokens/camera | prefix tokens | ms | speed-up | predicted (FLOPs) | measured/predicted "
             "| SigLIP alone: speed-up, predicted, ratio | vision / prefix / action expert, measured | peak RSS GB "
             "| full pi0.5 predicted | paper (measured) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    # results files from before --dtypes / --layouts name one dtype and no layout
    dtypes, layouts = result.get("dtypes") or [result["dtype"]], result.get("layouts", ["stacked"])

    def variant(dtype, layout):  # the parts of a row's variant that vary in this run
        return " ".join(part for part, several in ((dtype, len(dtypes) > 1), (layout, len(layouts) > 1)) if several)

    for r, (encoder, encoder_predicted) in zip(result["rows"], encoder_speedups(result)):
        paper = PAPER.get(r["resolution"])
        paper = f"{paper[0]}x at keep {paper[1]:.0%}" if paper and r["method"] == "baseline" else ""
        split = " / ".join(f"{r['measured_shares'][k]:.0%}" for k in SHARES)
        method, over = r["method"], r.get("over_first", r.get("over_first_dtype"))
        if len(dtypes) > 1 or len(layouts) > 1:
            method += f", {variant(r.get('dtype'), r.get('layout', 'stacked'))}" + (
                f" ({over:.2f}x the {variant(dtypes[0], layouts[0])} row)" if over else "")
        lines.append(f"| {r['resolution']} | {method} | {r['tokens_per_camera']} | {r['prefix_tokens']} | "
                     f"{r['ms']:.0f} | {r['speedup']:.2f}x | {r['predicted_speedup']:.2f}x | "
                     f"{r['measured_over_predicted']:.2f} | {encoder:.2f}x, {encoder_predicted:.2f}x, "
                     f"{encoder / encoder_predicted:.2f} | {split} | {r['peak_rss_gb']:.1f} | "
                     f"{r['full_predicted_speedup']:.2f}x | {paper} |")
    lines += ["", "Baseline cost shares by the FLOPs model, vision / prefix LM / action expert:", "",
              "| px | this stack | full pi0.5 |", "|---|---|---|"]
    for res, s in result["shares"].items():
        cells = [" / ".join(f"{s[kind][k]:.0%}" for k in SHARES) for kind in ("flops", "full_flops")]
        lines.append(f"| {res} | " + " | ".join(cells) + " |")
    m = result["machine"]
    lines += ["", f"Stack `{result['stack']}`: {result['config']}. `sample_actions` with {result['num_steps']} flow "
              f"steps, batch 1, {' and '.join(dtypes)}, cameras {', '.join(result['cameras'])}"
              + (f", SigLIP's queries in blocks of {result['vision_query_chunk']}" if result.get("vision_query_chunk")
                 else "") + f"; merges in SigLIP layers "
              f"{result['layers']}; compiled ahead of time, then {result['warmup']} untimed and {result['repeats']} timed "
              + ("rounds, each calling every row of a resolution in turn (the median); " if result.get("interleaved")
                 else "calls of each row, one row after the other (the median); ")
              + "measured shares: `embed_prefix` (SigLIP) and one action-expert step (as `sample_actions` runs it) x "
              "the flow steps, timed alone, "
              "the prefix pass the rest; SigLIP alone: `embed_prefix` against its variant's baseline at that resolution, "
              "beside the FLOPs model's vision FLOPs; peak RSS: the process's while the row ran; "
              + ("bfloat16 rows with bfloat16 parameters (as openpi serves a policy); " if "bfloat16" in dtypes else "")
              + ("per-layer rows with each layer's own parameters (`Pi05Config.layout`), stacked ones with openpi's "
                 "stacked tree; " if "per-layer" in layouts else "")
              + ("each variant timed after the one before in the same process, with its own random weights; "
                 if len(dtypes) * len(layouts) > 1 else "") +
              f"random weights (latency does not depend on their values). jax {m['jax']} on {m['backend']} "
              f"({describe_machine(m)}), {m['date']}; {result.get('seconds', 0) / 60:.0f} min. Full pi0.5: So400m/14 + "
              "gemma_2b + gemma_300m, prompt 200 tokens; the paper's speed-ups were measured on a GPU."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = schedule_parser("stmerge-bench-pi05", __doc__, keeps=[0.3, 0.1])
    parser.add_argument("--stack", default="cpu", choices=sorted(STACKS), help="stack to time (default cpu)")
    parser.add_argument("--num-steps", type=positive_int, default=10, help="flow-matching Euler steps (pi0.5: 10)")
    parser.add_argument("--dtypes", nargs="+", choices=("float32", "bfloat16"),
                        help="dtypes to time every row in, one after the other (default: the stack's); bfloat16 "
                             "with bfloat16 parameters, as openpi serves a policy")
    parser.add_argument("--layouts", nargs="+", choices=pi05.LAYOUTS, default=["stacked"],
                        help="parameter layouts to time every row in (default stacked, openpi's tree); per-layer: each "
                             "layer its own parameters, which on CPU saves copying them out of the stack every call")
    parser.add_argument("--drop-masked", action="store_true",
                        help=f"2 cameras: {MASKED_CAMERA} masked and left out of the prefix (LIBERO's case)")
    parser.add_argument("--vision-query-chunk", type=positive_int, default=None,
                        help="SigLIP's attention in blocks of this many queries (same result up to rounding; at "
                             "1024 px it cuts a camera's 1.8 GB of logits); default: all at once, as openpi")
    parser.add_argument("--warmup", type=nonnegative_int, default=1, help="untimed calls after compiling, per row")
    parser.add_argument("--no-own-schedule", dest="own_schedule", action="store_false",
                        help="leave out ToMe's own-schedule rows (r in every SigLIP layer holds more memory: at full "
                             "size, 3 cameras and 1024 px the process passed this machine's 24 GB)")
    parser.add_argument("--stem", help="results file name and the docs page's block (default: bench_pi05 for the "
                                       "cpu stack, else bench_pi05_<stack>)")
    args = parser.parse_args(argv)
    if args.smoke:
        apply_smoke(args, "bench pi05")
    size = STACKS[args.stack].vision_size
    check_schedule_arguments(args, size.depth, size.patch[0])
    block = args.stem or ("bench_pi05" if args.stack == "cpu" else f"bench_pi05_{args.stack}")  # the docs' table
    stem = "bench_pi05_smoke" if args.smoke and not args.stem else block

    def save(result):
        write_results(args.out, stem, result, markdown(result), args.readme, block)

    save(run(args.stack, args.resolutions, args.keeps, args.layers, args.repeats, args.num_steps, args.warmup,
             args.dtypes or (None,), args.layouts, args.drop_masked, args.vision_query_chunk, args.own_schedule,
             on_resolution=save))


if __name__ == "__main__":
    main()
