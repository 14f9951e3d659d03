"""How often the scripted experts solve each covered task, from random initial placements.

    stmerge-bench-experts --episodes 50             # every covered task (~25 min)
    stmerge-bench-experts --first-seed 5000 --readme docs/scenes.md   # refresh the docs table, on fresh seeds
    stmerge-bench-experts --smoke                   # one task, two episodes, for CI

Episodes are the ones `stmerge_eval.data.demos` would record for the same seeds (same keys, same noise); the
demonstrations use seeds from 0, so the docs' table is measured from seed 5000, on episodes no one trained on.
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import pathlib
import time

import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import nonnegative_int, positive_int
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.stats import wilson
from stmerge_eval.report.timing import machine_info
from stmerge_eval.sim import experts, scenes
from stmerge_eval.sim.env import Env


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-bench-experts", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes per task")
    p.add_argument("--first-seed", type=nonnegative_int, default=0,
                   help="seeds first-seed .. first-seed + episodes - 1 (the demonstrations start at 0)")
    p.add_argument("--batch", type=positive_int, default=25)
    p.add_argument("--suites", nargs="+", default=list(scenes.COVERED_SUITES), choices=scenes.COVERED_SUITES)
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--out", default="results")
    p.add_argument("--readme", default=None, help="markdown page whose expert_success block to refresh (docs/scenes.md)")
    p.add_argument("--smoke", action="store_true", help="one task, two episodes")
    args = p.parse_args(argv)
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites]
    if args.smoke:
        apply_smoke(args, "bench experts")
        tasks = tasks[:args.tasks]
    rows, start = [], time.perf_counter()
    for task in tqdm(tasks, desc="expert success", unit="task"):
        env = Env(task)
        success, lengths = [], []
        seeds = list(range(args.first_seed, args.first_seed + args.episodes))
        for _, final, _ in experts.run_episodes(env, seeds, args.batch, args.noise):
            success += np.asarray(final.success).tolist()
            lengths += np.asarray(final.t)[np.asarray(final.success)].tolist()
        rows.append({"suite": task.suite, "task": task.name, "language": task.language, "episodes": len(success),
                     "successes": int(sum(success)), "rate": float(np.mean(success)),
                     "ci95": wilson(int(sum(success)), len(success)),
                     "mean_steps": float(np.mean(lengths)) if lengths else None, "max_steps": env.max_steps})
    lines = ["| suite | task | success | 95% CI | mean steps (limit) |", "|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        lines.append(f"| {r['suite'].removeprefix('libero_')} | {r['language']} | {r['successes']}/{r['episodes']} | "
                     f"{r['ci95'][0]:.2f}-{r['ci95'][1]:.2f} | {steps} ({r['max_steps']}) |")
    summary = {}
    for suite in dict.fromkeys(r["suite"] for r in rows):
        got = [r for r in rows if r["suite"] == suite]
        s, n = sum(r["successes"] for r in got), sum(r["episodes"] for r in got)
        summary[suite] = {"successes": s, "episodes": n, "rate": s / n, "ci95": wilson(s, n)}
        lines.append(f"| **{suite.removeprefix('libero_')}** | all {len(got)} tasks | **{s}/{n} ({s / n:.1%})** | "
                     f"{wilson(s, n)[0]:.2f}-{wilson(s, n)[1]:.2f} | |")
    table = "\n".join(lines) + (f"\n\n{args.episodes} episodes per task (seeds {args.first_seed} to "
                                f"{args.first_seed + args.episodes - 1}), {time.perf_counter() - start:.0f} s on this "
                                "machine.\n")
    result = {"rows": rows, "summary": summary, "machine": machine_info(), "args": vars(args)}
    write_results(pathlib.Path(args.out), "expert_success_smoke" if args.smoke else "expert_success", result, table,
                  pathlib.Path(args.readme) if args.readme else None, "expert_success")


if __name__ == "__main__":
    main()
