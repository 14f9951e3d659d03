"""Benchmark: end-to-end pi0.5 `sample_actions` latency with ToMe and ST-Merge, 224 to 1024 px.

In one process and one run, per resolution: the policy (three cameras, as pi0.5; 10 flow
steps; batch 1; float32) without merging, and with ToMe and ST-Merge schedules that keep a
share of each camera's tokens after SigLIP's first layers (`--keeps`, `--layers`). For each:
milliseconds per `sample_actions`, speed-up over the baseline, the speed-up the FLOPs model
predicts for this stack, measured / predicted, and the speed-up the model predicts for the
full-size pi0.5 (So400m/14 + gemma_2b + gemma_300m, max_token_len 200) under the same schedule.

A full-size pi0.5 does not fit this CPU's time, so the measured stack is scaled down
(`--stack`); its baseline's cost shares (vision / prefix LM / action expert) are given from
the FLOPs model and as measured latency (SigLIP alone, then + prefix pass, then + Euler
steps), beside the full-size shares. Weights are freshly initialised: latency does not
depend on them (fidelity of the schedules is checked by the evaluation, not here).

  stmerge-bench-pi05                        # scaled stack at 224, 512, 1024 px (~15 min)
  stmerge-bench-pi05 --resolutions 224 512 --keeps 0.3
  stmerge-bench-pi05 --smoke                # tiny, for CI
  stmerge-bench-pi05 --readme docs/models.md   # refresh the docs table
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import positive_int
from stmerge_eval.bench.options import check_schedule_arguments, schedule_parser
from stmerge_eval.bench.siglip import methods, views
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import machine_info, time_call
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import gemma, pi05

# Scaled-down pi0.5 stacks. "cpu": an 8-layer SigLIP of width 128 and gemma's 4-layer "cpu_lm" /
# "cpu_expert" pair, so that an LM token costs about 4x a SigLIP token (pi0.5: 4.8x); pi0.5's LIBERO
# action shape.
STACKS = {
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


def observation(config: pi05.Pi05Config, seed: int = 0) -> pi05.Observation:
    """One example: tabletop views for every camera and a prompt of half max_token_len tokens."""
    res = config.resolution[0]
    images = views(res, len(config.cameras))[0]
    length = config.max_token_len
    prompt = np.random.default_rng(seed).integers(0, config.vocab_size, (1, length), dtype=np.int32)
    return pi05.Observation(
        images={k: jnp.asarray(images[i][None]) for i, k in enumerate(config.cameras)},
        image_masks={k: jnp.ones((1,), bool) for k in config.cameras},
        state=jnp.zeros((1, config.action_dim), jnp.float32),
        tokenized_prompt=jnp.asarray(prompt), tokenized_prompt_mask=jnp.asarray(np.arange(length) < length // 2)[None])


def shares(flops: dict) -> dict[str, float]:
    return {k: flops[k] / flops["total"] for k in SHARES}


def measured_shares(policy, params, obs, repeats: int) -> dict[str, float]:
    """Latency shares of the baseline: SigLIP, + the prefix pass, + the Euler steps."""
    rng = jax.random.key(0)
    encode = jax.jit(lambda p, o: policy.embed_prefix(p, o)[0])
    prefill = jax.jit(lambda p, o: policy.prefill(p, o)[0])
    sample = jax.jit(lambda p, o: policy.sample_actions(p, rng, o))
    ms = [time_call(fn, params, obs, repeats=repeats) for fn in (encode, prefill, sample)]
    return {"vision": ms[0] / ms[2], "prefix": (ms[1] - ms[0]) / ms[2], "action_expert": (ms[2] - ms[1]) / ms[2]}


def run(stack: str, resolutions, keeps, layers, repeats: int, num_steps: int) -> dict:
    base_config = STACKS[stack]
    params = pi05.Pi05(base_config).init(jax.random.key(0))  # the tree is the same at every resolution
    rows, stack_shares = [], {}
    for res in tqdm(resolutions, desc="bench_pi05", unit="res"):
        config = dataclasses.replace(base_config, resolution=(res, res))
        full = dataclasses.replace(FULL, resolution=(res, res))
        obs = observation(config)
        schedules = methods(config.vision_size, config.grid, keeps, layers,  # ToMe's own schedule at equal policy FLOPs
                            lambda s, c=config: dataclasses.replace(c, schedule=s).flops(num_steps)["total"])
        base_policy = pi05.Pi05(config)
        stack_shares[res] = {"flops": shares(config.flops(num_steps)), "full_flops": shares(full.flops(num_steps)),
                             "measured": measured_shares(base_policy, params, obs, repeats)}
        base = None
        for name, schedule in tqdm(schedules.items(), desc=f"{res}px", unit="method", leave=False):
            policy = pi05.Pi05(dataclasses.replace(config, schedule=schedule))
            sample = jax.jit(lambda p, o, policy=policy: policy.sample_actions(p, jax.random.key(0), o,
                                                                               num_steps=num_steps))
            ms = time_call(sample, params, obs, repeats=repeats)
            flops = policy.config.flops(num_steps)
            full_flops = dataclasses.replace(full, schedule=schedule).flops(num_steps)
            base = base or {"ms": ms, "flops": flops["total"], "full": full_flops["total"]}
            rows.append({
                "resolution": res, "method": name, "tokens_per_camera": flops["tokens_per_camera"],
                "prefix_tokens": flops["prefix_tokens"], "ms": ms, "speedup": base["ms"] / ms,
                "predicted_speedup": base["flops"] / flops["total"],
                "measured_over_predicted": (base["ms"] / ms) / (base["flops"] / flops["total"]),
                "gflops": flops["total"] / 1e9, "full_predicted_speedup": base["full"] / full_flops["total"],
                "full_tflops": full_flops["total"] / 1e12,
                "schedule": [(s.layer, s.r, s.config.stride) for s in schedule.steps],
            })
    return {"stack": stack, "config": _describe(base_config), "layers": list(layers), "repeats": repeats,
            "num_steps": num_steps, "shares": stack_shares, "machine": machine_info(), "rows": rows}


def _describe(config: pi05.Pi05Config) -> str:
    v, lm, ex = config.vision_size, config.lm, config.expert
    return (f"SigLIP width {v.width} x {v.depth} layers (patch {v.patch[0]}), LM width {lm.width} x {lm.depth} "
            f"(mlp {lm.mlp_dim}), action expert width {ex.width} (mlp {ex.mlp_dim}), {lm.num_heads} heads "
            f"(MQA, head_dim {lm.head_dim}), {len(config.cameras)} cameras, prompt {config.max_token_len} tokens, "
            f"horizon {config.action_horizon}")


def markdown(result: dict) -> str:
    lines = ["| px | method | tokens/camera | prefix tokens | ms | speed-up | predicted (FLOPs) | measured/predicted "
             "| full pi0.5 predicted |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['resolution']} | {r['method']} | {r['tokens_per_camera']} | {r['prefix_tokens']} | "
                     f"{r['ms']:.0f} | {r['speedup']:.2f}x | {r['predicted_speedup']:.2f}x | "
                     f"{r['measured_over_predicted']:.2f} | {r['full_predicted_speedup']:.2f}x |")
    lines += ["", "Baseline cost shares, vision / prefix LM / action expert:", "",
              "| px | scaled stack, FLOPs | scaled stack, measured latency | full pi0.5, FLOPs |", "|---|---|---|---|"]
    for res, s in result["shares"].items():
        cells = [" / ".join(f"{s[kind][k]:.0%}" for k in SHARES) for kind in ("flops", "measured", "full_flops")]
        lines.append(f"| {res} | " + " | ".join(cells) + " |")
    m = result["machine"]
    lines += ["", f"Scaled stack `{result['stack']}`: {result['config']}. `sample_actions` with "
              f"{result['num_steps']} flow steps, batch 1, float32; merges in SigLIP layers {result['layers']}; "
              f"median of {result['repeats']} calls after one compile call; jax {m['jax']} on {m['backend']} "
              f"({m['cpu']}), {m['date']}. Full pi0.5: So400m/14 + gemma_2b + gemma_300m, prompt 200 tokens, FLOPs "
              "model only."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = schedule_parser("stmerge-bench-pi05", __doc__, keeps=[0.3, 0.1])
    parser.add_argument("--stack", default="cpu", choices=sorted(STACKS), help="scaled-down stack (default cpu)")
    parser.add_argument("--num-steps", type=positive_int, default=10, help="flow-matching Euler steps (pi0.5: 10)")
    args = parser.parse_args(argv)
    if args.smoke:
        apply_smoke(args, "bench pi05")
    size = STACKS[args.stack].vision_size
    check_schedule_arguments(args, size.depth, size.patch[0])
    result = run(args.stack, args.resolutions, args.keeps, args.layers, args.repeats, args.num_steps)
    stem = "bench_pi05_smoke" if args.smoke else "bench_pi05"
    write_results(args.out, stem, result, markdown(result), args.readme, "bench_pi05")


if __name__ == "__main__":
    main()
