"""Benchmark: training and policy calls split over devices, measured here, and the scaling to expect elsewhere.

Measured: for each device count, a fresh process with that many forced host devices (XLA's CPU backend splits
this machine's cores between them) times training steps of the closed-loop agent's model (the batch split,
the state replicated: `train.fit`'s step) and batched policy calls (`closed_loop.run_episodes`' split), on
synthetic inputs of the agent's shapes (speed does not depend on the values). On 2 CPU cores there is little
to gain: the devices share the same cores.

Modelled: the speed-up of data-parallel training on N accelerators by the FLOPs model, for this agent and for
openpi's pi0.5: a step's compute (3x the forward FLOPs of the loss, per example) divided over the devices,
plus a ring all-reduce of the float32 gradients (2 (N - 1) / N of their bytes over each link). The device's
sustained FLOP/s and the link's bandwidth are assumptions (`--device-tflops`, `--link-gbs`), not measurements;
the table says which were used.

    stmerge-bench-devices --readme docs/closed_loop.md      # 1 and 2 devices here, the model for 1-64 (~3 min)
    stmerge-bench-devices --smoke                            # tiny, for CI
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_eval.arguments import positive_float, positive_int
from stmerge_eval.parallel import DataParallel
from stmerge_eval.policy.agent import model_config
from stmerge_eval.policy.train import TrainConfig, Trainer
from stmerge_eval.presets import MODELS, PROMPT_TOKENS, apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import describe_machine, machine_info, time_call
from stmerge_jax.models import pi05

VOCAB = 512  # the shipped SentencePiece prompt tokenizer's
PAPER_VOCAB = 257_152  # PaliGemma's


def agent_config(model: str, resolution: int) -> pi05.Pi05Config:
    """The closed-loop agent's model config (`agent.model_config`) at a size of `MODELS`."""
    vocab = PAPER_VOCAB if model == "paper" else VOCAB
    return model_config(MODELS[model], resolution, vocab, PROMPT_TOKENS[model])


def inputs(config: pi05.Pi05Config, batch: int, seed: int = 0):
    """A synthetic observation, action targets and flow noise of `batch` examples in the config's shapes."""
    rng = np.random.default_rng(seed)
    res, length = config.resolution, config.max_token_len
    obs = pi05.Observation(
        images={k: rng.uniform(-1, 1, (batch, *res, 3)).astype(np.float32) for k in config.cameras},
        image_masks={k: np.full((batch,), k not in config.masked_cameras) for k in config.cameras},
        state=rng.standard_normal((batch, config.action_dim)).astype(np.float32),
        tokenized_prompt=rng.integers(0, config.vocab_size, (batch, length)).astype(np.int32),
        tokenized_prompt_mask=np.broadcast_to(np.arange(length) < length // 2, (batch, length)).copy())
    shape = (batch, config.action_horizon, config.action_dim)
    return obs, rng.uniform(-1, 1, shape).astype(np.float32), rng.standard_normal(shape).astype(np.float32)


def worker(model: str, resolution: int, batch: int, steps: int, noise_samples: int) -> dict:
    """Steps/s of training and calls/s of batched policy calls on all of this process's devices."""
    config = agent_config(model, resolution)
    policy = pi05.Pi05(config)
    parallel = DataParallel(jax.device_count())
    parallel.check_batch(batch)
    obs, actions, noise = inputs(config, batch)

    def loss_fn(params, batch_inputs, rng):
        o, a = batch_inputs
        return jnp.mean(policy.compute_loss(params, rng, o, a, train=True, noise_samples=noise_samples))

    trainer = Trainer(loss_fn, TrainConfig(steps=max(steps, 2), warmup_steps=1))
    state = parallel.replicate(trainer.init_state(policy.init(jax.random.key(0))))
    placed = parallel.split((obs, actions))
    rng = jax.random.key(1)
    state, _ = trainer.step(state, placed, rng, 1)  # compile
    jax.block_until_ready(state)
    start = time.perf_counter()
    for step in range(steps):
        state, out = trainer.step(state, placed, jax.random.fold_in(rng, step), step + 2)
    jax.block_until_ready(out)
    step_s = (time.perf_counter() - start) / steps
    params = state["ema"]
    sample = jax.jit(lambda p, o, n: policy.sample_actions(p, rng, o, noise=n))
    obs_split, noise_split = parallel.split((obs, noise))
    call_ms = time_call(lambda: jax.block_until_ready(sample(params, obs_split, noise_split)), repeats=max(steps, 3))
    return {"devices": jax.device_count(), "train_steps_per_s": 1 / step_s,
            "train_samples_per_s": batch / step_s, "policy_calls_per_s": 1e3 / call_ms,
            "policy_actions_per_s": batch * 1e3 / call_ms}


def measure(counts: list[int], model: str, resolution: int, batch: int, steps: int, noise_samples: int) -> list[dict]:
    """One fresh process per device count (XLA fixes the count when its backend starts)."""
    rows = []
    for count in counts:
        flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={count}".strip()
        done = subprocess.run([sys.executable, "-m", "stmerge_eval.bench.devices", "--worker", "--model", model,
                               "--resolution", str(resolution), "--batch", str(batch), "--steps", str(steps),
                               "--noise-samples", str(noise_samples)],
                              capture_output=True, text=True, env={**os.environ, "XLA_FLAGS": flags}, timeout=3600)
        if done.returncode != 0:
            raise RuntimeError(f"the {count}-device run failed: {done.stderr[-2000:]}")
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]))
    for row in rows:
        for key in ("train_samples_per_s", "policy_actions_per_s"):
            row[key.replace("_per_s", "_speedup")] = row[key] / rows[0][key]
    return rows


def parameter_count(config: pi05.Pi05Config) -> int:
    shapes = jax.eval_shape(pi05.Pi05(config).init, jax.random.key(0))
    return sum(math.prod(x.shape) for x in jax.tree.leaves(shapes))


def training_flops(config: pi05.Pi05Config, noise_samples: int) -> float:
    """Forward + backward FLOPs (3x forward) of one example's loss: the prefix once, the expert per noise pair."""
    f = config.flops(num_steps=1)
    return 3 * (f["vision"] + f["prefix"] + noise_samples * f["action_expert"])


def model_scaling(model: str, resolution: int, batch: int, noise_samples: int, counts: list[int], tflops: float,
                  link_gbs: float) -> dict:
    """Expected data-parallel step time and speed-up on N devices, by the FLOPs model."""
    config = agent_config(model, resolution)
    params = parameter_count(config)
    compute_s = training_flops(config, noise_samples) * batch / (tflops * 1e12)
    rows = []
    for n in counts:
        reduce_s = 2 * (n - 1) / n * params * 4 / (link_gbs * 1e9)
        step_s = compute_s / n + reduce_s
        rows.append({"devices": n, "step_ms": step_s * 1e3, "compute_ms": compute_s / n * 1e3,
                     "all_reduce_ms": reduce_s * 1e3, "speedup": compute_s / step_s, "efficiency": compute_s / step_s / n})
    return {"model": model, "resolution": resolution, "tokens_per_camera": config.tokens_per_camera,
            "parameters": params, "training_gflops_per_example": training_flops(config, noise_samples) / 1e9,
            "rows": rows}


def markdown(result: dict) -> str:
    m, a = result["machine"], result["measured_settings"]
    lines = ["| devices (forced, this CPU) | training samples/s | speed-up | batched policy actions/s | speed-up |",
             "|---|---|---|---|---|"]
    for r in result["measured"]:
        lines.append(f"| {r['devices']} | {r['train_samples_per_s']:.1f} | {r['train_samples_speedup']:.2f}x | "
                     f"{r['policy_actions_per_s']:.0f} | {r['policy_actions_speedup']:.2f}x |")
    lines += ["", f"The `{a['model']}` agent's model at {a['resolution']} px, batch {a['batch']} (training, "
              f"{a['noise_samples']} noise pairs per example, and policy calls), {a['steps']} timed steps after a "
              f"compile step; jax {m['jax']} on {m['backend']} ({describe_machine(m)}), {m['date']}.", ""]
    for block in result["modelled"]:
        lines += [f"Expected data-parallel training speed-up, `{block['model']}` stack at {block['resolution']} px "
                  f"({block['parameters'] / 1e6:.1f}M parameters, {block['training_gflops_per_example']:.3g} GFLOPs "
                  f"per example), batch {result['modelled_settings']['batch']}:", "",
                  "| devices | step ms | compute ms | all-reduce ms | speed-up | efficiency |", "|---|---|---|---|---|---|"]
        for r in block["rows"]:
            lines.append(f"| {r['devices']} | {r['step_ms']:.3g} | {r['compute_ms']:.3g} | {r['all_reduce_ms']:.3g} | "
                         f"{r['speedup']:.2f}x | {r['efficiency']:.0%} |")
        lines.append("")
    s = result["modelled_settings"]
    lines.append(f"Modelled, not measured: {s['device_tflops']:g} TFLOP/s sustained per device and {s['link_gbs']:g} "
                 "GB/s per link (assumptions), float32 gradients in a ring all-reduce, no overlap of the all-reduce "
                 "with the backward pass (overlap would hide part of it).")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-bench-devices", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=sorted(MODELS), default="cpu", help="the agent's size timed here")
    p.add_argument("--resolution", type=positive_int, default=32, help="camera resolution of the timed agent (px)")
    p.add_argument("--batch", type=positive_int, default=32, help="examples per training step and per policy call")
    p.add_argument("--steps", type=positive_int, default=10, help="timed training steps and policy calls")
    p.add_argument("--noise-samples", type=positive_int, default=4, help="noise pairs per example (train --noise-samples)")
    p.add_argument("--devices", type=positive_int, nargs="+", default=[1, 2], help="device counts measured here")
    p.add_argument("--model-devices", type=positive_int, nargs="+", default=[1, 2, 4, 8, 16, 32],
                   help="device counts of the modelled table (each dividing --model-batch)")
    p.add_argument("--model-batch", type=positive_int, default=32,
                   help="global batch of the modelled table (default: openpi's TrainConfig default, 32)")
    p.add_argument("--device-tflops", type=positive_float, default=400.0,
                   help="assumed sustained TFLOP/s of one accelerator (default: an H100 at about 40%% of its bf16 peak)")
    p.add_argument("--link-gbs", type=positive_float, default=350.0,
                   help="assumed all-reduce bandwidth per link in GB/s (default: about NVLink 4's; across hosts "
                        "InfiniBand gives about 50 per NIC)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results"))
    p.add_argument("--readme", type=pathlib.Path, help="markdown page whose bench_devices block to refresh")
    p.add_argument("--smoke", action="store_true", help="the smoke model, 2 steps (CI)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one device count, in a fresh process
    args = p.parse_args(argv)
    if args.smoke:
        apply_smoke(args, "bench devices")
    if args.resolution % MODELS[args.model].vision_size.patch[0]:
        p.error(f"--resolution {args.resolution} must be a multiple of the patch size "
                f"{MODELS[args.model].vision_size.patch[0]}")
    bad = [n for n in args.devices if args.batch % n]
    if bad:
        p.error(f"--batch {args.batch} must be a multiple of every --devices count, not of {bad}")
    bad = [n for n in args.model_devices if args.model_batch % n]
    if bad:
        p.error(f"--model-batch {args.model_batch} must be a multiple of every --model-devices count, not of {bad}")
    if args.worker:
        print(json.dumps(worker(args.model, args.resolution, args.batch, args.steps, args.noise_samples)))
        return
    measured = measure(args.devices, args.model, args.resolution, args.batch, args.steps, args.noise_samples)
    modelled = [model_scaling(model, res, args.model_batch, args.noise_samples, args.model_devices, args.device_tflops, args.link_gbs)
                for model, res in ((args.model, args.resolution), ("paper", 224))]
    result = {"measured": measured, "modelled": modelled, "machine": machine_info(),
              "measured_settings": {"model": args.model, "resolution": args.resolution, "batch": args.batch,
                                    "steps": args.steps, "noise_samples": args.noise_samples},
              "modelled_settings": {"batch": args.model_batch, "device_tflops": args.device_tflops, "link_gbs": args.link_gbs}}
    write_results(args.out, "bench_devices_smoke" if args.smoke else "bench_devices", result, markdown(result),
                  args.readme, "bench_devices")


if __name__ == "__main__":
    main()
