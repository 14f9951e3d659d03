"""Expert demonstrations for the covered tasks, written as a dataset (`stmerge_eval.data.dataset`).

Episodes run batched and jitted, each from its own seed (the task's name and the episode number),
and are rendered afterwards from their recorded positions; recording into an existing folder adds
only the episodes it lacks. `rerender` draws a dataset's episodes again at another resolution from
their recorded positions (no simulation). The command: `stmerge_eval.cli.demos`.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from stmerge_eval.data import dataset
from stmerge_eval.presets import SPLITS
from stmerge_eval.sim import experts, render, scenes, segments
from stmerge_eval.sim.env import Env, release_compiled


def demonstrations(task, seeds: list[int], batch: int, resolution: int, noise: float):
    """Yield (seed, episode arrays) for each seed: expert rollouts, then both cameras rendered
    from the recorded positions up to the episode's end."""
    env = Env(task)
    with render.Renderer(env.mj_model, resolution) as renderer:
        for chunk, final, traj in experts.run_episodes(env, seeds, batch, noise):
            for i, seed in enumerate(chunk):
                n = int(final.t[i])
                positions = {k: traj[k][:n, i] for k in ("qpos", "mocap_pos", "mocap_quat")}
                frames = renderer.render(positions["qpos"], positions["mocap_pos"], positions["mocap_quat"])
                yield seed, {**frames, **positions, "state": traj["robot_state"][:n, i],
                             "actions": traj["actions"][:n, i], "labels": traj["labels"][:n, i],
                             "success": np.asarray(final.success[i])}


def rerender(source: dataset.Dataset, writer: dataset.DatasetWriter, task_names: set[str] | None = None,
             seeds: range | None = None) -> int:
    """Add every episode of `source` that `writer` lacks, its frames drawn at the writer's resolution (and, where
    the writer keeps segments, what each patch shows: `sim.segments`); only the tasks of `task_names` and the
    seeds in `seeds` where given (None: all). Returns how many were added."""
    tasks = {t["name"]: t for t in source.meta["tasks"]}
    if task_names is not None and not task_names & set(tasks):
        raise ValueError(f"{source.root} holds none of the tasks asked for ({len(task_names)}, e.g. "
                         f"{sorted(task_names)[0]!r}); it has {sorted(tasks)}")
    todo = [i for i, e in enumerate(source.episodes) if (task_names is None or e["task"] in task_names)
            and (seeds is None or e["seed"] in seeds) and not writer.has(e["task"], e["seed"])]
    renderers: dict[str, render.Renderer] = {}
    patch = writer.meta.get("segments_patch")
    try:
        for i in tqdm(todo, desc=f"rerender at {writer.meta['resolution']} px", unit="ep"):
            entry, episode = source.episodes[i], dict(source.episode(i))
            task = tasks[entry["task"]]
            if task["name"] not in renderers:
                scene = scenes.build_scene(scenes.get_task(task["suite"], task["name"]))
                renderers[task["name"]] = render.Renderer(scene.mj_model, writer.meta["resolution"])
            renderer, positions = renderers[task["name"]], (episode["qpos"], episode["mocap_pos"], episode["mocap_quat"])
            episode.update(renderer.render(*positions))
            if patch:
                robot = segments.robot_bodies(renderer.model)
                for camera, bodies in renderer.bodies(*positions).items():
                    side = bodies.shape[1] // patch
                    labels = segments.patch_labels(bodies, patch, robot)
                    episode[f"{camera}_things"] = labels.reshape(len(bodies), side, side).astype(np.int16)
            writer.add(task["suite"], task["name"], task["language"], entry["seed"], episode,
                       {k: v for k, v in entry.items() if k not in dataset.ENTRY})
    finally:
        for r in renderers.values():
            r.close()
    return len(todo)


def record(tasks, episodes: int, writer: dataset.DatasetWriter, batch: int, noise: float,
           desc: str = "demos", first_seed: int = 0, driven=None) -> dict[str, list[bool]]:
    """Add seeds first_seed..first_seed+episodes-1 of each task that `writer` lacks; returns each task's successes.

    driven(task, seeds): where the episodes come from instead of the expert alone (e.g. the expert taking over from
    an agent, `loops.dagger.policy_demonstrations`), yielding (seed, episode as `demonstrations` gives it, more
    fields of its manifest entry); a seed it yields nothing for is not recorded."""
    if first_seed + episodes > SPLITS["validation"]:
        raise ValueError(f"seeds {first_seed}..{first_seed + episodes - 1} reach the evaluation's seeds (from "
                         f"{SPLITS['validation']}): demonstrations must stay below them")
    seeds = range(first_seed, first_seed + episodes)
    wanted = [(t, [s for s in seeds if not writer.has(t.name, s)]) for t in tasks]
    successes: dict[str, list[bool]] = {}
    with tqdm(total=sum(len(s) for _, s in wanted), desc=desc, unit="ep") as bar:
        for task, seeds in wanted:
            made = driven(task, seeds) if driven else (
                (seed, episode, None) for seed, episode in demonstrations(task, seeds, batch, writer.meta["resolution"],
                                                                          noise))
            for seed, episode, provenance in made:
                writer.add(task.suite, task.name, task.language, seed, episode, provenance)
                successes.setdefault(task.name, []).append(bool(episode["success"]))
                bar.set_postfix(task=task.name[:30], success=f"{np.mean(successes[task.name]):.2f}")
                bar.update()
            release_compiled()
    return successes
