"""Benchmark: simulation and rendering throughput of the MJX scenes on this machine.

Environment steps per second (one step = one 20 Hz control step = 10 physics steps, the jitted,
vmapped `Env.step` with the scripted expert's actions) at each batch size, and rendered frames
per second (one frame = one camera image, `stmerge_eval.sim.render`, EGL) at each resolution, for a
libero_spatial and a libero_object scene and two of libero_10's: two objects moved in turn, and the
microwave (a door on a hinge). Each row gives its scene's contact pairs, what MJX's cost grows with.

  stmerge-bench-scenes                       # batch 1, 8, 64; 128, 224, 512 px (~10 min)
  stmerge-bench-scenes --readme docs/scenes.md   # refresh the docs table
  stmerge-bench-scenes --smoke               # tiny, for CI
  stmerge-bench-scenes --compare OLD.json NEW.json --readme docs/scenes.md   # two runs' steps/s side by side
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import json
import pathlib
import re
import time

import jax

from stmerge_eval.arguments import positive_int
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import machine_info
from stmerge_eval.sim import experts, render, scenes
from stmerge_eval.sim.env import Env, release_compiled

TASKS = (("libero_spatial", "0"), ("libero_object", "0"),
         ("libero_10", "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket"),
         ("libero_10", "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it"))


def step_rate(env: Env, batch: int, steps: int) -> float:
    """Control steps per second summed over the batch, the expert acting (compile excluded)."""
    expert = experts.Expert(env)
    state = env.reset_seed(0, batch)
    keys = jax.random.split(jax.random.key(0), batch)
    carry = expert.init(state, keys)
    act = jax.jit(expert.__call__)
    carry, actions, _ = act(carry, state, keys)
    jax.block_until_ready(env.step(state, actions))
    start = time.perf_counter()
    for i in range(steps):
        carry, actions, _ = act(carry, state, jax.vmap(jax.random.fold_in, (0, None))(keys, i))
        state = env.step(state, actions)
    jax.block_until_ready(state)
    return batch * steps / (time.perf_counter() - start)


def frame_rate(env: Env, resolution: int, batch: int) -> float:
    """Camera images per second for a batch of states (both cameras)."""
    state = jax.device_get(env.reset_seed(0, batch))
    with render.Renderer(env.mj_model, resolution) as renderer:
        renderer.render_state(state)
        start = time.perf_counter()
        renderer.render_state(state)
        return batch * len(render.CAMERAS) / (time.perf_counter() - start)


def scene_label(row: dict) -> str:
    scene = re.match(r"[A-Z_]+_SCENE\d+", row["task"])  # libero_10's task names begin with their scene's
    return row["suite"] + (f" {scene.group(0)}" if scene else "")


def markdown(rows: list[dict], batches, resolutions) -> str:
    """The results' table: a row per scene and batch size."""
    lines = ["| scene | contact pairs | batch | env-steps/s | "
             + " | ".join(f"frames/s at {r} px" for r in resolutions) + " |",
             "|---" * (4 + len(resolutions)) + "|"]
    for row in rows:
        for b in batches:
            lines.append(f"| {scene_label(row)} | {row['contact_pairs']} | {b} | {row['steps_per_s'][b]:.0f} | "
                         + " | ".join(f"{row['frames_per_s'][r][b]:.0f}" for r in resolutions) + " |")
    return "\n".join(lines) + "\n"


def read_run(path: pathlib.Path) -> dict:
    """A results file of this benchmark, checked to hold its rows."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such results file")
    try:
        run = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e})") from None
    if not isinstance(run, dict) or not isinstance(run.get("rows"), list) or not all(
            isinstance(r, dict) and {"suite", "task", "contact_pairs", "steps_per_s"} <= set(r)
            and isinstance(r["steps_per_s"], dict) and all(
                isinstance(v, (int, float)) and v > 0 for v in r["steps_per_s"].values()) for r in run["rows"]):
        raise ValueError(f"{path} is not a stmerge-bench-scenes results file (rows of suite, task, contact_pairs, "
                         "steps_per_s: batch -> a rate > 0)")
    return run


def comparison(old: dict, new: dict) -> tuple[list[dict], str]:
    """Two runs' control steps per second for the scenes and batch sizes both measured, and new / old.

    Returns (rows, markdown table). Raises ValueError when they share no scene and batch."""
    rows = []
    by_task = {(r["suite"], r["task"]): r for r in old["rows"]}
    for after in new["rows"]:
        before = by_task.get((after["suite"], after["task"]))
        for batch in (b for b in after["steps_per_s"] if before and b in before["steps_per_s"]):
            rows.append({"scene": scene_label(after), "batch": int(batch),
                         "contact_pairs": [before["contact_pairs"], after["contact_pairs"]],
                         "steps_per_s": [before["steps_per_s"][batch], after["steps_per_s"][batch]],
                         "ratio": after["steps_per_s"][batch] / before["steps_per_s"][batch]})
    if not rows:
        raise ValueError("the two runs share no scene and batch size: nothing to compare")
    lines = ["| scene | contact pairs, old -> new | batch | env-steps/s old | env-steps/s new | new / old |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['contact_pairs'][0]} -> {r['contact_pairs'][1]} | {r['batch']} | "
              f"{r['steps_per_s'][0]:.0f} | {r['steps_per_s'][1]:.0f} | {r['ratio']:.2f} |" for r in rows]
    return rows, "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-bench-scenes", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=positive_int, nargs="+", default=[1, 8, 64])
    p.add_argument("--resolutions", type=int, nargs="+", default=[128, 224, 512])
    p.add_argument("--steps", type=positive_int, default=40, help="timed control steps per batch size")
    p.add_argument("--out", default="results")
    p.add_argument("--readme", default=None, help="markdown page whose bench_env block to refresh (docs/scenes.md)")
    p.add_argument("--smoke", action="store_true", help="batch 2, 64 px, 3 steps, one scene")
    p.add_argument("--compare", nargs=2, type=pathlib.Path, metavar=("OLD", "NEW"),
                   help="measure nothing: two results files of this benchmark side by side (bench_env_compare)")
    args = p.parse_args(argv)
    if args.compare:
        measuring = [f"--{k}" for k in ("batches", "resolutions", "steps", "smoke")
                     if getattr(args, k) != p.get_default(k)]
        if measuring:
            p.error(f"--compare measures nothing: {', '.join(measuring)} would be ignored")
        old, new = (read_run(path) for path in args.compare)
        rows, table = comparison(old, new)
        result = {"rows": rows, "old": {"file": str(args.compare[0]), "machine": old.get("machine")},
                  "new": {"file": str(args.compare[1]), "machine": new.get("machine")}}
        write_results(pathlib.Path(args.out), "bench_env_compare", result, table,
                      pathlib.Path(args.readme) if args.readme else None, "bench_env_compare")
        return
    tasks = TASKS
    if args.smoke:
        apply_smoke(args, "bench scenes")
        tasks = TASKS[:args.tasks]
    bad = [r for r in args.resolutions if not render.MIN_RESOLUTION <= r <= render.MAX_RESOLUTION]
    if bad:
        p.error(f"--resolutions must lie in [{render.MIN_RESOLUTION}, {render.MAX_RESOLUTION}], got {bad}")
    rows = []
    for suite, index in tasks:
        env = Env(scenes.get_task(suite, index))
        row = {"suite": suite, "task": env.task.name, "contact_pairs": int(env.mj_model.npair), "steps_per_s": {},
               "frames_per_s": {}}
        for batch in args.batches:
            row["steps_per_s"][batch] = step_rate(env, batch, args.steps)
        for res in args.resolutions:
            row["frames_per_s"][res] = {b: frame_rate(env, res, b) for b in args.batches}
        rows.append(row)
        release_compiled()
    table = markdown(rows, args.batches, args.resolutions)
    result = {"rows": rows, "machine": machine_info(), "args": {k: v for k, v in vars(args).items()}}
    write_results(pathlib.Path(args.out), "bench_env_smoke" if args.smoke else "bench_env", result, table,
                  pathlib.Path(args.readme) if args.readme else None, "bench_env")


if __name__ == "__main__":
    main()
