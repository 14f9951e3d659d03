"""Closed-loop evaluation of an agent in the scenes: many episodes at once, replanning as openpi's LIBERO example.

Each call of the policy sees both cameras (rendered at the agent's resolution) and the robot state of
every live environment, predicts a chunk of `horizon` actions, and the first `replan` of them are
executed (openpi's `pi05_libero`: 10 predicted, 5 executed). The environments step jitted and
batched; the frames are drawn on the host between calls (`stmerge_eval.sim.render`). A batch ends when every
episode in it has succeeded or reached its suite's step limit.

Episodes are reproducible and independent of their batch companions: episode `seed` of a task is
placed from the task's name and its seed (`experts.episode_keys`, the demonstrations' scheme), and
the policy's noise of each call comes from the episode's own key. The evaluation's seeds come in two
disjoint ranges, both clear of the demonstrations' (0, 1, 2, ...): `SPLITS["validation"]`, to choose
recipes, schedules and checkpoints on, and `SPLITS["test"]`, to measure a reported table once with
what validation chose. Every row of one evaluation runs the same seeds, and so the same noise.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.parallel import DataParallel
from stmerge_eval.policy.agent import Agent
from stmerge_eval.presets import SPLITS
from stmerge_eval.report.files import Progress
from stmerge_eval.report.results import MOVED_M, Row, TaskResult, summarise
from stmerge_eval.report.timing import time_interleaved
from stmerge_eval.sim.bddl import Task
from stmerge_eval.sim.env import Env, release_compiled
from stmerge_eval.sim.experts import episode_keys
from stmerge_eval.sim.render import Renderer

# First seed of each evaluation range; a range holds at most SPLIT_SIZE episodes per task.
SPLIT_SIZE = 100_000


def split_seeds(split: str, episodes: int) -> list[int]:
    """The first `episodes` seeds of an evaluation range ("validation" or "test")."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: use one of {sorted(SPLITS)}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= SPLIT_SIZE:
        raise ValueError(f"episodes must be an int in [1, {SPLIT_SIZE}], got {episodes!r}")
    return list(range(SPLITS[split], SPLITS[split] + episodes))


def policy_noise(agent: Agent, keys: jax.Array, call: int) -> jax.Array:
    """Flow-matching noise [B, H, action_dim] of one call, each environment's from its own key."""
    c = agent.policy.config
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, call), (c.action_horizon, c.action_dim)))(keys)


def episode_ends(success: np.ndarray, target_lifted: np.ndarray | None, target_moved: np.ndarray | None,
                 other_moved: np.ndarray) -> list[str]:
    """How each of B episodes ended (one of `report.results.ENDS`): success; else whether a target of the goal's
    On / In predicates was lifted (`target_lifted` [B]), or left its place otherwise (`target_moved` [B]; both None
    where the goal has no such predicate: then the fixture's part was not moved as asked), else whether another
    object did (`other_moved` [B]), else nothing moved."""
    ends = []
    for b, ok in enumerate(success):
        if ok:
            ends.append("success")
        elif target_moved is None:
            ends.append("fixture not done")
        elif target_lifted[b]:
            ends.append("target lifted, not placed")
        elif target_moved[b]:
            ends.append("target moved, not lifted")
        else:
            ends.append("other object moved" if other_moved[b] else "nothing moved")
    return ends


def run_episodes(agent: Agent, env: Env, renderer: Renderer, seeds: list[int], replan: int,
                 max_steps: int | None = None, parallel: DataParallel | None = None) -> dict:
    """Episodes of the given seeds, all in one batch, each until success or the suite's step limit (or
    `max_steps`, if smaller: a shorter budget for quick checks).

    parallel: the policy's calls split over its devices (the agent's parameters replicated on them, see
    `replicated`); the simulation and the cameras stay on this host's first device, as they do without it.

    Returns per-episode success [B], length [B], final robot state [B, 8] and how it ended (`episode_ends`;
    every object's travel and rise are read after each step); the policy calls' count
    and wall milliseconds each (batched); the executed action entries of live episodes and how many
    of them were clipped; the invalid actions (none, as the agent clips)."""
    if renderer.resolution != agent.resolution:
        raise ValueError(f"the renderer draws {renderer.resolution} px but the agent sees {agent.resolution} px")
    if not 1 <= replan <= agent.horizon:
        raise ValueError(f"replan must be in [1, {agent.horizon}] (the agent's horizon), got {replan}")
    limit = env.max_steps if max_steps is None else max_steps
    if not 1 <= limit <= env.max_steps:
        raise ValueError(f"max_steps must be in [1, {env.max_steps}] (the suite's limit), got {max_steps}")
    parallel = parallel or DataParallel()
    parallel.check_batch(len(seeds), "number of episodes in a batch")
    reset_keys, run_keys = episode_keys(env.task.name, seeds)
    state = env.reset(reset_keys)
    objects = list(env.scene.dynamic)
    targets = {p[1] for p in env.task.goal if p[0] in ("On", "In")}
    ids = np.array([env.body[name] for name in objects], np.int32)
    start_pos = state.data.xpos[:, ids]
    # [B, objects] the farthest each object has been from its start, the highest above it; kept on the device
    travel, rise = jnp.zeros(start_pos.shape[:2]), jnp.zeros(start_pos.shape[:2])
    prompts = [env.task.language] * len(seeds)
    call_ms, clipped, executed, call = [], 0, 0, 0
    while not bool(np.all(state.done)) and call * replan < limit:
        frames = renderer.render_state(state)
        obs = agent.observation(frames, np.asarray(env.robot_state(state)), prompts)
        obs, noise = parallel.split((obs, policy_noise(agent, run_keys, call)))
        start = time.perf_counter()
        chunk = parallel.fetch(jax.block_until_ready(agent.sample(run_keys[0], obs, noise=noise)))
        call_ms.append((time.perf_counter() - start) * 1e3)
        actions, was_clipped = agent.actions(chunk)
        live, n = ~np.asarray(state.done), min(replan, limit - call * replan)
        clipped += int(was_clipped[live, :n].sum())
        executed += int(live.sum()) * n * was_clipped.shape[-1]
        for k in range(n):
            state = env.step(state, jnp.asarray(actions[:, k]))
            offset = state.data.xpos[:, ids] - start_pos
            travel, rise = jnp.maximum(travel, jnp.linalg.norm(offset, axis=-1)), jnp.maximum(rise, offset[..., 2])
        call += 1
    robot_state = np.asarray(env.robot_state(state))
    state = jax.device_get(state)  # success counts only what happened within the limit
    travel, rise = np.asarray(travel), np.asarray(rise)
    moved = travel >= MOVED_M
    is_target = np.array([name in targets for name in objects], bool)
    lifted = (rise[:, is_target] >= MOVED_M).any(-1) if targets else None
    ends = episode_ends(np.asarray(state.success), lifted, moved[:, is_target].any(-1) if targets else None,
                        moved[:, ~is_target].any(-1))
    return {"success": np.asarray(state.success), "length": np.asarray(state.t), "robot_state": robot_state,
            "ends": ends,
            "calls": call, "call_ms": call_ms, "clipped": clipped, "action_entries": executed,
            "invalid_actions": int(np.sum(state.invalid_actions))}


@dataclasses.dataclass(frozen=True)
class Entry:
    """One evaluated policy: an agent under its merge schedule, and how to name it in the tables."""

    name: str  # e.g. "baseline", "tome 10%", "+queues 10%"
    agent: Agent
    trained: str  # how its weights were trained, e.g. "no merging" or "st-merge 10%"


def weights_digest(params) -> str:
    """A digest of parameter values: a progress file is taken only for the very weights it was made with."""
    digest = hashlib.sha1()
    for leaf in jax.tree.leaves(jax.device_get(params)):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    return digest.hexdigest()


def first_inputs(env: Env, renderer: Renderer, seed: int) -> tuple[dict, np.ndarray, list[str]]:
    """(frames, robot state [1, 8], [prompt]) of an episode's first step: a real observation to time a policy on."""
    state = env.reset(episode_keys(env.task.name, [seed])[0])
    return renderer.render_state(state), np.asarray(env.robot_state(state)), [env.task.language]


def replicated(agent: Agent, parallel: DataParallel) -> Agent:
    """The agent with its parameters on every device of `parallel`, for calls on batches split over them."""
    return dataclasses.replace(agent, params=parallel.replicate(agent.params))


def latencies_ms(calls: list[tuple[Agent, object]], repeats: int) -> list[float]:
    """Batch-1 milliseconds per policy call of each (agent, observation), timed interleaved."""
    rng = jax.random.key(0)
    return time_interleaved([lambda a=a, o=o: a.sample(rng, o) for a, o in calls], repeats)


def task_run(agent: Agent, env: Env, renderer: Renderer, seeds: list[int], batch: int, replan: int,
             max_steps: int | None, parallel: DataParallel) -> dict:
    """All of one task's episodes for one agent, `batch` at a time: successes and the calls' counts (plain JSON)."""
    start = time.perf_counter()
    done = {"successes": 0, "outcomes": [], "ends": [], "calls": 0, "clipped": 0, "action_entries": 0,
            "invalid_actions": 0, "call_ms": []}
    for b in range(0, len(seeds), batch):
        out = run_episodes(agent, env, renderer, seeds[b:b + batch], replan, max_steps, parallel)
        done["successes"] += int(out["success"].sum())
        done["outcomes"] += [int(s) for s in out["success"]]
        for k in ("ends", "calls", "clipped", "action_entries", "invalid_actions", "call_ms"):
            done[k] += out[k]
    return {**done, "seconds": time.perf_counter() - start}


def evaluate(entries: list[Entry], tasks: list[Task], episodes: int, replan: int, repeats: int,
             batch: int | None = None, max_steps: int | None = None, progress: bool = True,
             split: str = "validation", devices: int = 1, resume: pathlib.Path | None = None) -> list[Row]:
    """Every entry on `episodes` episodes of every task (the first seeds of `split`), `batch` at a time
    (default: all of a task's episodes at once); then each entry's latency at batch 1, all entries timed in
    this run, interleaved. Returns one row per entry (`report.tables` makes the tables).

    devices: the policy's calls split over the first `devices` of this host's devices (every batch a
    multiple of them); the same episodes and noise as on one device. The latency is timed on one device.
    resume: a progress file (`Progress`): the runs it holds are taken from it, each new one is added to it.
    """
    if not entries or not tasks or episodes < 1 or repeats < 1:
        raise ValueError(f"need entries, tasks, episodes >= 1 and repeats >= 1; got {len(entries)}, {len(tasks)}, "
                         f"{episodes}, {repeats}")
    if jax.process_count() > 1:
        raise ValueError("evaluate runs on one host: give each host its own share of the tasks and combine the "
                         "results files (`stmerge-vla tables --results ...`)")
    parallel = DataParallel(devices)
    seeds = split_seeds(split, episodes)
    names = [e.name for e in entries]
    if len(set(zip(names, (e.agent.resolution for e in entries)))) != len(entries):
        raise ValueError(f"entry names must be distinct per resolution, got {names}")
    for entry in entries:  # before any episode: a task the policy cannot read would fail mid-run
        unknown = {t.name: entry.agent.tokenizer.unknown_words(t.language) for t in tasks}
        unread = {name: w for name, w in unknown.items() if w}
        if unread:
            raise ValueError(f"entry {entry.name!r}: the agent's vocabulary lacks words of {len(unread)} of the "
                             f"{len(tasks)} tasks' instructions: {unread} (evaluate it on the suites it was trained on)")
    batch = batch or episodes
    for size in sorted({len(seeds[b:b + batch]) for b in range(0, episodes, batch)}):
        parallel.check_batch(size, "number of episodes in a batch (--batch, or --episodes without it)")
    placed = [replicated(e.agent, parallel) for e in entries]
    key = {"entries": [[e.name, e.agent.resolution, e.trained, e.agent.policy.config.schedule.to_dict(),
                        weights_digest(e.agent.params) if resume is not None else None] for e in entries],
           "tasks": [t.name for t in tasks], "episodes": episodes, "replan": replan, "max_steps": max_steps,
           "split": split}
    progress_file = Progress(resume, key) if resume is not None else None
    results = [{"tasks": {}, "seconds": 0.0, "calls": 0, "call_ms": [], "clipped": 0, "action_entries": 0,
                "invalid_actions": 0} for _ in entries]
    samples = {}  # resolution -> one real observation (the first task's first frame), for the latency timing
    bar = tqdm(total=len(tasks) * len(entries), desc="evaluate", unit="run", disable=not progress)
    with bar:
        for task in tasks:
            env = Env(task)
            for res in sorted({e.agent.resolution for e in entries}):
                with Renderer(env.mj_model, res) as renderer:
                    for entry, agent, result in zip(entries, placed, results):
                        if entry.agent.resolution != res:
                            continue
                        run = f"{entry.name}@{res}|{task.name}"
                        done = progress_file.done.get(run) if progress_file else None
                        if done is None or "outcomes" not in done:  # runs recorded before outcomes were kept: again
                            done = task_run(agent, env, renderer, seeds, batch, replan, max_steps, parallel)
                            if progress_file:
                                progress_file.record(run, done)
                        for k in ("calls", "clipped", "action_entries", "invalid_actions", "call_ms", "seconds"):
                            result[k] += done[k]
                        result["tasks"][task.name] = TaskResult(task.suite, done["successes"], episodes,
                                                                     tuple(done["outcomes"]),
                                                                     tuple(done.get("ends", ())))
                        bar.set_postfix(entry=f"{entry.name}@{res}", success=f"{done['successes'] / episodes:.2f}")
                        bar.update()
                    if res not in samples:
                        samples[res] = first_inputs(env, renderer, seeds[0])
            release_compiled()
    calls = [(e.agent, e.agent.observation(*samples[e.agent.resolution])) for e in entries]
    rows = []
    for entry, result, ms in zip(entries, results, latencies_ms(calls, repeats)):
        agent, c = entry.agent, entry.agent.policy.config
        rows.append(Row(
            name=entry.name, trained=entry.trained, resolution=agent.resolution,
            tokens_per_camera=c.tokens_per_camera, schedule=c.schedule.to_dict(),
            gflops=c.flops(agent.num_steps)["total"] / 1e9, latency_ms=ms,
            loop_ms_per_call=float(np.median(result["call_ms"])), calls=result["calls"],
            seconds=result["seconds"], clipped_share=result["clipped"] / max(result["action_entries"], 1),
            invalid_actions=result["invalid_actions"], tasks=result["tasks"], suites=summarise(result["tasks"])))
    return rows
