"""Do the encoder's keys group patches by object? The premise of training-free merging, measured.

Merging joins the tokens whose attention keys are most alike. The paper merges in a SigLIP pretrained at scale,
whose keys already group patches by object; the agents here train a small SigLIP from scratch on
demonstrations. On real observations (the first step of validation episodes, both cameras) each patch gets the
thing it shows from the simulator's segmentation (the body under most of its pixels: each object or fixture
body on its own, the gripper's bodies as one, the world's own geoms and the sky as background), and for each
patch on a thing (not background) its nearest other patch of the same view by key cosine (heads averaged, as
the merge compares them, `merge.unit_keys`) is classified:

- same: on the same thing (what merging should do);
- background: on the background (merging there blurs the thing into the table or the room);
- other: on another thing.

Beside each layer's keys: the same on the raw pixels of the patches (what colour alone groups), on the keys of
the same encoder freshly initialised (what training added), and, as chance, the shares a nearest patch drawn
uniformly from the view's other patches would give. Keys that group by object beat all three.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import numpy as np
from tqdm import tqdm

from stmerge_eval.loops.closed_loop import split_seeds
from stmerge_eval.policy.agent import CAMERAS, Agent
from stmerge_eval.sim.bddl import Task
from stmerge_eval.sim.env import Env, release_compiled
from stmerge_eval.sim.experts import episode_keys
from stmerge_eval.sim.render import Renderer
from stmerge_eval.sim.segments import BACKGROUND, cells, patch_labels, robot_bodies
from stmerge_jax.merge import unit_keys
from stmerge_jax.schedule import MergeSchedule

FATES = ("same", "background", "other")


def nearest_fates(features: np.ndarray, labels: np.ndarray) -> dict[str, int]:
    """Counts of FATES over the patches on a thing: features float [B, N, C] (compared by cosine), labels
    int [B, N]."""
    f = features / np.maximum(np.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    cos = np.einsum("bnc,bmc->bnm", f, f)
    n = labels.shape[1]
    cos[:, np.arange(n), np.arange(n)] = -np.inf
    nearest = np.take_along_axis(labels, cos.argmax(-1), axis=1)
    on = labels != BACKGROUND
    return {"same": int(np.sum(on & (nearest == labels))), "background": int(np.sum(on & (nearest == BACKGROUND))),
            "other": int(np.sum(on & (nearest != labels) & (nearest != BACKGROUND)))}


def chance_fates(labels: np.ndarray) -> dict[str, float]:
    """Expected FATES counts when each thing patch's nearest is drawn uniformly from its view's other patches."""
    out = dict.fromkeys(FATES, 0.0)
    n = labels.shape[1]
    for row in labels:
        ids, counts = np.unique(row, return_counts=True)
        background = counts[ids == BACKGROUND].sum()
        for i, c in zip(ids, counts):
            if i == BACKGROUND:
                continue
            out["same"] += c * (c - 1) / (n - 1)
            out["background"] += c * background / (n - 1)
            out["other"] += c * (n - c - background) / (n - 1)
    return out


def observations(agent: Agent, tasks: list[Task], episodes: int, progress: bool = True):
    """Per task: (the agent's observation of the first step of the first `episodes` validation seeds, the patch
    labels int [B, C, N] of its prefix cameras in turn, the patches' pixels float [B, C, N, p * p * 3])."""
    if not tasks or episodes < 1:
        raise ValueError(f"need tasks and episodes >= 1, got {len(tasks)} tasks and {episodes} episodes")
    c = agent.policy.config
    patch = c.vision_size.patch[0]
    scene_cams = [next(name for name, key in CAMERAS.items() if key == k) for k in c.prefix_cameras]
    for task in tqdm(tasks, desc="observations", unit="task", disable=not progress):
        env, seeds = Env(task), split_seeds("validation", episodes)
        m = env.mj_model
        robot = robot_bodies(m)
        state = env.reset(episode_keys(task.name, seeds)[0])
        args = (state.data.qpos, state.data.mocap_pos, state.data.mocap_quat)
        with Renderer(m, agent.resolution) as renderer:
            frames, bodies = renderer.render(*args), renderer.bodies(*args)
        obs = agent.observation(frames, np.asarray(env.robot_state(state)), [task.language] * len(seeds))
        labels = np.stack([patch_labels(bodies[cam], patch, robot) for cam in scene_cams], axis=1)
        pixels = np.stack([_patches(frames[cam], patch) for cam in scene_cams], axis=1)
        release_compiled()
        yield obs, labels, pixels


def _patches(frames: np.ndarray, patch: int) -> np.ndarray:
    """uint8 [B, R, R, 3] -> float [B, h * w, p * p * 3], each patch's pixels less the view's mean colour (so that
    cosine compares colours, not brightness over the view)."""
    x = cells(frames.astype(np.float32), patch)
    x = x - x.mean(axis=(1, 2), keepdims=True)
    return x.reshape(x.shape[:2] + (-1,))


def measure(agent: Agent, tasks: list[Task], episodes: int, progress: bool = True) -> dict:
    """FATES of the nearest patch by each unmerged layer's keys (trained and untrained), by pixels, and by chance,
    over both cameras.

    Returns {"patches": thing patches counted, "background_share": share of all patches on the background,
    "rows": [{"name", "same", "background", "other"} as shares of the thing patches]}."""
    agent = agent.with_config(schedule=MergeSchedule())
    untrained = dataclasses.replace(agent, params=agent.policy.init(jax.random.key(0)))
    depth = agent.policy.config.vision_size.depth
    names = ["chance", "pixels"] + [f"keys, layer {i}{side}" for side in ("", " (untrained)") for i in range(depth)]
    counts = {n: dict.fromkeys(FATES, 0.0) for n in names}
    total = background = 0
    for obs, labels, pixels in observations(agent, tasks, episodes, progress):
        flat = labels.reshape(-1, labels.shape[-1])
        found = {"chance": chance_fates(flat), "pixels": nearest_fates(pixels.reshape(flat.shape + (-1,)), flat)}
        for side, a in (("", agent), (" (untrained)", untrained)):
            for i, k in enumerate(a.policy.image_keys(a.params, obs)):
                metric = np.asarray(unit_keys(k.reshape((-1,) + k.shape[2:])))
                found[f"keys, layer {i}{side}"] = nearest_fates(metric, flat)
        for n in names:
            for f in FATES:
                counts[n][f] += found[n][f]
        total += int(np.sum(flat != BACKGROUND))
        background += int(np.sum(flat == BACKGROUND))
    if total == 0:
        raise ValueError("no patch shows an object at this resolution: nothing to measure")
    return {"patches": total, "background_share": background / (background + total),
            "rows": [{"name": n, **{f: counts[n][f] / total for f in FATES}} for n in names]}


def table(result: dict) -> str:
    """Markdown: per agent and feature, where the nearest patch of a patch on a thing lies (shares)."""
    lines = ["| agent | px | patches on a thing | nearest patch by | same thing | background | another thing |",
             "|---|---|---|---|---|---|---|"]
    for agent in result["agents"]:
        for r in agent["rows"]:
            lines.append(f"| {pathlib.PurePath(agent['agent']).name} | {agent['resolution']} | {agent['patches']} | "
                         f"{r['name']} | {r['same']:.1%} | {r['background']:.1%} | {r['other']:.1%} |")
    return "\n".join(lines) + (
        f"\n\nFirst steps of {result['episodes']} validation episodes (seeds from {result['first_seed']}) of each of "
        f"{len(result['tasks'])} tasks, both cameras; a patch shows the body under most of its pixels (the simulator's "
        "segmentation; the gripper's bodies as one thing, the world's geoms as background); keys: the unmerged "
        "agent's (untrained: the same encoder freshly initialised), heads averaged, by cosine; pixels: the patch's "
        "pixels less the view's mean colour; chance: a nearest patch drawn uniformly from the view's others.\n")
