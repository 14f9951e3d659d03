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

    stmerge-demos --dagger agents/base32 --suite libero_spatial --episodes 10 --first-seed 50000 --out data/dagger32

lets the agent drive each episode up to a step drawn in the first half of the step limit (`--takeover 0.5`),
then the expert take over from where the agent went and finish it, recorded from the takeover on, at the agent's
resolution (`stmerge_eval.loops.dagger`). `stmerge-vla train --data data/demos32 data/dagger32 --init
agents/base32 ...` then trains on both. Demonstrations of every kind stay below
the evaluation's seeds (from 100000).
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import functools
import os
import sys

from stmerge_eval.arguments import nonnegative_int, positive_int
from stmerge_eval.data import dataset, demos
from stmerge_eval.loops import dagger
from stmerge_eval.policy.agent import load_agent
from stmerge_eval.presets import REPLAN_STEPS, apply_smoke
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
    p.add_argument("--resolution", type=int, default=None,
                   help="camera resolution in px (default 128; with --dagger the agent's, and only that)")
    p.add_argument("--batch", type=positive_int, default=16, help="episodes simulated at once")
    p.add_argument("--noise", type=float, default=0.1, help="std of the expert's action noise")
    p.add_argument("--out", default="data/demos", help="dataset folder (created, or extended)")
    p.add_argument("--smoke", action="store_true", help="one task, two episodes at 64 px")
    p.add_argument("--rerender", help="dataset folder whose episodes to draw again at --resolution")
    p.add_argument("--segments-patch", type=positive_int, metavar="P",
                   help="with --rerender: also keep what each P x P patch shows (the simulator's segmentation), "
                        "for training with --key-objective (P: the agent's patch size)")
    p.add_argument("--dagger", metavar="AGENT",
                   help="agent directory: it drives each episode's first steps, then the expert takes over")
    p.add_argument("--takeover", type=float, default=0.5,
                   help="with --dagger: the latest takeover step as a share of the step limit, each episode's drawn "
                        "uniformly up to it (default %(default)s)")
    p.add_argument("--replan", type=positive_int, default=REPLAN_STEPS,
                   help="with --dagger: actions of each predicted chunk executed before the agent is asked again "
                        "(default %(default)s, as the closed loop)")
    args = p.parse_args(argv)
    if args.dagger and (args.rerender or args.segments_patch):
        p.error("--dagger records new episodes: not with --rerender or --segments-patch")
    if not 0 <= args.takeover < 1:
        p.error(f"--takeover must be in [0, 1), got {args.takeover}")
    if args.segments_patch and not args.rerender:
        p.error("--segments-patch draws the segmentation from recorded positions: it needs --rerender")
    if args.smoke:
        apply_smoke(args, "demos")
        args.resolution = None if args.dagger else args.resolution  # an agent's episodes: at its resolution
    if args.dagger:
        try:
            args.agent = load_agent(args.dagger)
        except (OSError, ValueError) as e:
            p.error(f"--dagger: {e}")
        if args.resolution not in (None, args.agent.resolution):
            p.error(f"--resolution {args.resolution}: the agent {args.dagger} sees {args.agent.resolution} px, and "
                    "its episodes are recorded at that")
        if not 1 <= args.replan <= args.agent.horizon:
            p.error(f"--replan must be in [1, {args.agent.horizon}] (the agent's horizon), got {args.replan}")
        args.resolution = args.agent.resolution
    args.resolution = args.resolution or 128
    if args.segments_patch and args.resolution % args.segments_patch:
        p.error(f"--segments-patch {args.segments_patch} must divide --resolution {args.resolution}")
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
    driven = None if not args.dagger else functools.partial(
        dagger.policy_demonstrations, args.agent, batch=args.batch, noise=args.noise, takeover=args.takeover,
        replan=args.replan, driver=os.path.normpath(args.dagger))
    try:
        successes = demos.record(args.task_list, args.episodes, writer, args.batch, args.noise,
                                 desc=f"{args.suite} {'dagger' if args.dagger else 'demos'}", first_seed=args.first_seed,
                                 driven=driven)
    except ValueError as e:
        raise SystemExit(f"stmerge-demos: {e}") from None
    for name, s in successes.items():
        print(f"{name}: {sum(s)}/{len(s)} successful")
    print(f"dataset: {args.out} ({len(writer.meta['episodes'])} episodes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
