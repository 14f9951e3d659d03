"""How often the scripted experts solve each covered task, from random initial placements.

    stmerge-bench-experts --episodes 50             # every covered task (~25 min)
    stmerge-bench-experts --first-seed 5000 --readme docs/scenes.md   # refresh the docs table, on fresh seeds
    stmerge-bench-experts --smoke                   # one task, two episodes, for CI

A killed run started again with the same arguments and code resumes after its last finished task
(`<out>/<stem>.progress.json`).

Episodes are the ones `stmerge_eval.data.demos` would record for the same seeds (same keys, same noise); the
demonstrations use seeds from 0, so the docs' table is measured from seed 5000, on episodes no one trained on.
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import hashlib
import pathlib
import time

import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import nonnegative_int, positive_int
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import Progress, write_results
from stmerge_eval.report.stats import wilson
from stmerge_eval.report.timing import machine_info
from stmerge_eval.sim import experts, scenes
from stmerge_eval.sim.env import Env, release_compiled


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-bench-experts", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=positive_int, default=50, help="episodes per task")
    p.add_argument("--first-seed", type=nonnegative_int, default=0,
                   help="seeds first-seed .. first-seed + episodes - 1 (the demonstrations start at 0)")
    p.add_argument("--batch", type=positive_int, default=25)
    p.add_argument("--suites", nargs="+", default=list(scenes.COVERED_SUITES), choices=scenes.COVERED_SUITES)
    p.add_argument("--noise", type=float, default=0.1)
    p.add_argument("--out", default="results")
    p.add_argument("--stem", default="expert_success", help="results file names (e.g. a run of one suite)")
    p.add_argument("--readme", default=None, help="markdown page whose expert_success block to refresh (docs/scenes.md)")
    p.add_argument("--smoke", action="store_true", help="one task, two episodes")
    args = p.parse_args(argv)
    if args.readme and set(args.suites) != set(scenes.COVERED_SUITES):
        p.error(f"--readme refreshes the table of every suite; got --suites {' '.join(args.suites)}: "
                "write a run of some suites to its own --stem")
    tasks = [t for t in scenes.covered_tasks() if t.suite in args.suites]
    if args.smoke:
        apply_smoke(args, "bench experts")
        tasks = tasks[:args.tasks]
    stem = f"{args.stem}_smoke" if args.smoke else args.stem
    progress_path = pathlib.Path(args.out) / f"{stem}.progress.json"  # a killed run, started again, resumes
    progress_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        progress = Progress(progress_path, {"tasks": [t.name for t in tasks], "episodes": args.episodes,
                                            "first_seed": args.first_seed, "batch": args.batch, "noise": args.noise,
                                            "simulation": _source_digest(pathlib.Path(scenes.__file__).parent)})
    except ValueError as e:
        p.error(str(e))
    rows = []
    for task in tqdm(tasks, desc="expert success", unit="task"):
        if f"{task.suite}/{task.name}" in progress.done:
            rows.append(progress.done[f"{task.suite}/{task.name}"])
            continue
        env, began = Env(task), time.perf_counter()
        success, lengths, crowded, most_near, most_contacts = [], [], 0, 0, 0
        seeds = list(range(args.first_seed, args.first_seed + args.episodes))
        for _, final, _ in experts.run_episodes(env, seeds, args.batch, args.noise):
            success += np.asarray(final.success).tolist()
            lengths += np.asarray(final.t)[np.asarray(final.success)].tolist()
            crowded += int(np.sum(final.crowded_steps))
            most_near = max(most_near, int(np.max(final.most_near)))
            most_contacts = max(most_contacts, int(np.max(final.most_contacts)))
        rows.append({"suite": task.suite, "task": task.name, "language": task.language, "episodes": len(success),
                     "successes": int(sum(success)), "rate": float(np.mean(success)),
                     "ci95": wilson(int(sum(success)), len(success)),
                     "mean_steps": float(np.mean(lengths)) if lengths else None, "max_steps": env.max_steps,
                     "crowded_steps": crowded, "most_near_pairs": most_near,
                     "most_contacts": most_contacts, "seconds": time.perf_counter() - began})
        progress.record(f"{task.suite}/{task.name}", rows[-1])
        release_compiled()
    lines = ["| suite | task | success | 95% CI | mean steps (limit) | crowded steps | most pairs near | "
             "most contacts |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        lines.append(f"| {r['suite'].removeprefix('libero_')} | {r['language']} | {r['successes']}/{r['episodes']} | "
                     f"{r['ci95'][0]:.2f}-{r['ci95'][1]:.2f} | {steps} ({r['max_steps']}) | {r['crowded_steps']} | "
                     f"{r['most_near_pairs']} | {r['most_contacts']} |")
    summary = {}
    for suite in dict.fromkeys(r["suite"] for r in rows):
        got = [r for r in rows if r["suite"] == suite]
        s, n = sum(r["successes"] for r in got), sum(r["episodes"] for r in got)
        summary[suite] = {"successes": s, "episodes": n, "rate": s / n, "ci95": wilson(s, n)}
        lines.append(f"| **{suite.removeprefix('libero_')}** | all {len(got)} tasks | **{s}/{n} ({s / n:.1%})** | "
                     f"{wilson(s, n)[0]:.2f}-{wilson(s, n)[1]:.2f} | | {sum(r['crowded_steps'] for r in got)} | "
                     f"{max(r['most_near_pairs'] for r in got)} | {max(r['most_contacts'] for r in got)} |")
    seconds = sum(r["seconds"] for r in rows)
    table = "\n".join(lines) + (f"\n\n{args.episodes} episodes per task (seeds {args.first_seed} to "
                                f"{args.first_seed + args.episodes - 1}), {seconds:.0f} s on this machine."
                                " Crowded steps: control steps, over all episodes, where a contact may have been left "
                                f"out: ending with more box pairs near than MJX's broad phase keeps "
                                f"({scenes.BROAD_PHASE_PAIRS})" + ("" if scenes.CONTACT_POINTS is None else
                                f", or with all {scenes.CONTACT_POINTS} contact slots active at a physics step") +
                                ". Most contacts: the most active at once at any physics step.\n")
    result = {"rows": rows, "summary": summary, "machine": machine_info(), "args": vars(args)}
    write_results(pathlib.Path(args.out), stem, result, table, pathlib.Path(args.readme) if args.readme else None,
                  "expert_success")
    progress_path.unlink()


def _source_digest(folder: pathlib.Path) -> str:
    """A digest of the simulation's source files: a progress file is resumed only by the code that began it."""
    digest = hashlib.sha1()
    for path in sorted(folder.glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


if __name__ == "__main__":
    main()
