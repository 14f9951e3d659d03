"""Why the spatio-temporal prior costs video QA accuracy: where the moving object's groups go when tokens merge.

On validation clips whose answers name a moving object, the simulator's segmentation
(`video_data.clip_segments`) says which 2 x 2 groups (a slice's 2 frames x 2 x 2 patches) show it. Under
each schedule every such group ends in one token, and the token's other groups say what it was merged with:

  alone        no other group: it kept a token of its own
  with mover   at least one other group that shows the moving object too
  background   every other group shows only background (the table, the room, fixtures)
  mixed        otherwise (the gripper or other objects, never the mover)

"background" is the moving object washed out: its features averaged with table. Beside it, each question's
accuracy on the same clips, so the share can be read against what it costs.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.data import video_clips as video_data
from stmerge_eval.loops.video_qa import accuracy
from stmerge_eval.policy.video_model import VideoModel, predict_fn
from stmerge_eval.report.timing import machine_info
from stmerge_jax.schedule import MergeSchedule, ablation_configs, keep_ratio_schedule

FATES = ("alone", "with mover", "background", "mixed")
# (sigma, sigma_t) of the prior rows: none, equal scales, one axis only, and a prior that lets tokens follow
# motion across slices (wide in time, narrow in space is its opposite)
PRIORS = ((None, None), (0.5, 0.5), (1.0, 1.0), (2.0, 2.0), (4.0, 4.0), (1.0, None), (None, 1.0), (4.0, 0.5),
          (0.5, 4.0))


def schedules(model: VideoModel, stride, layers, keep: float, chosen: tuple | None = None
              ) -> dict[str, tuple[MergeSchedule, dict]]:
    """The rows: the baseline, ToMe as published, and ST-Merge with each prior of PRIORS (and `chosen`, a sweep's
    (sigma, sigma_t)) at one stride, layers and keep."""
    groups = model.grid()
    base = {"stride": list(stride), "layers": list(layers), "keep": keep}
    out = {"baseline": (MergeSchedule(), {"sigma": None, "sigma_t": None, **base, "keep": 1.0}),
           "ToMe (as published)": (model.tome_schedule(keep, layers), {"sigma": None, "sigma_t": None, **base})}
    priors = list(PRIORS) + ([tuple(chosen)] if chosen and tuple(chosen) not in PRIORS else [])
    for sigma, sigma_t in priors:
        config = ablation_configs(stride=tuple(stride), sigma=sigma, sigma_t=sigma_t)["+poscorr"]
        name = ("ST-Merge, no prior" if sigma is None and sigma_t is None else
                f"ST-Merge, sigma {sigma}, sigma_t {sigma_t}") + (" (chosen)" if chosen and (sigma, sigma_t) ==
                                                                  tuple(chosen) else "")
        out[name] = (keep_ratio_schedule(groups, keep, config, layers), {"sigma": sigma, "sigma_t": sigma_t, **base})
    return out


def group_labels(segments: np.ndarray, grid, temporal_patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Per clip and group (raster (t, y, x) over `grid`), whether it shows the mover and whether it shows only
    background: segments uint8 [N, T, R, R] -> (mover bool [N, G], background bool [N, G])."""
    n, frames, side, _ = segments.shape
    t, gy, gx = grid
    if frames != t * temporal_patch or side % gy or side % gx:
        raise ValueError(f"segments {segments.shape} do not tile the groups' grid {grid} "
                         f"({temporal_patch} frames a slice)")
    cells = segments.reshape(n, t, temporal_patch, gy, side // gy, gx, side // gx).transpose(0, 1, 3, 5, 2, 4, 6)
    cells = cells.reshape(n, t * gy * gx, -1)
    return (cells == video_data.MOVER).any(-1), (cells == video_data.BACKGROUND).all(-1)


def fates(source: np.ndarray, mover: np.ndarray, background: np.ndarray) -> dict[str, int]:
    """How many mover groups end in each of `FATES`: source int [N, G] (each group's token), labels [N, G]."""
    counts = dict.fromkeys(FATES, 0)
    for src, mov, bg in zip(source, mover, background):
        for g in np.flatnonzero(mov):
            others = np.flatnonzero(src == src[g])
            others = others[others != g]
            fate = ("alone" if others.size == 0 else "with mover" if mov[others].any() else
                    "background" if bg[others].all() else "mixed")
            counts[fate] += 1
    return counts


def mechanism(model: VideoModel, clips: np.ndarray, truth: np.ndarray, segments: np.ndarray,
              schedules: dict[str, tuple[MergeSchedule, dict]], batch: int) -> dict:
    """Each named schedule's fates of the mover's groups and its accuracy on the clips (uint8 (N, T, R, R, 3),
    answers (N, Q), `segments` of `video_data.clip_segments`). schedules: name -> (schedule, settings to report)."""
    start = time.perf_counter()
    mover, background = group_labels(segments, model.grid(), model.encoder.temporal_patch)
    rows = []
    for name, (schedule, settings) in tqdm(schedules.items(), desc="mechanism", unit="schedule"):
        predict = predict_fn(model.module(schedule, "group"), extras=True)
        answers, sources = [], []
        for i in range(0, len(clips), batch):
            a, extras = predict(model.params, jnp.asarray(clips[i:i + batch]))
            answers.append(np.asarray(a))
            sources.append(np.asarray(extras["merge_state"].source))
        counts = fates(np.concatenate(sources), mover, background)
        total = sum(counts.values())
        rows.append({"name": name, **settings, "tokens": int(extras["merge_state"].num_tokens),
                     "mover_groups": total, "fates": counts,
                     "shares": {k: v / total if total else 0.0 for k, v in counts.items()},
                     **accuracy(np.concatenate(answers) == truth)})
    return {"split": "validation", "clips": len(clips), "groups_per_clip": int(mover.shape[1]),
            "mover_groups_per_clip": float(mover.sum(1).mean()), "background_groups_per_clip":
            float(background.sum(1).mean()), "questions": [q.key for q in video_data.QUESTIONS], "rows": rows,
            "model": model.meta(), "seconds": time.perf_counter() - start, "machine": machine_info()}


def markdown(result: dict) -> str:
    keys = result["questions"]
    lines = [f"{result['clips']} validation clips with a moving object; {result['groups_per_clip']} groups a clip, "
             f"{result['mover_groups_per_clip']:.1f} of them showing the moving object and "
             f"{result['background_groups_per_clip']:.1f} only background, on average. Each mover group's token: "
             "alone (not merged), with another mover group, with background only, or mixed. "
             f"Took {result['seconds'] / 60:.0f} min; jax {result['machine']['jax']} on "
             f"{result['machine']['backend']}, {result['machine']['date']}.", "",
             "| schedule | tokens | " + " | ".join(FATES) + " | accuracy | " + " | ".join(keys) + " |",
             "|" + "---|" * (3 + len(FATES) + len(keys))]
    for r in result["rows"]:
        lines.append(f"| {r['name']} | {r['tokens']} | " + " | ".join(f"{100 * r['shares'][f]:.0f}%" for f in FATES)
                     + f" | {100 * r['accuracy']:.1f}% | " + " | ".join(f"{100 * r['per_question'][k]:.0f}%"
                                                                  for k in keys) + " |")
    return "\n".join(lines) + "\n"
