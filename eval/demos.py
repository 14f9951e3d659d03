"""Expert demonstrations for the covered tasks, written as a dataset (`eval.dataset`).

    python -m eval.demos --suite libero_spatial --episodes 50 --resolution 128 --out data/demos

Episodes run batched and jitted (`--batch` at a time), each from its own seed (the task's name
and the episode number), and are rendered afterwards from their recorded positions. Running the
command again on the same folder adds only the episodes that are missing. `--smoke`: one task,
two episodes at 64 px.

    python -m eval.demos --rerender data/demos32 --resolution 128 --out data/demos128

draws the same episodes again at another resolution from their recorded positions (no simulation).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

import eval  # noqa: F401  (XLA flags, headless GL)
from eval import dataset, experts, render, scenes
from eval.env import CONTROL_HZ, Env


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


def rerender(source: dataset.Dataset, writer: dataset.DatasetWriter) -> int:
    """Add every episode of `source` that `writer` lacks, its frames drawn at the writer's resolution."""
    tasks = {t["name"]: t for t in source.meta["tasks"]}
    todo = [i for i, e in enumerate(source.episodes) if not writer.has(e["task"], e["seed"])]
    renderers: dict[str, render.Renderer] = {}
    try:
        for i in tqdm(todo, desc=f"rerender at {writer.meta['resolution']} px", unit="ep"):
            entry, episode = source.episodes[i], dict(source.episode(i))
            task = tasks[entry["task"]]
            if task["name"] not in renderers:
                scene = scenes.build_scene(scenes.get_task(task["suite"], task["name"]))
                renderers[task["name"]] = render.Renderer(scene.mj_model, writer.meta["resolution"])
            episode.update(renderers[task["name"]].render(episode["qpos"], episode["mocap_pos"], episode["mocap_quat"]))
            writer.add(task["suite"], task["name"], task["language"], entry["seed"], episode)
    finally:
        for r in renderers.values():
            r.close()
    return len(todo)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=scenes.COVERED_SUITES, default="libero_spatial")
    p.add_argument("--tasks", nargs="*", default=None, help="task names or indices in the suite (default: all covered)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task")
    p.add_argument("--resolution", type=int, default=128, help="camera resolution in px")
    p.add_argument("--batch", type=int, default=16, help="episodes simulated at once")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's action noise")
    p.add_argument("--out", default="data/demos", help="dataset folder (created, or extended)")
    p.add_argument("--smoke", action="store_true", help="one task, two episodes at 64 px")
    p.add_argument("--rerender", help="dataset folder whose episodes to draw again at --resolution")
    args = p.parse_args(argv)
    if args.smoke:
        args.tasks, args.episodes, args.resolution, args.batch = ["0"], 2, 64, 2
    if args.episodes < 1 or args.batch < 1:
        p.error(f"--episodes and --batch must be >= 1, got {args.episodes} and {args.batch}")
    if not render.MIN_RESOLUTION <= args.resolution <= render.MAX_RESOLUTION:
        p.error(f"--resolution must be in [{render.MIN_RESOLUTION}, {render.MAX_RESOLUTION}], got {args.resolution}")
    try:
        args.task_list = [scenes.get_task(args.suite, t) for t in args.tasks] if args.tasks else \
            [t for t in scenes.covered_tasks() if t.suite == args.suite]
    except ValueError as e:
        p.error(str(e))
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    writer = dataset.DatasetWriter(args.out, args.resolution, render.CAMERAS, CONTROL_HZ)
    if args.rerender:
        added = rerender(dataset.Dataset(args.rerender, successful_only=False), writer)
        print(f"dataset: {args.out} ({added} episodes added, {len(writer.meta['episodes'])} in all)")
        return 0
    wanted = [(t, [s for s in range(args.episodes) if not writer.has(t.name, s)]) for t in args.task_list]
    total = sum(len(s) for _, s in wanted)
    successes = {}
    with tqdm(total=total, desc=f"{args.suite} demos", unit="ep") as bar:
        for task, seeds in wanted:
            for seed, episode in demonstrations(task, seeds, args.batch, args.resolution, args.noise):
                writer.add(task.suite, task.name, task.language, seed, episode)
                successes.setdefault(task.name, []).append(bool(episode["success"]))
                bar.set_postfix(task=task.name[:30], success=f"{np.mean(successes[task.name]):.2f}")
                bar.update()
    for name, s in successes.items():
        print(f"{name}: {sum(s)}/{len(s)} successful")
    print(f"dataset: {args.out} ({len(writer.meta['episodes'])} episodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
