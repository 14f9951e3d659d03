"""Offline probe: how much merging changes an agent's actions, and which side of the model the change comes from.

On real observations (the first step of validation episodes: the scenes as the closed loop starts them),
every schedule's action chunk is compared with the unmerged agent's under the same flow noise: the RMS of the
difference of normalised chunks (the action dimensions the scenes execute), beside the RMS of the unmerged
chunk itself. Each schedule is scored with the prefixes of `Pi05Config.prefix`: "merged" (the method as it
runs), "unmerged" (merged inside SigLIP, unmerged before the language model: the encoder's share),
"averaged" (the clean encoder's tokens averaged over the same groups: the language model's share) and
"pooled" (those averages broadcast back onto the grid: what the averaging itself loses, the sequence the
language model reads left as it was trained on; "averaged" minus "pooled" is the shorter sequence's part).
Four more variants run the method with training-free fixes aimed at that part: proportional attention in the
language model (`Pi05Config.size_bias`: each image token's key weighted by the patches it stands for), and the
language model's RoPE positions of the merged tokens (`Pi05Config.lm_positions`): at their anchor patch's or their
centroid's raster index in the full grid (the prompt and the actions stay where the unmerged model has them), or
numbered in their centroids' raster order. No episode is run: the score is cheap, and a few closed-loop points
check that it ranks schedules as success does.
"""

from __future__ import annotations

import jax
import numpy as np
from tqdm import tqdm

from stmerge_eval.loops.closed_loop import first_inputs, policy_noise, split_seeds
from stmerge_eval.policy.agent import Agent
from stmerge_eval.presets import MERGE_LAYERS
from stmerge_eval.report.results import Row
from stmerge_eval.report.stats import spearman
from stmerge_eval.sim.bddl import Task
from stmerge_eval.sim.env import ACTION_DIM, Env, release_compiled
from stmerge_eval.sim.experts import episode_keys
from stmerge_eval.sim.render import Renderer
from stmerge_jax.models.pi05 import PREFIX_MODES
from stmerge_jax.schedule import MergeSchedule

# variant name -> the Pi05Config fields it sets beside the schedule
PLAIN = {"prefix": "merged", "size_bias": False, "lm_positions": "sequential"}
VARIANTS = {**{mode: {**PLAIN, "prefix": mode} for mode in PREFIX_MODES}, "size_bias": {**PLAIN, "size_bias": True},
            **{f"{mode}_positions": {**PLAIN, "lm_positions": mode} for mode in ("anchor", "centroid", "sorted")}}
COLUMNS = {"merged": "merged prefix (as run)", "unmerged": "encoder only (unmerged before the LM)",
           "averaged": "LM only (clean tokens averaged over the groups)",
           "pooled": "averaging only (those averages on the full grid)",
           "size_bias": "method + proportional attention in the LM",
           "anchor_positions": "method, LM positions at the anchor patches",
           "centroid_positions": "method, LM positions at the centroids",
           "sorted_positions": "method, tokens in their centroids' raster order"}


def observations(agent: Agent, tasks: list[Task], episodes: int) -> list[tuple[object, jax.Array]]:
    """(observation, flow noise) of the first step of the first `episodes` validation seeds of each task."""
    if not tasks or episodes < 1:
        raise ValueError(f"need tasks and episodes >= 1, got {len(tasks)} tasks and {episodes} episodes")
    out = []
    for task in tasks:
        env, seeds = Env(task), split_seeds("validation", episodes)
        with Renderer(env.mj_model, agent.resolution) as renderer:
            frames, state = [], []
            for seed in seeds:  # one at a time: first_inputs renders one episode's first frame
                f, s, _ = first_inputs(env, renderer, seed)
                frames.append(f)
                state.append(s)
        frames = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
        obs = agent.observation(frames, np.concatenate(state), [task.language] * len(seeds))
        out.append((obs, policy_noise(agent, episode_keys(task.name, seeds)[1], 0)))
        release_compiled()
    return out


def action_change(agent: Agent, schedules: dict[str, MergeSchedule], inputs: list[tuple[object, jax.Array]],
                  variants: tuple[str, ...] = tuple(VARIANTS), progress: bool = True) -> dict:
    """RMS change of the normalised action chunk under each schedule and each of `variants` (`VARIANTS` names),
    against the unmerged agent.

    Returns {"baseline_rms": RMS of the unmerged chunks, "rows": [{"name", "tokens_per_camera", "method_gflops"
    (the schedule as it runs), "gflops": {variant: ...}, "rms": {variant: ...}}]}."""
    if not schedules:
        raise ValueError("need at least one schedule")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        raise ValueError(f"variants must be among {tuple(VARIANTS)}, got {list(variants)}")
    base = agent.with_config(schedule=MergeSchedule(), **PLAIN)
    rng = jax.random.key(0)

    def chunks(policy_agent):
        return np.concatenate([np.asarray(policy_agent.sample(rng, obs, noise=noise))[..., :ACTION_DIM]
                               for obs, noise in inputs])

    reference = chunks(base)
    rows = []
    bar = tqdm(total=len(schedules) * len(variants), desc="probe", unit="variant", disable=not progress)
    with bar:
        for name, schedule in schedules.items():
            method = agent.with_config(schedule=schedule, **PLAIN).policy.config
            row = {"name": name, "tokens_per_camera": method.tokens_per_camera,
                   "method_gflops": method.flops(agent.num_steps)["total"] / 1e9, "gflops": {}, "rms": {}}
            for label in variants:
                variant = agent.with_config(schedule=schedule, **VARIANTS[label])
                row["rms"][label] = float(np.sqrt(np.mean((chunks(variant) - reference) ** 2)))
                row["gflops"][label] = variant.policy.config.flops(agent.num_steps)["total"] / 1e9
                bar.update()
            rows.append(row)
    return {"baseline_rms": float(np.sqrt(np.mean(reference ** 2))), "examples": int(len(reference)),
            "baseline_gflops": base.policy.config.flops(agent.num_steps)["total"] / 1e9,
            "baseline_tokens_per_camera": base.policy.config.tokens_per_camera, "rows": rows}


def table(result: dict) -> str:
    """The probe as markdown: one row per schedule, the RMS change per prefix mode and the LM's share."""
    shown = [k for k in COLUMNS if k in result["rows"][0]["rms"]]
    lines = ["| schedule | tokens per camera | GFLOPs | " + " | ".join(COLUMNS[k] for k in shown) + " |",
             "|---|---|---|" + "---|" * len(shown)]
    for r in result["rows"]:
        lines.append(f"| {r['name']} | {r['tokens_per_camera']} | {r['method_gflops']:.2f} | "
                     + " | ".join(f"{r['rms'][k]:.3f}" for k in shown) + " |")
    lines += ["", f"RMS change of the normalised action chunk against the unmerged agent "
              f"({result['baseline_tokens_per_camera']} tokens per camera, {result['baseline_gflops']:.2f} GFLOPs "
              f"a call), same flow noise, over "
              f"{result['examples']} first-step observations; the unmerged chunk's own RMS is "
              f"{result['baseline_rms']:.3f}."]
    return "\n".join(lines) + "\n"



def agreement(result: dict, rows: list[Row], variant: str = "merged") -> dict:
    """Does the offline score rank schedules as the closed loop does? The probe's `result` and closed-loop rows
    of the same agent, matched by name (the probe's suffix for the default layers, " @0-1", dropped): each
    schedule's RMS change (`variant`) and success, and Spearman's rho of (minus the change, success) with its
    permutation p-value (rho 1: the smaller the change, the more successes)."""
    default = f" @{MERGE_LAYERS[0]}-{MERGE_LAYERS[-1]}"
    offline = {r["name"].removesuffix(default): r["rms"].get(variant) for r in result["rows"]}
    pairs = [(r.name, offline[r.name], r.success) for r in rows if offline.get(r.name) is not None]
    if len(pairs) < 3:
        raise ValueError(f"need at least 3 schedules with both a {variant!r} probe score and a closed-loop row; "
                         f"matched {[p[0] for p in pairs]} of probe rows {sorted(offline)} and closed-loop rows "
                         f"{[r.name for r in rows]}")
    rho, p_value = spearman([-change for _, change, _ in pairs], [s.rate for _, _, s in pairs])
    return {"variant": variant, "rows": [{"name": n, "rms": change, "successes": s.successes, "episodes": s.episodes,
                                          "rate": s.rate} for n, change, s in pairs],
            "spearman": rho, "p_value": p_value}


def agreement_table(result: dict) -> str:
    """The markdown table of `agreement`."""
    lines = ["| schedule | offline: RMS change of the action chunk | closed loop: success |", "|---|---|---|"]
    lines += [f"| {r['name']} | {r['rms']:.3f} | {r['successes']}/{r['episodes']} ({r['rate']:.1%}) |"
              for r in sorted(result["rows"], key=lambda r: r["rms"])]
    return "\n".join(lines) + (f"\n\nSpearman's rho of (minus the change, success) over {len(result['rows'])} schedules: "
                               f"{result['spearman']:.2f} (one-sided permutation p = {result['p_value']:.3f}); "
                               f"offline variant {result['variant']!r}.\n")
