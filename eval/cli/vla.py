"""Train pi0.5-style agents on the scenes' demonstrations and evaluate them closed-loop, with and without merging.

    stmerge-vla train --data data/demos32 --out runs/base32                      # from scratch
    stmerge-vla train --data data/demos128 --init runs/base32/agent --out runs/ft128 --steps 600
    stmerge-vla train ... --method st-merge --keep 0.1                            # fine-tune with merging on
    stmerge-vla train ... --every-budget 0.1 0.25 0.5                             # one policy for every budget
    stmerge-vla evaluate --agents runs/base32/agent runs/ft64/agent runs/ft128/agent --readme docs/closed_loop.md
    stmerge-vla tables --results results/vla.json --readme docs/closed_loop.md           # tables from a results file
    stmerge-vla rank --probe results/probe128.json --results results/vla128.json  # offline score against success
    stmerge-vla tables --results results/vla32.json results/vla64.json ...       # runs split by resolution
    stmerge-vla train --smoke ... ; stmerge-vla evaluate --smoke ...     # tiny, for CI

Model sizes, ladders and merge layers: `stmerge_eval.presets`.
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import dataclasses
import hashlib
import json
import os
import pathlib
import sys
import time

from tqdm import tqdm

from stmerge_eval.arguments import keep_ratio, merged_share, nonnegative_int, positive_float, positive_int
from stmerge_eval.cli import devices
from stmerge_eval.data.dataset import Dataset, DatasetError
from stmerge_eval.files import atomic_write
from stmerge_eval.loops import closed_loop, object_keys, probe
from stmerge_eval.loops.client import run_client
from stmerge_eval.policy import agent as agent_lib
from stmerge_eval.policy import train as train_lib
from stmerge_eval.presets import (
    DEFAULT_KEEP,
    MERGE_LAYERS,
    MODELS,
    PROMPT_TOKENS,
    REPLAN_STEPS,
    SPLITS,
    apply_smoke,
    merge_schedule,
)
from stmerge_eval.report import plots
from stmerge_eval.report.files import replace_block
from stmerge_eval.report.results import ClosedLoopResults, combine
from stmerge_eval.report.tables import (
    client_table,
    curve_table,
    describe_schedule,
    ends_table,
    recipe_table,
    tables,
    task_table,
)
from stmerge_eval.report.timing import machine_info
from stmerge_eval.sim import scenes
from stmerge_jax.flops import constant_r_schedule
from stmerge_jax.schedule import METHODS, MergeSchedule, keep_ratio_schedule, method_config, tome_config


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
    schedules = every_budget(agent, args.every_budget, args.every_budget_layers) if args.every_budget else ()
    print(f"training {args.out}: {len(data)} episodes at {res} px, {agent.policy.config.tokens_per_camera} tokens "
          "per camera, "
          f"{config.steps} steps of {config.batch_size}")
    try:
        train_lib.train(agent, data, config, args.out, init=os.path.normpath(args.init) if args.init else None,
                        snapshot_every=args.snapshot_every, devices=args.devices, schedules=schedules,
                        key_objective=args.key_objective)
    except ValueError as e:
        raise SystemExit(f"stmerge-vla train: {e}")
    print(f"agent: {pathlib.Path(args.out) / 'agent'}; curve: {pathlib.Path(args.out) / 'loss.png'}")
    return 0


def every_budget(agent: agent_lib.Agent, keeps, starts) -> list[MergeSchedule]:
    """No merging, and each method keeping each share in the SigLIP layers (start, start + 1, ...) for each start."""
    depth, span = agent.policy.config.vision_size.depth, len(MERGE_LAYERS)
    if max(starts) + span > depth:
        raise SystemExit(f"--every-budget-layers: merging in {span} layers from {max(starts)} needs more than the "
                         f"agent's {depth} SigLIP layers (starts up to {depth - span})")
    return [MergeSchedule()] + [merge_schedule(method, keep, agent.policy.config, range(start, start + span))
                                for method in METHODS for keep in keeps for start in sorted(set(starts))]


# -- evaluate ----------------------------------------------------------------------------------------------------
def entries(agents: list[agent_lib.Agent], keeps: list[list[float]], methods: list[str], ablation: bool,
            merge_trained: list[agent_lib.Agent], size_bias: bool = False, starts: list[int] | None = None,
            raster_output: bool = False, weights: list[str] | None = None) -> list[closed_loop.Entry]:
    """What to evaluate: per agent (one per resolution) the baseline and each method at each of its `keeps`,
    merging in the `len(MERGE_LAYERS)` SigLIP layers from each of `starts` (named "... @a-b" where that is not
    the default; `probe` names its rows the same way); with `size_bias`, each method again with proportional
    attention in the language model; with `raster_output`, again with the merged tokens in their centroids'
    raster order; at each keep ToMe with its own schedule at ST-Merge's policy FLOPs (with both methods) and, at
    the highest resolution with `ablation`, the "+queues" stage (ST-Merge's config without its prior); agents
    fine-tuned with merging under their own schedule. `weights` says how each agent was trained (default "no
    merging"; `train.weights_label`)."""
    starts = starts or [MERGE_LAYERS[0]]
    weights = weights or ["no merging"] * len(agents)
    out = []
    top = max(a.resolution for a in agents)
    for agent, agent_keeps, trained in zip(agents, keeps, weights):
        base = agent.with_config(schedule=MergeSchedule())
        out.append(closed_loop.Entry("baseline", base, trained))
        for keep in agent_keeps:
            for start in starts:
                layers = range(start, start + len(MERGE_LAYERS))
                where = "" if start == MERGE_LAYERS[0] else f" @{start}-{layers[-1]}"
                for method in methods:
                    schedule = merge_schedule(method, keep, base.policy.config, layers)
                    name = f"{method} {keep:.0%}{where}"
                    out.append(closed_loop.Entry(name, base.with_config(schedule=schedule), trained))
                    if size_bias:
                        out.append(closed_loop.Entry(f"{name} + LM size bias",
                                                     base.with_config(schedule=schedule, size_bias=True), trained))
                    if raster_output:
                        ordered = dataclasses.replace(schedule, raster_output=True)
                        out.append(closed_loop.Entry(f"{name} in raster order", base.with_config(schedule=ordered),
                                                     trained))
            if {"tome", "st-merge"} <= set(methods):  # the ToMe a user tries first: r in every layer, ST-Merge's FLOPs
                r, own = own_tome_schedule(base, keep)
                out.append(closed_loop.Entry(f"tome own r={r}", base.with_config(schedule=own), trained))
            if ablation and agent.resolution == top:
                grid = base.policy.config.grid
                queues = dataclasses.replace(method_config("st-merge", grid), sigma=None, window=None)
                schedule = keep_ratio_schedule(grid, keep, queues, MERGE_LAYERS)
                out.append(closed_loop.Entry(f"+queues {keep:.0%}", base.with_config(schedule=schedule), trained))
    for agent in merge_trained:
        label = describe_schedule(agent.policy.config)
        out.append(closed_loop.Entry(f"{label} (fine-tuned with it)", agent, label))
    return out


def own_tome_schedule(agent: agent_lib.Agent, keep: float) -> tuple[int, MergeSchedule]:
    """ToMe's `model.r` in every SigLIP layer, the r whose policy FLOPs come closest to ST-Merge's keeping `keep`."""
    config = agent.policy.config

    def cost(schedule):
        return dataclasses.replace(config, schedule=schedule).flops(agent.num_steps)["total"]

    return constant_r_schedule(config.grid, range(config.vision_size.depth),
                               cost(merge_schedule("st-merge", keep, config)), tome_config(), cost)


def markdown(table: str, result: ClosedLoopResults) -> bytes:
    """A results file's markdown: its main table, how the episodes ended, success per task."""
    return "\n".join(t for t in (table, ends_table(result), task_table(result)) if t).encode()


def write_outputs(result: ClosedLoopResults, out: pathlib.Path, stem: str, readme: pathlib.Path | None,
                  plot: pathlib.Path | None):
    """results JSON, markdown (`markdown`), the success-vs-latency plot, the docs page's block."""
    table = tables(result)
    result.write(out / f"{stem}.json")
    atomic_write(out / f"{stem}.md", markdown(table, result))
    plot = plot or out / f"{stem}.png"
    plots.success_latency(result.rows, plot, title="closed-loop success against policy latency")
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
        keeps = [[DEFAULT_KEEP[a.resolution]] for a in agents]
    else:
        keeps = [list(dict.fromkeys(args.keeps))] * len(agents)
    depth = min(a.policy.config.vision_size.depth for a in agents)
    if max(args.layers) + len(MERGE_LAYERS) > depth:
        raise SystemExit(f"--layers: merging in {len(MERGE_LAYERS)} layers from {max(args.layers)} needs more than "
                         f"the agents' {depth} SigLIP layers (first layers up to {depth - len(MERGE_LAYERS)})")
    resolutions = [a.resolution for a in agents]
    if len(set(resolutions)) != len(resolutions):
        raise SystemExit(f"--agents must have distinct resolutions, got {resolutions}")
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites]
    if args.tasks:
        tasks = tasks[:args.tasks]
    start = time.perf_counter()
    progress = pathlib.Path(args.out) / f"{args.stem}.progress.json"  # a killed run, started again, resumes
    try:
        todo = entries(agents, keeps, args.methods, args.ablation, merge_trained, args.size_bias,
                       list(dict.fromkeys(args.layers)), args.raster_output,
                       [train_lib.weights_label(a) for a in args.agents])
        rows = closed_loop.evaluate(todo, tasks, args.episodes, args.replan, args.repeats, batch=args.batch,
                                    max_steps=args.max_steps, split=args.split, devices=args.devices,
                                    resume=progress)
    except ValueError as e:
        raise SystemExit(f"evaluate: {e}")
    result = results_record(rows, tasks, args, agents[0], args.agents, args.merge_trained, time.perf_counter() - start)
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    progress.unlink()
    return 0


def results_record(rows, tasks, args: argparse.Namespace, agent: agent_lib.Agent, agents, merge_trained,
                   seconds: float) -> ClosedLoopResults:
    """An evaluation's rows with the settings they were measured under (`evaluate`'s and `compare`'s arguments;
    `agent`: the first of `agents`, the directories evaluated)."""
    suites = list(dict.fromkeys(t.suite for t in tasks))
    return ClosedLoopResults(
        rows=tuple(rows), suites=tuple(suites), tasks=tuple(t.name for t in tasks),
        task_counts={s: sum(t.suite == s for t in tasks) for s in suites}, episodes=args.episodes,
        split=args.split, first_seed=SPLITS[args.split], max_steps=args.max_steps, replan=args.replan,
        horizon=agent.horizon, repeats=args.repeats, num_steps=agent.num_steps, demo_seeds=args.demo_seeds,
        agents=tuple(str(a) for a in agents), merge_trained=tuple(str(a) for a in merge_trained),
        seconds=seconds, machine=machine_info())


# -- recipes side by side ----------------------------------------------------------------------------------------
def compare_command(args: argparse.Namespace) -> int:
    """Agents (training recipes) unmerged on the same episodes, each paired with the first one."""
    names = args.names or [os.path.normpath(a) for a in args.agents]
    if len(names) != len(args.agents) or len(set(names)) != len(names):
        raise SystemExit(f"--names: one distinct name per agent ({len(args.agents)}), got {names}")
    try:
        agents = [agent_lib.load_agent(a) for a in args.agents]
    except (OSError, ValueError) as e:
        raise SystemExit(f"--agents: {e}")
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    start = time.perf_counter()
    progress = pathlib.Path(args.out) / f"{args.stem}.progress.json"
    todo = [closed_loop.Entry(name, agent.with_config(schedule=MergeSchedule()), os.path.normpath(path))
            for name, agent, path in zip(names, agents, args.agents)]
    try:
        rows = closed_loop.evaluate(todo, tasks, args.episodes, args.replan, args.repeats, batch=args.batch,
                                    max_steps=args.max_steps, split=args.split, resume=progress)
    except ValueError as e:
        raise SystemExit(f"compare: {e}")
    result = results_record(rows, tasks, args, agents[0], args.agents, [], time.perf_counter() - start)
    out = pathlib.Path(args.out)
    result.write(out / f"{args.stem}.json")
    table = recipe_table(result)
    atomic_write(out / f"{args.stem}.md", markdown(table, result))
    if args.readme:
        replace_block(args.readme, args.stem, table)
    progress.unlink()
    print(table)
    return 0


def tables_command(args: argparse.Namespace) -> int:
    try:
        result = combine([ClosedLoopResults.read(path) for path in args.results])
    except ValueError as e:
        raise SystemExit(f"--results: {e}")
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


# -- learning curve ----------------------------------------------------------------------------------------------
LOSS_WINDOW = 1000  # the training steps whose logged losses a curve point averages


def curve_command(args: argparse.Namespace) -> int:
    """Each snapshot of a run on the same validation episodes, unmerged. A snapshot's result is kept in the run's
    `curve/<settings>/<step>.json`, so a rerun while training goes on evaluates only the new snapshots, and a point
    stays when its snapshot's weights are gone (deleted, or a run carried to another machine without them); a
    snapshot's finished tasks are kept there too until it is done, so a killed evaluation resumes task by task."""
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    settings = {"suites": args.suites, "tasks": [t.name for t in tasks], "episodes": args.episodes,
                "max_steps": args.max_steps, "replan": args.replan, "split": "validation"}
    tag = "curve_" + hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    results = args.run_dir / "curve" / tag
    found = train_lib.snapshots(args.run_dir)
    measured = {int(p.stem) for p in results.glob("[0-9]" * 7 + ".json")}
    steps = sorted(set(found) | measured)
    if not steps:
        raise SystemExit(f"--run: {args.run_dir} has no snapshots (train it with --snapshot-every)")
    if args.every:
        steps = [step for step in steps if step % args.every == 0]
        if not steps:
            raise SystemExit(f"--every {args.every}: no snapshot of {args.run_dir} is at a multiple of it "
                             f"(its steps: {sorted(set(found) | measured)})")
    if args.measured_only:
        steps = [step for step in steps if step in measured]
        if not steps:
            raise SystemExit(f"--measured-only: no snapshot of {args.run_dir} is measured with these settings yet")
    losses = {r["step"]: r["loss"] for r in train_lib.read_metrics(args.run_dir)}
    points = []
    for step in tqdm(steps, desc="curve", unit="snapshot"):
        cache = results / f"{step:07d}.json"
        if not cache.is_file():
            agent = agent_lib.load_agent(found[step])
            progress = cache.with_suffix(".progress.json")  # a snapshot's evaluation killed midway resumes from it
            (row,) = closed_loop.evaluate([closed_loop.Entry(f"step {step}", agent, "no merging")], tasks,
                                          args.episodes, args.replan, repeats=1, max_steps=args.max_steps,
                                          split="validation", resume=progress)
            atomic_write(cache, json.dumps(dataclasses.asdict(row), indent=1).encode())
            progress.unlink()
        row = json.loads(cache.read_text())
        # One logged batch's loss moves by half its value between logs: the mean of those of the last LOSS_WINDOW steps.
        logged = [loss for s, loss in losses.items() if step - LOSS_WINDOW < s <= step]
        points.append({"step": step, **row["suites"]["all"], "suites": row["suites"],
                       "loss": sum(logged) / len(logged) if logged else None, "loss_window": LOSS_WINDOW,
                       "row": row})  # each episode's outcome and end (`results.Row.from_dict`), to pair with other runs
    result = {"run": os.path.normpath(args.run_dir), **settings, "first_seed": SPLITS["validation"],
              "points": points, "machine": machine_info()}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{args.stem}.json", json.dumps(result, indent=1).encode())
    table = curve_table(result)
    atomic_write(out / f"{args.stem}.md", table.encode())
    plots.learning_curve(points, args.plot or out / f"{args.stem}.png", title=f"learning curve of {args.run_dir.name}")
    print(table)
    return 0


# -- offline probe -------------------------------------------------------------------------------------------
def probe_command(args: argparse.Namespace) -> int:
    agent = agent_lib.load_agent(args.agent)
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    depth, span = agent.policy.config.vision_size.depth, len(MERGE_LAYERS)
    if max(args.layers) + span > depth:
        raise SystemExit(f"--layers: merging in {span} layers from {max(args.layers)} needs more than the agent's "
                         f"{depth} SigLIP layers (first layers up to {depth - span})")
    try:
        schedules = {f"{method} {keep:.0%}" + (f" @{start}-{start + span - 1}" if args.layers != [MERGE_LAYERS[0]]
                                               else ""):
                     merge_schedule(method, keep, agent.policy.config, range(start, start + span))
                     for start in args.layers for method in args.methods for keep in args.keeps}
    except ValueError as e:  # a keep the method cannot reach in these layers
        raise SystemExit(f"--keeps / --layers: {e}")
    result = probe.action_change(agent, schedules, probe.observations(agent, tasks, args.episodes), tuple(args.variants))
    result = {"agent": str(args.agent), "tasks": [t.name for t in tasks], "episodes": args.episodes,
              "split": "validation", "first_seed": SPLITS["validation"], **result, "machine": machine_info()}
    return write_offline(result, probe.table(result), args)


def write_offline(result: dict, text: str, args: argparse.Namespace) -> int:
    """An offline measurement's results file and table (<out>/<stem>.json, .md; the --readme block), printed."""
    out = pathlib.Path(args.out)
    atomic_write(out / f"{args.stem}.json", json.dumps(result, indent=1).encode())
    atomic_write(out / f"{args.stem}.md", text.encode())
    if args.readme:
        replace_block(args.readme, args.stem, text)
    print(text)
    return 0


def rank_command(args: argparse.Namespace) -> int:
    try:
        offline = json.loads(args.probe.read_text())
        record = combine([ClosedLoopResults.read(path) for path in args.results])
    except (OSError, ValueError) as e:
        raise SystemExit(f"rank: {e}")
    if not isinstance(offline, dict) or not isinstance(offline.get("rows"), list):
        raise SystemExit(f"--probe: {args.probe} is not a probe results file (no 'rows')")
    resolutions = sorted({r.resolution for r in record.rows})
    if args.resolution is None and len(resolutions) > 1:
        raise SystemExit(f"--resolution: the results hold rows at {resolutions} px; say which")
    px = args.resolution or resolutions[0]
    rows = [r for r in record.rows if r.resolution == px]
    if not rows:
        raise SystemExit(f"--resolution {px}: the results have rows at {resolutions} px only")
    try:
        result = probe.agreement(offline, rows, args.variant)
    except ValueError as e:
        raise SystemExit(f"rank: {e}")
    result = {"probe": str(args.probe), "results": [str(p) for p in args.results], "resolution": px, **result,
              "machine": machine_info()}
    return write_offline(result, probe.agreement_table(result), args)


def keys_command(args: argparse.Namespace) -> int:
    agents = [agent_lib.load_agent(a) for a in args.agents]
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    measured = [{"agent": str(path), "resolution": agent.resolution, **object_keys.measure(agent, tasks, args.episodes)}
                for path, agent in zip(args.agents, agents)]
    result = {"agents": measured, "tasks": [t.name for t in tasks], "episodes": args.episodes, "split": "validation",
              "first_seed": SPLITS["validation"], "machine": machine_info()}
    return write_offline(result, object_keys.table(result), args)


# -- through openpi's client ----------------------------------------------------------------------------------
def client_command(args: argparse.Namespace) -> int:
    try:
        from openpi_client import websocket_client_policy  # noqa: F401  (checked here, used by run_client)
    except ImportError:
        raise SystemExit("the client run needs openpi's client: pip install --no-deps openpi-client") from None
    agent = agent_lib.load_agent(args.agent)
    if args.method:
        agent = agent.with_config(schedule=merge_schedule(args.method, args.keep, agent.policy.config))
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites][:args.tasks]
    result = run_client(agent, tasks, closed_loop.split_seeds("validation", args.episodes), args.replan,
                        args.max_steps, args.repeats)
    result = {"agent": str(args.agent), "schedule": describe_schedule(agent.policy.config), **result,
              "machine": machine_info()}
    table = client_table(result)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{args.stem}.json", json.dumps(result, indent=1).encode())
    atomic_write(out / f"{args.stem}.md", table.encode())
    if args.readme:
        replace_block(args.readme, "vla_client", table)
    print(table)
    return 0


def episode_arguments(p: argparse.ArgumentParser, repeats: int) -> None:
    """How `evaluate` and `compare` run their episodes: the seed range, the batch, the step limit, the replanning,
    the timed calls."""
    p.add_argument("--split", choices=sorted(SPLITS), default="validation",
                   help="seed range: validation (choose recipes and schedules on it) or test (measure a reported "
                        "table once, with what validation chose); default validation")
    p.add_argument("--batch", type=positive_int, help="episodes simulated at once (default: all of a task's)")
    p.add_argument("--max-steps", type=positive_int,
                   help="end episodes after this many steps (default: the suite's limit, 220 / 280 / 300 / 520)")
    p.add_argument("--replan", type=positive_int, default=REPLAN_STEPS, help="actions executed per call")
    p.add_argument("--repeats", type=positive_int, default=repeats, help="timed batch-1 calls per policy")
    p.add_argument("--demo-seeds", type=positive_int, default=50,
                   help="episodes per task in the training data (for the table's note)")


def task_arguments(p: argparse.ArgumentParser, episodes: int, what: str) -> None:
    """--suites, --tasks and --episodes: which covered tasks, and how many episodes of each."""
    p.add_argument("--suites", nargs="+", choices=scenes.COVERED_SUITES, default=["libero_spatial", "libero_object"])
    p.add_argument("--tasks", type=positive_int, help="only the first N covered tasks of the suites")
    p.add_argument("--episodes", type=positive_int, default=episodes, help=what)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stmerge-vla", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train an agent on a demonstration dataset (resumes a killed run)")
    t.add_argument("--data", required=True, nargs="+", metavar="FOLDER",
                   help="dataset folder (stmerge_eval.data.demos), or several read as one (e.g. the demonstrations "
                        "and the expert's takeovers from an agent: stmerge-demos --dagger)")
    t.add_argument("--out", required=True, help="run directory (created, or resumed)")
    t.add_argument("--model", choices=sorted(MODELS), help="model size for a new agent (default cpu; not with --init)")
    t.add_argument("--init", help="agent directory to start from (fine-tuning; its resolution is resampled)")
    t.add_argument("--state-tokens", action="store_true",
                   help="a new agent reads the state as 256 bins in its prompt (pi0.5's default; openpi's "
                        "pi05_libero, and the default here, leave it out)")
    t.add_argument("--method", choices=METHODS, help="train with this merge method on (needs --keep)")
    t.add_argument("--keep", type=keep_ratio, help="share of each camera's tokens kept by --method")
    t.add_argument("--every-budget", type=merged_share, nargs="+", metavar="KEEP",
                   help="one set of weights for every budget: each batch trains unmerged, or with ToMe or ST-Merge "
                        "keeping one of these shares, drawn at random (not with --method)")
    t.add_argument("--every-budget-layers", type=nonnegative_int, nargs="+", default=[MERGE_LAYERS[0]], metavar="L",
                   help=f"with --every-budget: the first of the {len(MERGE_LAYERS)} SigLIP layers each draw merges in, "
                        "one of these (default %(default)s)")
    t.add_argument("--key-objective", type=positive_float, default=0.0, metavar="WEIGHT",
                   help="add this weight of a loss that makes the keys of the layers that merge group patches by "
                        "the thing they show (policy.key_objective; needs data with --segments-patch)")
    t.add_argument("--steps", type=positive_int, default=5000)
    t.add_argument("--batch-size", type=positive_int, default=32)
    t.add_argument("--lr", type=positive_float, default=3e-4, help="peak learning rate")
    t.add_argument("--warmup", type=nonnegative_int, default=300, help="warm-up steps")
    t.add_argument("--noise-samples", type=positive_int, default=1,
                   help="flow-matching (noise, time) pairs per example, sharing one prefix pass (1: openpi's)")
    t.add_argument("--shift", type=float, default=train_lib.TrainConfig.shift,
                   help="largest random shift of the non-wrist cameras, as a share of the resolution (0: none)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--checkpoint-every", type=positive_int, default=500)
    t.add_argument("--log-every", type=positive_int, default=20)
    t.add_argument("--snapshot-every", type=positive_int,
                   help="also keep the agent every N steps (a multiple of --checkpoint-every) in snapshots/, for "
                        "a learning curve (`curve`)")
    devices.add_arguments(t, hosts=True)
    t.add_argument("--smoke", action="store_true", help="the smoke model for 12 steps (CI)")
    t.set_defaults(run=train_command)

    e = sub.add_parser("evaluate", help="closed-loop success and latency: baseline, ToMe, ST-Merge per resolution")
    e.add_argument("--agents", nargs="+", default=[], help="agent directories, one per resolution")
    e.add_argument("--keeps", type=keep_ratio, nargs="+",
                   help="shares of each camera's tokens the merge methods keep, each agent at each "
                        "(default: the ladder's for the agent's resolution, LADDERS)")
    e.add_argument("--layers", type=nonnegative_int, nargs="+", default=[MERGE_LAYERS[0]], metavar="L",
                   help=f"the first of the {len(MERGE_LAYERS)} SigLIP layers each method merges in, each of these "
                        "(default %(default)s; rows at others are named '... @L-M', as `probe` names them)")
    e.add_argument("--raster-output", action="store_true",
                   help="each method again with its merged tokens leaving SigLIP in their centroids' raster order")
    e.add_argument("--methods", nargs="*", choices=METHODS, default=list(METHODS))
    e.add_argument("--ablation", action="store_true", help="add the ablation's +queues stage at the top resolution")
    e.add_argument("--size-bias", action="store_true",
                   help="add each method again with proportional attention in the language model (Pi05Config.size_bias)")
    e.add_argument("--merge-trained", nargs="*", default=[], help="agents fine-tuned with merging (own schedule)")
    task_arguments(e, episodes=20, what="episodes per task")
    episode_arguments(e, repeats=20)
    e.add_argument("--out", default="results", help="folder for the results JSON, markdown and plot (and, while it "
                   "runs, <stem>.progress.json: a killed evaluation started again resumes from it)")
    e.add_argument("--stem", default="vla", help="results file names")
    e.add_argument("--plot", type=pathlib.Path, help="where to save the success-vs-latency plot")
    e.add_argument("--readme", type=pathlib.Path, help="markdown page whose vla_libero block to refresh (docs/closed_loop.md)")
    devices.add_arguments(e, hosts=False)
    e.add_argument("--smoke", action="store_true", help="one task, two episodes, three timed calls (CI)")
    e.set_defaults(run=evaluate_command)

    cm = sub.add_parser("compare", help="training recipes side by side: agents unmerged on the same episodes, paired")
    cm.add_argument("--agents", required=True, nargs="+", help="agent directories; the first is the reference")
    cm.add_argument("--names", nargs="+", help="a name for each agent in the table (default: its directory)")
    task_arguments(cm, episodes=5, what="episodes per task")
    episode_arguments(cm, repeats=5)
    cm.add_argument("--out", default="results", help="folder for the results JSON and markdown (and, while it runs, "
                    "<stem>.progress.json: a killed comparison started again resumes from it)")
    cm.add_argument("--stem", default="compare", help="results file names")
    cm.add_argument("--readme", type=pathlib.Path, help="markdown page whose <stem> block to refresh")
    cm.set_defaults(run=compare_command)

    c = sub.add_parser("client", help="episodes through the websocket server with openpi's real client")
    c.add_argument("--agent", required=True, help="agent directory")
    c.add_argument("--method", choices=METHODS, help="serve it with this merge method (needs --keep)")
    c.add_argument("--keep", type=keep_ratio)
    c.add_argument("--suites", nargs="+", choices=scenes.COVERED_SUITES, default=["libero_spatial"])
    c.add_argument("--tasks", type=positive_int, default=1, help="the first N covered tasks")
    c.add_argument("--episodes", type=positive_int, default=5, help="episodes per task")
    c.add_argument("--replan", type=positive_int, default=REPLAN_STEPS)
    c.add_argument("--max-steps", type=positive_int, help="end episodes after this many steps")
    c.add_argument("--repeats", type=positive_int, default=20, help="timed in-process calls")
    c.add_argument("--out", default="results")
    c.add_argument("--stem", default="vla_client")
    c.add_argument("--readme", type=pathlib.Path, help="markdown page whose vla_client block to refresh (docs/closed_loop.md)")
    c.set_defaults(run=client_command)

    lc = sub.add_parser("curve", help="a training run's learning curve: closed-loop success of its snapshots")
    lc.add_argument("--run", dest="run_dir", required=True, type=pathlib.Path,
                    help="run directory trained with --snapshot-every")
    task_arguments(lc, episodes=5, what="episodes per task")
    lc.add_argument("--max-steps", type=positive_int, help="end episodes after this many steps")
    lc.add_argument("--every", type=positive_int, help="only the snapshots at multiples of this many steps "
                    "(default: every one)")
    lc.add_argument("--measured-only", action="store_true",
                    help="evaluate nothing: the table and picture of the snapshots measured so far (while a curve runs)")
    lc.add_argument("--replan", type=positive_int, default=REPLAN_STEPS)
    lc.add_argument("--out", default="results")
    lc.add_argument("--stem", default="curve")
    lc.add_argument("--plot", type=pathlib.Path, help="where to save the picture")
    lc.set_defaults(run=curve_command)

    pr = sub.add_parser("probe", help="offline: how much each schedule changes the actions, encoder's and LM's shares")
    pr.add_argument("--agent", required=True, help="agent directory")
    pr.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    pr.add_argument("--keeps", type=keep_ratio, nargs="+", default=[0.5, 0.25, 0.1],
                    help="shares of each camera's tokens kept")
    pr.add_argument("--layers", type=nonnegative_int, nargs="+", default=[MERGE_LAYERS[0]], metavar="L",
                    help=f"the first of the {len(MERGE_LAYERS)} SigLIP layers each schedule merges in, one grid row "
                         "per value (default %(default)s)")
    pr.add_argument("--variants", nargs="+", choices=list(probe.VARIANTS), default=list(probe.VARIANTS),
                    help="which prefixes and fixes to score each schedule with (default: all)")
    task_arguments(pr, episodes=2, what="first-step observations per task")
    pr.add_argument("--out", default="results")
    pr.add_argument("--stem", default="probe")
    pr.add_argument("--readme", type=pathlib.Path, help="markdown page whose <stem> block to refresh")
    pr.set_defaults(run=probe_command)

    k = sub.add_parser("keys", help="offline: do SigLIP's keys group patches by object (the simulator's segmentation)")
    k.add_argument("--agents", required=True, nargs="+", help="agent directories")
    task_arguments(k, episodes=5, what="first-step observations per task")
    k.add_argument("--out", default="results")
    k.add_argument("--stem", default="object_keys")
    k.add_argument("--readme", type=pathlib.Path, help="markdown page whose <stem> block to refresh")
    k.set_defaults(run=keys_command)

    a = sub.add_parser("rank", help="offline against closed loop: does the probe rank schedules as success does?")
    a.add_argument("--probe", required=True, type=pathlib.Path, help="results JSON written by probe")
    a.add_argument("--results", required=True, nargs="+", type=pathlib.Path,
                   help="results JSON written by evaluate for the same agent (rows matched by name)")
    a.add_argument("--resolution", type=positive_int, help="the closed-loop rows of this resolution (needed when "
                                                           "the results hold several)")
    a.add_argument("--variant", default="merged", choices=list(probe.VARIANTS), help="the probe's score to rank by")
    a.add_argument("--out", default="results")
    a.add_argument("--stem", default="rank")
    a.add_argument("--readme", type=pathlib.Path, help="markdown page whose <stem> block to refresh")
    a.set_defaults(run=rank_command)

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
    if args.command == "train" and args.method and args.every_budget:
        p.error("--every-budget draws its own schedules: not with --method")
    if args.command == "train":
        if args.smoke:
            args.model = args.model or (None if args.init else "smoke")
            apply_smoke(args, "vla train")
        if args.init and (args.model or args.state_tokens):
            p.error("--model and --state-tokens set up a new agent; with --init they are the initial agent's")
        agent_dirs("--init", [args.init] if args.init else [])
        if not 0 <= args.warmup < args.steps or not args.lr > 0:
            p.error(f"need 0 <= --warmup < --steps and --lr > 0, got {args.warmup}, {args.steps}, {args.lr}")
        if not 0 <= args.shift < 0.5:
            p.error(f"--shift must be in [0, 0.5), got {args.shift}")
        devices.start(p, args, args.batch_size)
    if args.command == "evaluate":
        if args.smoke:
            apply_smoke(args, "vla evaluate")
        if not args.agents:
            p.error("evaluate needs --agents")
        agent_dirs("--agents", args.agents)
        agent_dirs("--merge-trained", args.merge_trained)
        devices.start(p, args, args.batch or args.episodes)
    if args.command in ("client", "probe"):
        agent_dirs("--agent", [args.agent])
    if args.command == "keys":
        agent_dirs("--agents", args.agents)
    if args.command == "curve" and not args.run_dir.is_dir():
        p.error(f"--run {args.run_dir} is not a directory")
    if args.command == "tables":
        for path in args.results:
            if not pathlib.Path(path).is_file():
                p.error(f"--results {path} does not exist")
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
