"""Train pi0.5-style agents on the scenes' demonstrations and evaluate them closed-loop, with and without merging.

    python -m eval.vla train --data data/demos32 --out runs/base32                      # from scratch
    python -m eval.vla train --data data/demos128 --init runs/base32/agent --out runs/ft128 --steps 600
    python -m eval.vla train ... --method st-merge --keep 0.1                            # fine-tune with merging on
    python -m eval.vla evaluate --agents runs/base32/agent runs/ft64/agent runs/ft128/agent --readme README.md
    python -m eval.vla tables --results results/vla.json --readme README.md             # tables from a results file
    python -m eval.vla tables --results results/vla32.json results/vla64.json ...       # runs split by resolution
    python -m eval.vla train --smoke ... ; python -m eval.vla evaluate --smoke ...     # tiny, for CI

Model sizes (`MODELS`): "cpu" is the size trained here; "paper" is openpi's pi0.5 (So400m/14, gemma_2b,
gemma_300m), whose resolution ladder `LADDERS["paper"]` (224 / 512 / 1024 px: 256 / 1296 / 5329
tokens per camera) is the paper's, for a GPU. The CPU ladder keeps the token counts' ratios
(32 / 64 / 128 px with 8-px patches: 16 / 64 / 256 tokens per camera, 1x / 4x / 16x).
"""

from __future__ import annotations

# isort: off
import eval  # noqa: F401  (XLA flags and headless GL, before jax is imported)
# isort: on

import argparse
import collections
import dataclasses
import hashlib
import json
import os
import pathlib
import statistics
import sys
import threading
import time

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eval import agent as agent_lib
from eval import closed_loop, plots, scenes
from eval import train as train_lib
from eval.dataset import Dataset, DatasetError, atomic_write
from eval.env import Env, openpi_observation
from eval.experts import episode_keys
from eval.render import Renderer
from eval.report import replace_block
from eval.timing import machine_info
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import gemma, pi05
from stmerge_jax.schedule import METHODS, MergeSchedule, keep_ratio_schedule, method_config, method_schedule

MERGE_LAYERS = (0, 1)  # SigLIP layers that merge (the shallow ones, as the paper)

MODELS = {
    # SigLIP 128 x 4 layers (8-px patches), LM 128 x 4, action expert 64 x 4: about 2.1M parameters
    "cpu": pi05.Pi05Config(
        vision=ViTSize(128, 4, 512, 4, (8, 8)), paligemma_variant=gemma.GemmaConfig(128, 4, 384, 2, 1, 64),
        action_expert_variant=gemma.GemmaConfig(64, 4, 192, 2, 1, 64), action_dim=8, action_horizon=10,
        dtype="float32", query_chunk=None),
    "smoke": pi05.Pi05Config(
        vision=ViTSize(32, 2, 64, 2, (8, 8)), paligemma_variant=gemma.GemmaConfig(32, 2, 64, 2, 1, 16),
        action_expert_variant=gemma.GemmaConfig(16, 2, 32, 2, 1, 16), action_dim=8, action_horizon=10,
        dtype="float32", query_chunk=None),
    "paper": pi05.Pi05Config(action_dim=32, action_horizon=10),  # openpi's pi05_libero
}
PROMPT_TOKENS = {"cpu": 32, "smoke": 32, "paper": 200}
# Resolution ladders (px -> the share of each camera's tokens the merge methods keep there by default): the
# merge ratio grows with the resolution, as in the paper (speed-ups 1.7x / 3.1x / 8.3x at 224 / 512 / 1024).
LADDERS = {"cpu": {32: 0.5, 64: 0.25, 128: 0.1}, "paper": {224: 0.5, 512: 0.25, 1024: 0.1}}
DEFAULT_KEEP = {res: keep for ladder in LADDERS.values() for res, keep in ladder.items()}
REPLAN_STEPS = 5  # openpi's LIBERO example executes 5 of the 10 predicted actions, then asks again


def merge_schedule(method: str | None, keep: float | None, config: pi05.Pi05Config,
                   layers=MERGE_LAYERS) -> MergeSchedule:
    """No merging (method None), or a method's reference schedule keeping `keep` of each camera's tokens
    after `layers` of the config's SigLIP (ToMe, which removes at most half a layer, in the layers after them
    as it needs)."""
    if method is None:
        return MergeSchedule()
    if keep is None:
        raise ValueError(f"method {method!r} needs a keep ratio")
    return method_schedule(method, config.grid, keep, layers, depth=config.vision_size.depth)


# -- train -------------------------------------------------------------------------------------------------------
def train_command(args: argparse.Namespace) -> int:
    try:
        data = Dataset(args.data)
    except DatasetError as e:
        raise SystemExit(f"--data: {e}")
    config = train_lib.TrainConfig(steps=args.steps, batch_size=args.batch_size, peak_lr=args.lr,
                                   warmup_steps=args.warmup, decay_lr=args.lr * 0.05,
                                   noise_samples=args.noise_samples, shift=args.shift, seed=args.seed,
                                   checkpoint_every=args.checkpoint_every, log_every=args.log_every)
    res = data.resolution
    if args.init:
        agent = agent_lib.load_agent(args.init, resolution=(res, res))
    else:
        model = args.model or "cpu"
        agent = train_lib.new_agent(MODELS[model], data, PROMPT_TOKENS[model], seed=args.seed,
                                    discrete_state=args.state_tokens)
    if args.method:
        agent = agent.with_config(schedule=merge_schedule(args.method, args.keep, agent.policy.config))
    print(f"training {args.out}: {len(data)} episodes at {res} px, {agent.policy.config.tokens_per_camera} tokens "
          "per camera, "
          f"{config.steps} steps of {config.batch_size}")
    train_lib.train(agent, data, config, args.out, init=os.path.normpath(args.init) if args.init else None,
                    snapshot_every=args.snapshot_every)
    print(f"agent: {pathlib.Path(args.out) / 'agent'}; curve: {pathlib.Path(args.out) / 'loss.png'}")
    return 0


# -- evaluate ----------------------------------------------------------------------------------------------------
def entries(agents: list[agent_lib.Agent], keeps: list[float], methods: list[str], ablation: bool,
            merge_trained: list[agent_lib.Agent]) -> list[closed_loop.Entry]:
    """What to evaluate: per agent (one per resolution) the baseline and each method keeping its `keep`;
    the ablation's "+queues" stage (ST-Merge's config without its prior) at the highest resolution;
    agents fine-tuned with merging under their own schedule."""
    out = []
    top = max(a.resolution for a in agents)
    for agent, keep in zip(agents, keeps):
        base = agent.with_config(schedule=MergeSchedule())
        out.append(closed_loop.Entry("baseline", base, "no merging"))
        for method in methods:
            schedule = merge_schedule(method, keep, base.policy.config)
            out.append(closed_loop.Entry(f"{method} {keep:.0%}", base.with_config(schedule=schedule), "no merging"))
        if ablation and agent.resolution == top:
            grid = base.policy.config.grid
            queues = dataclasses.replace(method_config("st-merge", grid), sigma=None, window=None)
            schedule = keep_ratio_schedule(grid, keep, queues, MERGE_LAYERS)
            out.append(closed_loop.Entry(f"+queues {keep:.0%}", base.with_config(schedule=schedule), "no merging"))
    for agent in merge_trained:
        label = describe_schedule(agent.policy.config)
        out.append(closed_loop.Entry(f"{label} (fine-tuned with it)", agent, label))
    return out


def describe_schedule(config: pi05.Pi05Config) -> str:
    """"st-merge 10%"-style name of a config's schedule: ST-Merge has a prior, ToMe splits the sequence, its
    lattice form alternates along rows only, the ablation's "+queues" partitions without a prior; the share is
    of each camera's tokens."""
    steps = config.schedule.steps
    if not steps:
        return "no merging"
    first = steps[0].config
    method = ("st-merge" if first.sigma is not None else "tome" if first.bipartite else
              "tome-lattice" if first.stride[1] == 1 else "+queues")
    return f"{method} {config.tokens_per_camera / (config.grid[1] * config.grid[2]):.0%}"


STAGES = (("baseline", "baseline"), ("tome", "ToMe only"), ("+queues", "+ queue partitioning"),
          ("st-merge", "+ spatio-temporal prior"))


def _pct(summary: dict) -> str:
    lo, hi = summary["ci95"]
    return f"{summary['rate']:.1%} ({lo:.0%}-{hi:.0%})"


def tables(result: dict) -> str:
    """The markdown tables of a results dict: LIBERO-style success and latency, the ablation, per task."""
    rows, suites = result["rows"], result["suites"]
    base = {r["resolution"]: r for r in rows if r["name"] == "baseline"}
    lines = ["| px | tokens/camera | method | weights | " + " | ".join(suites) + " | average (95% CI) | ms/call "
             "| speed-up | FLOPs |", "|---|---|---|---|" + "---|" * len(suites) + "---|---|---|---|"]
    for r in rows:
        b = base.get(r["resolution"], r)
        cells = [f"{r['suites'][s]['rate']:.1%}" if s in r["suites"] else "-" for s in suites]
        lines.append(f"| {r['resolution']} | {r['tokens_per_camera']} | {r['name']} | {r['trained']} | "
                     + " | ".join(cells) + f" | {_pct(r['suites']['all'])} | {r['latency_ms']:.1f} | "
                     f"{b['latency_ms'] / r['latency_ms']:.2f}x | {r['gflops'] / b['gflops']:.2f} |")
    top = max(base) if base else None
    ablation = {r["name"].split(" ")[0]: r for r in rows if r["resolution"] == top and "fine-tuned" not in r["name"]}
    if top is not None and "+queues" in ablation:
        b = base[top]
        lines += ["", f"Ablation at {top} px (weights trained without merging):", "",
                  "| stage | tokens/camera | average success (95% CI) | ms/call | speed-up |", "|---|---|---|---|---|"]
        for key, label in STAGES:
            if key in ablation:
                r = ablation[key]
                lines.append(f"| {label} | {r['tokens_per_camera']} | {_pct(r['suites']['all'])} | "
                             f"{r['latency_ms']:.1f} | {b['latency_ms'] / r['latency_ms']:.2f}x |")
        lines.append("| + positional correction | - | same as above: SigLIP has learned absolute position embeddings, "
                     "no RoPE to correct | | |")
    m = result["machine"]
    limit = f"at most {result['max_steps']} steps each" if result.get("max_steps") else "LIBERO's step limits"
    lines += ["", f"{result['episodes']} episodes per task ({limit}; {len(result['tasks'])} tasks: "
              f"{', '.join(f'{n} {s}' for s, n in result['task_counts'].items())}), {result.get('split', 'validation')} "
              f"seeds from {result.get('first_seed', closed_loop.SPLITS['validation'])} (the demonstrations use "
              f"0-{result['demo_seeds'] - 1}); {result['replan']} of "
              f"{result['horizon']} predicted actions executed per call; ms/call: median of {result['repeats']} "
              f"batch-1 calls ({result['num_steps']} flow steps) after compiling, the policies called in turn; "
              "FLOPs: the analytic model, relative to the baseline at the same resolution; merges in SigLIP layers "
              f"{list(MERGE_LAYERS)}. "
              f"Evaluation took {result['seconds'] / 60:.0f} min; jax {m['jax']} on {m['backend']} ({m['cpu']}), "
              f"{m['date']}."]
    return "\n".join(lines) + "\n"


def tuner_table(result: dict) -> str:
    """The tuner's closed-loop comparison (notebook 3's results file): each schedule's merges, cost, calibration
    scores, success and latency, the speed-up over its "baseline" row."""
    rows = result["rows"]
    base = next((r for r in rows if r["name"] == "baseline"), None)
    if base is None:
        raise ValueError(f"the rows need a 'baseline' row to give speed-ups, got {[r['name'] for r in rows]}")
    lines = ["| schedule | merges (layer: tokens removed) | tokens/camera | encoder FLOPs | fidelity | action change "
             "| success (95% CI) | ms/call | speed-up |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["suites"]["all"]
        merges = ", ".join(f"{layer}: {removed}" for layer, removed in r["steps"]) or "-"
        lines.append(f"| {r['name']} | {merges} | {r['tokens_per_camera']} | {r['encoder_flops']:.2f} | "
                     f"{r['fidelity']:.3f} | {r['action_error']:.3f} | {s['successes']}/{s['episodes']}, {_pct(s)} | "
                     f"{r['latency_ms']:.1f} | {base['latency_ms'] / r['latency_ms']:.2f}x |")
    return "\n".join(lines) + "\n"


def task_table(result: dict) -> str:
    """Success per task and evaluated policy."""
    rows = result["rows"]
    lines = ["| task | " + " | ".join(f"{r['name']} @{r['resolution']}" for r in rows) + " |",
             "|---|" + "---|" * len(rows)]
    for name in result["tasks"]:
        cells = [f"{r['tasks'][name]['successes']}/{r['tasks'][name]['episodes']}" for r in rows]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(result: dict, out: pathlib.Path, stem: str, readme: pathlib.Path | None, plot: pathlib.Path | None):
    """results JSON, markdown (tables and per-task success), the success-vs-latency plot, README blocks."""
    out.mkdir(parents=True, exist_ok=True)
    table = tables(result)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(table + "\n" + task_table(result))
    plot = plot or out / f"{stem}.png"
    plots.success_latency(result["rows"], plot, title="closed-loop success against policy latency")
    if readme is not None:
        replace_block(readme, "vla_libero", table)
    print(table)


def evaluate_command(args: argparse.Namespace) -> int:
    agents = [agent_lib.load_agent(a) for a in args.agents]
    merge_trained = [agent_lib.load_agent(a) for a in args.merge_trained]
    if args.keeps is None:
        off = [a.resolution for a in agents if a.resolution not in DEFAULT_KEEP]
        if off:
            raise SystemExit(f"agents at {off} px are on no ladder ({sorted(DEFAULT_KEEP)} px): give --keeps")
        keeps = [DEFAULT_KEEP[a.resolution] for a in agents]
    else:
        keeps = args.keeps if len(args.keeps) == len(agents) else args.keeps * len(agents)
    if len(keeps) != len(agents):
        raise SystemExit(f"--keeps needs one value, or one per agent ({len(agents)}), got {args.keeps}")
    resolutions = [a.resolution for a in agents]
    if len(set(resolutions)) != len(resolutions):
        raise SystemExit(f"--agents must have distinct resolutions, got {resolutions}")
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites]
    if args.tasks:
        tasks = tasks[:args.tasks]
    todo = entries(agents, keeps, args.methods, args.ablation, merge_trained)
    start = time.perf_counter()
    rows = closed_loop.evaluate(todo, tasks, args.episodes, args.replan, args.repeats, batch=args.batch,
                                max_steps=args.max_steps, split=args.split)
    first = agents[0]
    suites = list(dict.fromkeys(t.suite for t in tasks))
    result = {"rows": rows, "suites": suites, "tasks": [t.name for t in tasks],
              "task_counts": {s: sum(t.suite == s for t in tasks) for s in suites},
              "episodes": args.episodes, "split": args.split, "first_seed": closed_loop.SPLITS[args.split],
              "max_steps": args.max_steps, "replan": args.replan, "horizon": first.horizon,
              "repeats": args.repeats, "num_steps": first.num_steps, "demo_seeds": args.demo_seeds,
              "agents": [str(a) for a in args.agents],
              "merge_trained": [str(a) for a in args.merge_trained], "seconds": time.perf_counter() - start,
              "machine": machine_info()}
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


# what must agree between evaluate runs whose rows are shown in one table
SHARED_SETTINGS = ("suites", "tasks", "episodes", "max_steps", "replan", "horizon", "repeats", "num_steps",
                   "demo_seeds")
RESULT_KEYS = SHARED_SETTINGS + ("rows", "agents", "merge_trained", "seconds")


def read_results(path: str | pathlib.Path) -> dict:
    """An evaluate run's results JSON; ValueError naming the file if it is not one."""
    try:
        result = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e})") from None
    missing = [k for k in RESULT_KEYS if k not in result] if isinstance(result, dict) else list(RESULT_KEYS)
    if missing:
        raise ValueError(f"{path} is not an evaluate results file: it lacks {missing}")
    return result


def combine(results: list[dict]) -> dict:
    """One results dict from several evaluate runs of the same episodes (e.g. one run per resolution, each
    timing its baseline and methods side by side): rows concatenated, seconds summed."""
    first = results[0]
    for i, other in enumerate(results[1:], 1):
        differ = [k for k in (*SHARED_SETTINGS, "split") if other.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"results 0 and {i} were evaluated with different settings: {differ}")
    keys = [(r["name"], r["resolution"]) for result in results for r in result["rows"]]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ValueError(f"rows (name, px) found in more than one results file: {repeated}")
    return {**first, "rows": [r for result in results for r in result["rows"]],
            "agents": [a for result in results for a in result["agents"]],
            "merge_trained": [a for result in results for a in result["merge_trained"]],
            "seconds": sum(result["seconds"] for result in results)}


def tables_command(args: argparse.Namespace) -> int:
    try:
        result = combine([read_results(path) for path in args.results])
    except ValueError as e:
        raise SystemExit(f"--results: {e}")
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


# -- learning curve ----------------------------------------------------------------------------------------------
def curve_command(args: argparse.Namespace) -> int:
    """Each snapshot of a run on the same validation episodes, unmerged; a snapshot's result is kept beside it
    (`curve_<settings>.json`), so a rerun while training goes on evaluates only the new snapshots."""
    found = train_lib.snapshots(args.run_dir)
    if not found:
        raise SystemExit(f"--run: {args.run_dir} has no snapshots (train it with --snapshot-every)")
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    settings = {"suites": args.suites, "tasks": [t.name for t in tasks], "episodes": args.episodes,
                "max_steps": args.max_steps, "replan": args.replan, "split": "validation"}
    tag = "curve_" + hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12] + ".json"
    losses = {r["step"]: r["loss"] for r in train_lib.read_metrics(args.run_dir)}
    points = []
    for step, path in tqdm(found.items(), desc="curve", unit="snapshot"):
        cache = path / tag
        if not cache.is_file():
            agent = agent_lib.load_agent(path)
            (row,) = closed_loop.evaluate([closed_loop.Entry(f"step {step}", agent, "no merging")], tasks,
                                          args.episodes, args.replan, repeats=1, max_steps=args.max_steps,
                                          progress=False, split="validation")
            atomic_write(cache, json.dumps(row, indent=1).encode())
        row = json.loads(cache.read_text())
        logged = [s for s in losses if s <= step]
        points.append({"step": step, **row["suites"]["all"], "suites": row["suites"],
                       "loss": losses[max(logged)] if logged else None})
    result = {"run": os.path.normpath(args.run_dir), **settings, "first_seed": closed_loop.SPLITS["validation"],
              "points": points, "machine": machine_info()}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{args.stem}.json", json.dumps(result, indent=1).encode())
    plots.learning_curve(points, args.plot or out / f"{args.stem}.png", title=f"learning curve of {args.run_dir.name}")
    for p in points:
        print(f"step {p['step']:6d}: success {p['rate']:.1%} ({p['ci95'][0]:.0%}-{p['ci95'][1]:.0%}) of "
              f"{p['episodes']}, training loss {p['loss']}")
    return 0


# -- through openpi's client ----------------------------------------------------------------------------------
def client_episode(client, env, renderer, seed: int, replan: int, max_steps: int | None = None) -> dict:
    """One episode driven through openpi's `WebsocketClientPolicy`, as openpi's LIBERO example: ask for a chunk
    when the plan is empty, execute its first `replan` actions; until success or the step limit (the
    suite's, or `max_steps`). Returns success, length, round-trip ms."""
    state = env.reset(episode_keys(env.task.name, [seed])[0])
    plan, round_trip, server_ms = collections.deque(), [], []
    limit = env.max_steps if max_steps is None else min(max_steps, env.max_steps)
    while not bool(state.done[0]) and int(state.t[0]) < limit:
        if not plan:
            frames = renderer.render_state(state)
            (request,) = openpi_observation(frames, np.asarray(env.robot_state(state)), env.task.language)
            start = time.perf_counter()
            answer = client.infer(request)
            round_trip.append((time.perf_counter() - start) * 1e3)
            server_ms.append(answer["server_timing"]["infer_ms"])
            plan.extend(answer["actions"][:replan])
        state = env.step(state, jnp.asarray(plan.popleft())[None])
    return {"success": bool(state.success[0]), "length": int(state.t[0]), "round_trip_ms": round_trip,
            "server_infer_ms": server_ms}


def client_command(args: argparse.Namespace) -> int:
    from openpi_patch.serve import PolicyServer  # the serve extra, needed only here

    try:
        from openpi_client import websocket_client_policy
    except ImportError:
        raise SystemExit("the client run needs openpi's client: pip install --no-deps openpi-client") from None
    agent = agent_lib.load_agent(args.agent)
    if args.method:
        agent = agent.with_config(schedule=merge_schedule(args.method, args.keep, agent.policy.config))
    server = PolicyServer(agent_lib.AgentPolicy(agent), host="127.0.0.1", port=0)
    started = threading.Event()
    threading.Thread(target=server.serve_forever, args=(started,), daemon=True).start()
    if not started.wait(timeout=600):
        raise SystemExit("the policy server did not start within 10 min")
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    episodes, start, seeds = [], time.perf_counter(), closed_loop.split_seeds("validation", args.episodes)
    for task in tasks:
        env = Env(task)
        with Renderer(env.mj_model, agent.resolution) as renderer:
            if not episodes:
                inputs = closed_loop.first_inputs(env, renderer, seeds[0])
            for seed in seeds:
                out = client_episode(client, env, renderer, seed, args.replan, args.max_steps)
                episodes.append({"task": task.name, **out})
                print(f"{task.name} seed {seed}: success {out['success']}, {out['length']} steps")
    (in_process,) = closed_loop.latencies_ms([(agent, agent.observation(*inputs))], args.repeats)
    trips = [ms for e in episodes for ms in e["round_trip_ms"][1:]]  # the first call of a connection warms up
    served = [ms for e in episodes for ms in e["server_infer_ms"][1:]]
    result = {"agent": str(args.agent), "schedule": describe_schedule(agent.policy.config),
              "resolution": agent.resolution, "episodes": episodes, "replan": args.replan,
              "max_steps": args.max_steps,
              "successes": sum(e["success"] for e in episodes), "count": len(episodes),
              "round_trip_ms": statistics.median(trips), "server_infer_ms": statistics.median(served),
              "in_process_ms": in_process, "seconds": time.perf_counter() - start, "machine": machine_info()}
    cut = f"episodes cut at {args.max_steps} steps, " if args.max_steps else ""
    table = ("| policy | px | episodes | success | in-process ms/call | server infer ms | client round trip ms |\n"
             "|---|---|---|---|---|---|---|\n"
             f"| {result['schedule']} | {agent.resolution} | {result['count']} | "
             f"{result['successes']}/{result['count']} | {in_process:.1f} | {result['server_infer_ms']:.1f} | "
             f"{result['round_trip_ms']:.1f} |\n\n"
             f"openpi-client's `WebsocketClientPolicy` against `openpi_patch.serve` on localhost, batch 1, {cut}"
             f"{args.replan} actions executed per call; medians over {len(trips)} calls (each connection's first left "
             f"out); in-process: median of {args.repeats} calls of the same agent. Took {result['seconds']:.0f} s.\n")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{args.stem}.md").write_text(table)
    if args.readme:
        replace_block(args.readme, "vla_client", table)
    print(table)
    return 0


def _positive(name):
    def parse(text):
        value = int(text)
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be >= 1, got {value}")
        return value
    return parse


def _fraction(text):
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"a keep ratio must be in (0, 1], got {value}")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.vla", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train an agent on a demonstration dataset (resumes a killed run)")
    t.add_argument("--data", required=True, help="dataset folder (eval.demos)")
    t.add_argument("--out", required=True, help="run directory (created, or resumed)")
    t.add_argument("--model", choices=sorted(MODELS), help="model size for a new agent (default cpu; not with --init)")
    t.add_argument("--init", help="agent directory to start from (fine-tuning; its resolution is resampled)")
    t.add_argument("--state-tokens", action="store_true",
                   help="a new agent reads the state as 256 bins in its prompt (pi0.5's default; openpi's "
                        "pi05_libero, and the default here, leave it out)")
    t.add_argument("--method", choices=METHODS, help="train with this merge method on (needs --keep)")
    t.add_argument("--keep", type=_fraction, help="share of each camera's tokens kept by --method")
    t.add_argument("--steps", type=_positive("--steps"), default=5000)
    t.add_argument("--batch-size", type=_positive("--batch-size"), default=32)
    t.add_argument("--lr", type=float, default=3e-4, help="peak learning rate")
    t.add_argument("--warmup", type=int, default=300, help="warm-up steps")
    t.add_argument("--noise-samples", type=_positive("--noise-samples"), default=1,
                   help="flow-matching (noise, time) pairs per example, sharing one prefix pass (1: openpi's)")
    t.add_argument("--shift", type=float, default=train_lib.TrainConfig.shift,
                   help="largest random shift of the non-wrist cameras, as a share of the resolution (0: none)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--checkpoint-every", type=_positive("--checkpoint-every"), default=500)
    t.add_argument("--log-every", type=_positive("--log-every"), default=20)
    t.add_argument("--snapshot-every", type=_positive("--snapshot-every"),
                   help="also keep the agent every N steps (a multiple of --checkpoint-every) in snapshots/, for "
                        "a learning curve (`curve`)")
    t.add_argument("--smoke", action="store_true", help="the smoke model for 12 steps (CI)")
    t.set_defaults(run=train_command)

    e = sub.add_parser("evaluate", help="closed-loop success and latency: baseline, ToMe, ST-Merge per resolution")
    e.add_argument("--agents", nargs="+", default=[], help="agent directories, one per resolution")
    e.add_argument("--keeps", type=_fraction, nargs="+",
                   help="share of each camera's tokens the merge methods keep: one, or one per agent "
                        "(default: the ladder's, LADDERS)")
    e.add_argument("--methods", nargs="*", choices=METHODS, default=list(METHODS))
    e.add_argument("--ablation", action="store_true", help="add the ablation's +queues stage at the top resolution")
    e.add_argument("--merge-trained", nargs="*", default=[], help="agents fine-tuned with merging (own schedule)")
    e.add_argument("--suites", nargs="+", choices=scenes.COVERED_SUITES, default=["libero_spatial", "libero_object"])
    e.add_argument("--tasks", type=_positive("--tasks"), help="only the first N covered tasks of the suites")
    e.add_argument("--episodes", type=_positive("--episodes"), default=20, help="episodes per task")
    e.add_argument("--split", choices=sorted(closed_loop.SPLITS), default="validation",
                   help="seed range: validation (choose recipes and schedules on it) or test (measure a reported "
                        "table once, with what validation chose); default validation")
    e.add_argument("--batch", type=_positive("--batch"), help="episodes simulated at once (default: all of a task's)")
    e.add_argument("--max-steps", type=_positive("--max-steps"),
                   help="end episodes after this many steps (default: the suite's limit, 220 / 280 / 300)")
    e.add_argument("--replan", type=_positive("--replan"), default=REPLAN_STEPS, help="actions executed per call")
    e.add_argument("--repeats", type=_positive("--repeats"), default=20, help="timed batch-1 calls per policy")
    e.add_argument("--demo-seeds", type=_positive("--demo-seeds"), default=50,
                   help="episodes per task in the training data (for the table's note)")
    e.add_argument("--out", default="results", help="folder for the results JSON, markdown and plot")
    e.add_argument("--stem", default="vla", help="results file names")
    e.add_argument("--plot", type=pathlib.Path, help="where to save the success-vs-latency plot")
    e.add_argument("--readme", type=pathlib.Path, help="README whose vla_libero block to refresh")
    e.add_argument("--smoke", action="store_true", help="one task, two episodes, three timed calls (CI)")
    e.set_defaults(run=evaluate_command)

    c = sub.add_parser("client", help="episodes through the websocket server with openpi's real client")
    c.add_argument("--agent", required=True, help="agent directory")
    c.add_argument("--method", choices=METHODS, help="serve it with this merge method (needs --keep)")
    c.add_argument("--keep", type=_fraction)
    c.add_argument("--suites", nargs="+", choices=scenes.COVERED_SUITES, default=["libero_spatial"])
    c.add_argument("--tasks", type=_positive("--tasks"), default=1, help="the first N covered tasks")
    c.add_argument("--episodes", type=_positive("--episodes"), default=5, help="episodes per task")
    c.add_argument("--replan", type=_positive("--replan"), default=REPLAN_STEPS)
    c.add_argument("--max-steps", type=_positive("--max-steps"), help="end episodes after this many steps")
    c.add_argument("--repeats", type=_positive("--repeats"), default=20, help="timed in-process calls")
    c.add_argument("--out", default="results")
    c.add_argument("--stem", default="vla_client")
    c.add_argument("--readme", type=pathlib.Path, help="README whose vla_client block to refresh")
    c.set_defaults(run=client_command)

    lc = sub.add_parser("curve", help="a training run's learning curve: closed-loop success of its snapshots")
    lc.add_argument("--run", dest="run_dir", required=True, type=pathlib.Path,
                    help="run directory trained with --snapshot-every")
    lc.add_argument("--suites", nargs="+", choices=scenes.COVERED_SUITES, default=["libero_spatial", "libero_object"])
    lc.add_argument("--tasks", type=_positive("--tasks"), help="only the first N covered tasks of the suites")
    lc.add_argument("--episodes", type=_positive("--episodes"), default=5, help="episodes per task")
    lc.add_argument("--max-steps", type=_positive("--max-steps"), help="end episodes after this many steps")
    lc.add_argument("--replan", type=_positive("--replan"), default=REPLAN_STEPS)
    lc.add_argument("--out", default="results")
    lc.add_argument("--stem", default="curve")
    lc.add_argument("--plot", type=pathlib.Path, help="where to save the picture")
    lc.set_defaults(run=curve_command)

    r = sub.add_parser("tables", help="the tables and the plot again, from results files")
    r.add_argument("--results", required=True, nargs="+",
                   help="results JSON written by evaluate; several (e.g. one per resolution) make one table")
    r.add_argument("--out", default="results")
    r.add_argument("--stem", default="vla")
    r.add_argument("--plot", type=pathlib.Path)
    r.add_argument("--readme", type=pathlib.Path)
    r.set_defaults(run=tables_command)
    return p


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)

    def agent_dirs(flag, paths):
        for path in paths:
            if not (pathlib.Path(path) / "agent.json").is_file():
                p.error(f"{flag} {path} is not an agent directory (no agent.json)")

    if args.command in ("train", "client") and (args.method is None) != (args.keep is None):
        p.error("--method and --keep go together")
    if args.command == "train":
        if args.smoke:
            args.model = args.model or (None if args.init else "smoke")
            args.steps, args.batch_size, args.warmup, args.checkpoint_every, args.log_every = 12, 8, 2, 6, 3
        if args.init and (args.model or args.state_tokens):
            p.error("--model and --state-tokens set up a new agent; with --init they are the initial agent's")
        agent_dirs("--init", [args.init] if args.init else [])
        if not 0 <= args.warmup < args.steps or not args.lr > 0:
            p.error(f"need 0 <= --warmup < --steps and --lr > 0, got {args.warmup}, {args.steps}, {args.lr}")
        if not 0 <= args.shift < 0.5:
            p.error(f"--shift must be in [0, 0.5), got {args.shift}")
    if args.command == "evaluate":
        if args.smoke:
            args.tasks, args.episodes, args.repeats, args.max_steps, args.stem = 1, 2, 3, 20, "vla_smoke"
        if not args.agents:
            p.error("evaluate needs --agents")
        agent_dirs("--agents", args.agents)
        agent_dirs("--merge-trained", args.merge_trained)
    if args.command == "client":
        agent_dirs("--agent", [args.agent])
    if args.command == "curve" and not args.run_dir.is_dir():
        p.error(f"--run {args.run_dir} is not a directory")
    if args.command == "tables":
        for path in args.results:
            if not pathlib.Path(path).is_file():
                p.error(f"--results {path} does not exist")
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
