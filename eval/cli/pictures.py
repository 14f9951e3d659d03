"""Pictures of the scenes: every covered task through both cameras, and an expert episode.

    stmerge-pictures --out docs           # docs/scenes.png, docs/expert_episode.png
    stmerge-pictures --suite libero_goal --task put_the_bowl_on_the_plate --frames 10
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import pathlib

import jax
import numpy as np

from stmerge_eval.report import plots
from stmerge_eval.sim import experts, render, scenes
from stmerge_eval.sim.env import Env


def initial_views(task, resolution: int, seed: int = 0) -> np.ndarray:
    """Agent view and wrist view of a task's first state, side by side, uint8 [R, 2R, 3]."""
    env = Env(task)
    with render.Renderer(env.mj_model, resolution) as renderer:
        frames = renderer.render_state(env.reset_seed(seed, 1))
    return np.concatenate([frames["agentview"][0], frames["wrist"][0]], 1)


def task_grid(path, resolution: int = 128, columns: int = 5) -> None:
    """Every covered task's first state, both cameras, captioned with suite and instruction."""
    panels = []
    for task in scenes.covered_tasks():
        caption = f"{task.suite.removeprefix('libero_')}: {task.language}"
        panels.append((caption if len(caption) < 60 else caption[:57] + "...", initial_views(task, resolution)))
    plots.panels(panels, path, title="Covered LIBERO tasks (agent view | wrist view)", columns=columns, size=3.6)


def episode_sheet(path, suite: str, task_name: str, frames: int = 8, resolution: int = 160, seed: int = 0) -> bool:
    """Frames at equal intervals of one expert episode, agent view over wrist view; returns success."""
    env = Env(scenes.get_task(suite, task_name))
    final, traj = env.rollout(experts.Expert(env), env.reset_seed(seed, 1), jax.random.split(jax.random.key(seed), 1))
    n = int(final.t[0])
    steps = np.linspace(0, n - 1, frames).round().astype(int)
    with render.Renderer(env.mj_model, resolution) as renderer:
        shots = renderer.render(*(np.asarray(traj[k])[steps, 0] for k in ("qpos", "mocap_pos", "mocap_quat")))
    panels = [(f"step {s}", np.concatenate([shots["agentview"][i], shots["wrist"][i]], 0)) for i, s in enumerate(steps)]
    success = bool(final.success[0])
    plots.panels(panels, path, title=f"Expert: {env.task.language} ({'success' if success else 'failure'} "
                                            f"at step {n})", size=2.2)
    return success


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-pictures", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs")
    p.add_argument("--suite", default="libero_spatial", choices=scenes.COVERED_SUITES)
    p.add_argument("--task", default="0", help="task name or index for the episode sheet")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--resolution", type=int, default=128, help="px of the task grid's images")
    p.add_argument("--no-grid", action="store_true", help="only the episode sheet")
    args = p.parse_args(argv)
    if args.frames < 2:
        p.error(f"--frames must be >= 2, got {args.frames}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.no_grid:
        task_grid(out / "scenes.png", args.resolution)
    episode_sheet(out / "expert_episode.png", args.suite, args.task, args.frames)
    print(f"pictures in {out}")


if __name__ == "__main__":
    main()
