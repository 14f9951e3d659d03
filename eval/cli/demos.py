"""Expert demonstrations for the covered tasks, written as a dataset (`stmerge_eval.data.demos`).

    stmerge-demos --suite libero_spatial --episodes 50 --resolution 128 --out data/demos

Episodes run batched and jitted (`--batch` at a time), each from its own seed (the task's name
and the episode number), and are rendered afterwards from their recorded positions. Running the
command again on the same folder adds only the episodes that are missing. `--smoke`: one task,
two episodes at 64 px.

    stmerge-demos --rerender data/demos32 --resolution 128 --out data/demos128

draws the same episodes again at another resolution from their recorded positions (no simulation);
`--suite`, `--tasks` and `--episodes` (with `--first-seed`), when given, pick which: e.g.

    stmerge-demos --rerender data/demos32x100 --suite libero_object --episodes 50 --resolution 32 --out data/demos32

takes libero_object's seeds 0..49 of a larger set; with `--segments-patch 8` each episode also keeps what every
8 x 8 patch shows (the simulator's segmentation), for `stmerge-vla train --key-objective`.

    stmerge-demos --suite libero_spatial --episodes 10 --first-seed 50 --resolution 32 --out data/demos32_val

records each task's seeds 50..59: episodes no dataset of seeds 0..49 holds (a validation set).
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import sys

from stmerge_eval.arguments import nonnegative_int, positive_int
from stmerge_eval.data import dataset, demos
from stmerge_eval.presets import apply_smoke
from stmerge_eval.sim import render, scenes
from stmerge_eval.sim.env import CONTROL_HZ


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="stmerge-demos", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=scenes.COVERED_SUITES, default=None,
                   help="default libero_spatial (with --rerender: every suite of the source)")
    p.add_argument("--tasks", nargs="*", default=None, help="task names or indices in the suite (default: all covered)")
    p.add_argument("--episodes", type=positive_int, default=None,
                   help="episodes per task (default 50; with --rerender: every seed of the source)")
    p.add_argument("--first-seed", type=nonnegative_int, default=0,
                   help="seed of each task's first episode (a validation set: seeds no other set has)")
    p.add_argument("--resolution", type=int, default=128, help="camera resolution in px")
    p.add_argument("--batch", type=positive_int, default=16, help="episodes simulated at once")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's action noise")
    p.add_argument("--out", default="data/demos", help="dataset folder (created, or extended)")
    p.add_argument("--smoke", action="store_true", help="one task, two episodes at 64 px")
    p.add_argument("--rerender", help="dataset folder whose episodes to draw again at --resolution")
    p.add_argument("--segments-patch", type=positive_int, metavar="P",
                   help="with --rerender: also keep what each P x P patch shows (the simulator's segmentation), "
                        "for training with --key-objective (P: the agent's patch size)")
    args = p.parse_args(argv)
    if args.segments_patch and not args.rerender:
        p.error("--segments-patch draws the segmentation from recorded positions: it needs --rerender")
    if args.segments_patch and args.resolution % args.segments_patch:
        p.error(f"--segments-patch {args.segments_patch} must divide --resolution {args.resolution}")
    if args.smoke:
        apply_smoke(args, "demos")
    if args.rerender and args.first_seed and args.episodes is None:
        p.error(f"--first-seed {args.first_seed} with --rerender picks seeds only with --episodes")
    # what --rerender draws: everything, unless a suite, tasks or seeds are given
    args.pick_tasks = args.rerender is None or args.suite is not None or args.tasks is not None
    args.suite = args.suite or "libero_spatial"
    args.seeds = None if args.episodes is None else range(args.first_seed, args.first_seed + args.episodes)
    args.episodes = args.episodes or 50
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
    try:
        writer = dataset.DatasetWriter(args.out, args.resolution, render.CAMERAS, CONTROL_HZ, args.segments_patch)
    except dataset.DatasetError as e:
        raise SystemExit(f"--out: {e}") from None
    if args.rerender:
        try:
            added = demos.rerender(dataset.Dataset(args.rerender, successful_only=False), writer,
                                   {t.name for t in args.task_list} if args.pick_tasks else None, args.seeds)
        except ValueError as e:
            raise SystemExit(f"stmerge-demos: {e}") from None
        print(f"dataset: {args.out} ({added} episodes added, {len(writer.meta['episodes'])} in all)")
        return 0
    successes = demos.record(args.task_list, args.episodes, writer, args.batch, args.noise, desc=f"{args.suite} demos",
                               first_seed=args.first_seed)
    for name, s in successes.items():
        print(f"{name}: {sum(s)}/{len(s)} successful")
    print(f"dataset: {args.out} ({len(writer.meta['episodes'])} episodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
