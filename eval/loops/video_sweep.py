"""Choosing video QA's merge settings on the validation split, so that the test table is measured once with them.

The settings of ST-Merge (all stages: queues, prior, positional correction) that the paper leaves to its
user are swept on validation clips (demonstrations of seeds neither trained on nor tested,
`stmerge-video make --validation-demos`), in three stages, each at the best of the one before:

  prior     sigma (groups) x sigma_t (slices), None: no prior on that axis; stride (2, 2, 2), the first
            full-attention layer, keep 0.3
  layout    anchor stride x the full-attention layers that merge
  keep      the chosen setting, and the same without its prior, at several keeps (the picture's curves)

The chosen setting is the most accurate one keeping at most `max_keep` of the visual tokens (ties: the first
in sweep order). Merging single tokens is not swept: it leaves the decoder every token (the test table has
it as its own row). Accuracy and the encoder's FLOPs (the FLOPs model) only; the test table times the rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import time

import numpy as np
from tqdm import tqdm

from stmerge_eval.files import atomic_write, npz_bytes
from stmerge_eval.loops.video_qa import accuracy, answers_of
from stmerge_eval.parallel import DataParallel
from stmerge_eval.policy.video_model import VideoModel, predict_fn
from stmerge_eval.report.stats import paired_difference
from stmerge_eval.report.timing import machine_info
from stmerge_jax.flops import rope_vit_flops
from stmerge_jax.schedule import MergeSchedule, ablation_configs, keep_ratio_schedule


@dataclasses.dataclass(frozen=True)
class Grid:
    """The values each stage tries (sigma in groups, sigma_t in slices, None: no prior on that axis)."""

    sigmas: tuple[float | None, ...] = (0.5, 1.0, 2.0, 4.0, None)
    sigmas_t: tuple[float | None, ...] = (0.5, 1.0, 2.0, 4.0, None)
    strides: tuple[tuple[int, int, int], ...] = ((2, 2, 2), (1, 2, 2), (4, 1, 1), (4, 2, 2))
    keeps: tuple[float, ...] = (0.5, 0.3, 0.2, 0.1)


GRIDS = {"full": Grid(), "smoke": Grid(sigmas=(1.0, None), sigmas_t=(1.0,), strides=((2, 2, 2),), keeps=(0.3,))}
DEFAULT_STRIDE, DEFAULT_KEEP = (2, 2, 2), 0.3
SETTING_KEYS = ("sigma", "sigma_t", "stride", "layers", "keep")


def layer_sets(model: VideoModel) -> tuple[tuple[int, ...], ...]:
    """The layouts' merge layers: the first full-attention layer, the second, both."""
    first, second = model.encoder.full_attention[:2]
    return (first,), (second,), (first, second)


@dataclasses.dataclass(frozen=True)
class Setting:
    """One point of the sweep: ST-Merge (all stages) with these settings, or ToMe as published ("tome")."""

    sigma: float | None
    sigma_t: float | None
    stride: tuple[int, int, int]
    layers: tuple[int, ...]
    keep: float
    method: str = "st-merge"

    def key(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def schedule(self, model: VideoModel) -> MergeSchedule:
        """ValueError where the keep is out of reach of the stride in these layers."""
        if self.method == "tome":
            return model.tome_schedule(self.keep, self.layers)
        config = ablation_configs(stride=self.stride, sigma=self.sigma, sigma_t=self.sigma_t)["+poscorr"]
        return keep_ratio_schedule(model.grid(), self.keep, config, self.layers)


def settings_of(chosen: dict) -> dict:
    """The chosen settings of a sweep results file, checked: sigma, sigma_t, stride, layers, keep."""
    if not isinstance(chosen, dict) or sorted(chosen) != sorted(SETTING_KEYS):
        raise ValueError(f"chosen settings must have exactly the keys {sorted(SETTING_KEYS)}, got {chosen!r}")
    return {**chosen, "stride": tuple(chosen["stride"]), "layers": tuple(chosen["layers"])}


def _score(model: VideoModel, schedule: MergeSchedule, clips, truth, batch, parallel, placed) -> np.ndarray:
    predict = predict_fn(model.module(schedule, "group"))
    return answers_of(predict, placed, clips, batch, parallel) == truth


def sweep(model: VideoModel, clips: np.ndarray, truth: np.ndarray, batch: int, work: pathlib.Path,
          max_keep: float = 0.3, grid: Grid = Grid(), devices: int = 1) -> dict:
    """The three stages on the validation clips (uint8 (N, T, R, R, 3), answers (N, Q)); every scored setting's
    correct answers are kept in `work` (a rerun on the same clips scores only what is missing), the results returned."""
    if not 0.0 < max_keep <= 1.0:
        raise ValueError(f"max_keep must be a fraction in (0, 1], got {max_keep!r}")
    start = time.perf_counter()
    parallel = DataParallel(devices)
    parallel.check_batches(len(clips), batch)
    placed = parallel.replicate(model.params)
    groups = model.grid()
    work.mkdir(parents=True, exist_ok=True)
    # one cache per set of clips: the answers of other clips never stand in for these
    fingerprint = hashlib.sha256(clips[:, :, ::7, ::7].tobytes() + truth.tobytes()).hexdigest()[:16]
    cache_path = work / f"sweep_answers_{fingerprint}.npz"
    cache = dict(np.load(cache_path)) if cache_path.exists() else {}
    bar = tqdm(desc="sweep", unit="setting")

    def correct_of(key: str, schedule: MergeSchedule) -> np.ndarray:
        if key not in cache or cache[key].shape != truth.shape:
            cache[key] = _score(model, schedule, clips, truth, batch, parallel, placed)
            atomic_write(cache_path, npz_bytes(cache))  # a killed sweep keeps every setting it scored
        bar.update()
        return cache[key]

    base = correct_of("baseline", MergeSchedule())
    rows: list[dict] = []

    def run(stage: str, setting: Setting) -> dict | None:
        try:
            schedule = setting.schedule(model)
        except ValueError as e:
            rows.append({"stage": stage, **dataclasses.asdict(setting), "out_of_reach": str(e)})
            return None
        correct = correct_of(setting.key(), schedule)
        score = accuracy(correct)
        tokens = schedule.plan(groups, model.encoder.depth)[-1][1]
        flops = rope_vit_flops(model.encoder, groups, model.encoder.merge_size**2, schedule)["total"]
        row = {"stage": stage, **dataclasses.asdict(setting), "tokens": int(tokens),
               "kept": tokens / math.prod(groups), "encoder_gflops": flops / 1e9, **score,
               "difference": list(paired_difference(correct, base))}
        rows.append(row)
        return row

    def best(stage_rows: list[dict | None]) -> dict:
        fitting = [r for r in stage_rows if r is not None and r["kept"] <= max_keep + 1e-9]
        if not fitting:
            raise ValueError(f"no setting of the sweep keeps at most {max_keep} of the tokens")
        return max(fitting, key=lambda r: r["accuracy"])  # max keeps the first of equals

    default_layers = layer_sets(model)[0]
    prior = best([run("prior", Setting(s, t, DEFAULT_STRIDE, default_layers, DEFAULT_KEEP))
                  for s in grid.sigmas for t in grid.sigmas_t])
    layout = best([run("layout", Setting(prior["sigma"], prior["sigma_t"], stride, layers, DEFAULT_KEEP))
                   for stride in grid.strides for layers in layer_sets(model)])
    chosen = {k: layout[k] for k in SETTING_KEYS}
    for keep in grid.keeps:
        run("keep", Setting(layout["sigma"], layout["sigma_t"], layout["stride"], layout["layers"], keep))
        run("keep, no prior", Setting(None, None, layout["stride"], layout["layers"], keep))
        run("keep, ToMe as published", Setting(None, None, layout["stride"], layout["layers"], keep, "tome"))
    bar.close()
    return {"split": "validation", "clips": len(clips), "questions": int(truth.shape[1]), "max_keep": max_keep,
            "baseline": accuracy(base), "chosen": chosen, "chosen_accuracy": layout["accuracy"],
            "rows": rows, "model": model.meta(), "seconds": time.perf_counter() - start, "machine": machine_info()}


def _label(row: dict) -> str:
    return "none" if row is None else f"{row:g}"


def markdown(result: dict) -> str:
    """The sweep as a table (every setting scored, in sweep order) and the chosen setting."""
    base = result["baseline"]["accuracy"]
    lines = [f"{result['clips']} validation clips x {result['questions']} questions (demonstration seeds neither "
             f"trained on nor tested); baseline {100 * base:.1f}%; chosen: the most accurate setting keeping at most "
             f"{100 * result['max_keep']:.0f}% of the visual tokens, at each stage the best of the one before. "
             f"Encoder GFLOPs: the FLOPs model. Sweep took {result['seconds'] / 60:.0f} min; "
             f"jax {result['machine']['jax']} on {result['machine']['backend']}, {result['machine']['date']}.", "",
             "| stage | method | sigma | sigma_t | stride | layers | keep | tokens | encoder GFLOPs | accuracy | "
             "vs baseline (95% CI) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        head = (f"| {r['stage']} | {r['method']} | {_label(r['sigma'])} | {_label(r['sigma_t'])} | "
                f"{tuple(r['stride'])} | {list(r['layers'])} | {r['keep']:g} |")
        if "out_of_reach" in r:
            lines.append(f"{head} out of reach | | | |")
            continue
        d = r["difference"]
        lines.append(f"{head} {r['tokens']} | {r['encoder_gflops']:.3f} | {100 * r['accuracy']:.1f}% | "
                     f"{100 * d[0]:+.1f} ({100 * d[1]:+.1f}, {100 * d[2]:+.1f}) |")
    c = result["chosen"]
    lines += ["", f"Chosen: sigma {_label(c['sigma'])}, sigma_t {_label(c['sigma_t'])}, stride {tuple(c['stride'])}, "
                  f"layers {list(c['layers'])}, keep {c['keep']:g} ({100 * result['chosen_accuracy']:.1f}% on validation)."]
    return "\n".join(lines) + "\n"
