"""Video QA with the RoPE ViT: clips from the demonstrations, training, and the paper's ablation table.

    stmerge-video make --demos data/demos32 --out data/videoqa       # clips and answers, train / test split
    stmerge-video train --data data/videoqa --out runs/videoqa --steps 3000
    stmerge-video evaluate --model runs/videoqa/model --readme docs/video.md

`make` draws clips of the demonstrations' episodes again at the encoder's resolution (`stmerge_eval.data.video_clips`);
`train` fits the answer model (`stmerge_eval.policy.answer_model`: `qwen_vit.VARIANTS["cpu"]` and a 2-layer decoder)
without merging, resumably (`stmerge_eval.policy.train.fit`); `evaluate` answers the held-out clips with every row of
the ablation switched on at inference (training-free) and writes accuracy with 95% intervals, the
paired difference to the baseline, GFLOPs (XLA's count of the compiled call), batch-1 latency per clip
(all rows timed in turn in one run) and the fidelity of the encoder's output to the unmerged one.
`--smoke` runs each at a tiny size (CI).
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from stmerge_eval.arguments import merged_share, nonnegative_int, positive_float, positive_int
from stmerge_eval.data import video_clips as video_data
from stmerge_eval.data.dataset import Dataset, DatasetError
from stmerge_eval.files import atomic_write, publish
from stmerge_eval.policy import answer_model
from stmerge_eval.policy import train as train_lib
from stmerge_eval.presets import VIDEO_SIZES
from stmerge_eval.report import plots
from stmerge_eval.report.files import replace_block
from stmerge_eval.report.stats import wilson
from stmerge_eval.report.timing import machine_info, time_interleaved
from stmerge_jax import checkpoints
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import MergeConfig, MergeSchedule, ablation_configs, keep_ratio_schedule
from stmerge_jax.tuner import mean_cosine

QUESTION_IDS = np.arange(len(video_data.QUESTIONS), dtype=np.int32)
VALID = np.array([[a < len(q.answers) for a in range(video_data.NUM_ANSWERS)] for q in video_data.QUESTIONS])


@dataclasses.dataclass(frozen=True)
class VideoModel:
    """A trained answer model: its sizes, its input format and its parameters."""

    encoder: qwen_vit.Config
    decoder: answer_model.DecoderConfig
    resolution: int
    frames: int
    params: dict | None = None

    def module(self, schedule: MergeSchedule = MergeSchedule(), merge_unit: str = "group",
               prune: tuple[int, int] | None = None) -> answer_model.AnswerModel:
        return answer_model.AnswerModel(self.encoder, self.decoder, len(video_data.QUESTIONS), video_data.NUM_ANSWERS,
                                        schedule, merge_unit, prune)

    def meta(self) -> dict:
        return {"encoder": dataclasses.asdict(self.encoder), "decoder": dataclasses.asdict(self.decoder),
                "resolution": self.resolution, "frames": self.frames,
                "questions": video_data.questions_json()}

    def save(self, path: pathlib.Path) -> None:
        path.mkdir(parents=True)
        checkpoints.save_params(path / "params", self.params)
        atomic_write(path / "model.json", json.dumps(self.meta(), indent=1).encode())


def load_model(path: str | pathlib.Path) -> VideoModel:
    path = pathlib.Path(path)
    if not (path / "model.json").is_file():
        raise ValueError(f"{path} is not a video model directory (no model.json)")
    meta = json.loads((path / "model.json").read_text())
    if meta["questions"] != video_data.questions_json():
        raise ValueError(f"{path} was trained on other questions than this code asks")
    encoder = {**meta["encoder"], "full_attention": tuple(meta["encoder"]["full_attention"])}
    return VideoModel(qwen_vit.Config(**encoder), answer_model.DecoderConfig(**meta["decoder"]), meta["resolution"],
                      meta["frames"], checkpoints.restore_params(path / "params"))


def to_float(video: jax.Array) -> jax.Array:
    """uint8 frames -> float32 in [-1, 1] (as openpi's image inputs)."""
    return video.astype(jnp.float32) / 127.5 - 1.0


def masked_logits(logits: jax.Array) -> jax.Array:
    """Each question's logits over its own answers only (B, Q, A)."""
    return jnp.where(VALID, logits, -jnp.inf)


def predict_fn(module: answer_model.AnswerModel, extras: bool = False):
    """Jitted (params, uint8 video (B, T, R, R, 3)) -> answers int (B, Q), and the model's extras if asked
    (what is timed and counted computes the answers alone)."""

    def predict(params, video):
        questions = jnp.broadcast_to(QUESTION_IDS, (video.shape[0], len(QUESTION_IDS)))
        logits, more = module.apply({"params": params}, to_float(video), questions)
        answers = jnp.argmax(masked_logits(logits), axis=-1)
        return (answers, more) if extras else answers

    return jax.jit(predict)


# -- make --------------------------------------------------------------------------------------------------------
def make_command(args) -> int:
    try:
        demos = Dataset(args.demos)
        train_eps, test_eps = video_data.split_episodes(demos, args.test_seeds)
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"--demos: {e}")
    out = pathlib.Path(args.out)
    settings = {"demos": str(pathlib.Path(args.demos).resolve()), "resolution": args.resolution, "frames": args.frames,
                "clips_per_episode": args.clips_per_episode, "test_seeds": args.test_seeds, "seed": args.seed}
    manifest = out / "videoqa.json"
    if manifest.exists() and json.loads(manifest.read_text())["settings"] != settings:
        raise SystemExit(f"--out: {out} holds clips made with other settings; use a new folder")
    for name, episodes, seed in (("train", train_eps, args.seed), ("test", test_eps, args.seed + 1)):
        if manifest.exists() and name in json.loads(manifest.read_text())["splits"]:
            continue
        split = video_data.make_split(demos, episodes, args.resolution, args.frames, args.clips_per_episode, seed)
        video_data.write_split(out, name, split, settings)
        print(f"{name}: {len(split['video'])} clips from {len(episodes)} episodes")
    return 0


# -- train -------------------------------------------------------------------------------------------------------
def train_command(args) -> int:
    try:
        data = video_data.read_split(args.data, "train")
        settings = json.loads((pathlib.Path(args.data) / "videoqa.json").read_text())["settings"]
    except DatasetError as e:
        raise SystemExit(f"--data: {e}")
    variant, decoder, resolution, frames = VIDEO_SIZES[args.size]
    if (settings["resolution"], settings["frames"]) != (resolution, frames):
        raise SystemExit(f"--data: clips of {settings['frames']} frames at {settings['resolution']} px, but size "
                         f"{args.size!r} needs {frames} frames at {resolution} px")
    config = train_lib.TrainConfig(steps=args.steps, batch_size=args.batch_size, peak_lr=args.lr,
                                   warmup_steps=args.warmup, decay_lr=args.lr * 0.05, shift=0.0, seed=args.seed,
                                   checkpoint_every=args.checkpoint_every, log_every=args.log_every)
    model = VideoModel(qwen_vit.VARIANTS[variant], decoder, resolution, frames)
    module = model.module()
    workdir = pathlib.Path(args.out)
    train_lib.start_run(workdir, {"train": dataclasses.asdict(config), "model": model.meta(),
                                  "data": {"root": os.path.normpath(args.data), "clips": len(data["video"])}})
    final = workdir / "model"
    if (final / "model.json").exists():
        print(f"{final} is finished")
        return 0
    questions = jnp.asarray(QUESTION_IDS)
    sample = jnp.zeros((1, frames, resolution, resolution, 3), jnp.float32)
    params = module.init(jax.random.key(args.seed), sample, questions[None])["params"]

    def loss_fn(params, inputs, rng):
        video, answers = inputs
        logits, _ = module.apply({"params": params}, to_float(video),
                                 jnp.broadcast_to(questions, (video.shape[0], len(questions))))
        logp = jax.nn.log_softmax(masked_logits(logits), axis=-1)
        return -jnp.mean(jnp.take_along_axis(logp, answers[..., None], axis=-1))

    def batches(start):
        index = start
        while True:
            pick = np.random.default_rng([args.seed, index]).integers(0, len(data["video"]), args.batch_size)
            index += 1
            yield jnp.asarray(data["video"][pick]), jnp.asarray(data["answers"][pick])

    params = train_lib.fit(workdir, train_lib.Trainer(loss_fn, config), params, config, batches)
    publish(final, dataclasses.replace(model, params=params).save)
    print(f"model: {final}; curve: {workdir / 'loss.png'}")
    return 0


# -- evaluate ----------------------------------------------------------------------------------------------------
def variants(model: VideoModel, keep: float, layers: list[int], sigma: float, sigma_t: float) -> dict[str, dict]:
    """The rows of the ablation and comparison: name -> schedule, merge unit, pruning, what it is."""
    shape = (1, model.frames, model.resolution, model.resolution, 3)
    groups, _ = qwen_vit.unit_grid(model.encoder, shape, "group")
    tokens, _ = qwen_vit.unit_grid(model.encoder, shape, "token")
    stages = ablation_configs(stride=(2, 2, 2), sigma=sigma, sigma_t=sigma_t)

    def on(config, grid=groups):
        return keep_ratio_schedule(grid, keep, config, layers)

    visual = math.prod(groups)
    rows = {"baseline": {"schedule": MergeSchedule(), "what": "Qwen2.5-VL-style encoder, no merging"}}
    rows.update({
        "ToMe's split on a fixed lattice": {"schedule": on(stages["tome-lattice"]),
                                            "what": "ToMe's alternation frozen into a (1, 1, 2) lattice, no prior"},
        "+ queue partitioning": {"schedule": on(stages["+queues"]), "what": "1 anchor + 7 candidate queues (2x2x2 cells)"},
        "+ spatio-temporal prior": {"schedule": on(stages["+prior"]),
                                    "what": f"Gaussian prior, sigma {sigma} groups, sigma_t {sigma_t} slices"},
        "+ positional correction (ST-Merge)": {"schedule": on(stages["+poscorr"]),
                                               "what": "merged tokens' RoPE: renormalised mean of their sources'"},
        "ST-Merge, single-token units": {"schedule": on(stages["+poscorr"], tokens), "merge_unit": "token",
                                         "what": "patches merged one by one, unmerged before the 2x2 merger"},
        "FastV-style pruning": {"schedule": MergeSchedule(), "prune": (1, max(1, round(keep * visual))),
                                "what": "decoder layer 1 on: each question's most attended visual tokens"},
        "temporal-only merge (TempMe-style)": {"schedule": on(MergeConfig(stride=(2, 1, 1), positional_correction=False)),
                                               "what": "neighbouring slices' groups at one place, no prior"},
    })
    return rows


def accuracy(correct: np.ndarray) -> dict:
    """correct bool (N, Q) -> overall and per-question accuracy with 95% Wilson intervals."""
    n = correct.size
    out = {"accuracy": float(correct.mean()), "ci": list(wilson(int(correct.sum()), n))}
    out["per_question"] = {q.key: float(correct[:, i].mean()) for i, q in enumerate(video_data.QUESTIONS)}
    return out


def paired_difference(correct: np.ndarray, base: np.ndarray) -> tuple[float, float, float]:
    """Accuracy difference to the baseline on the same questions, with a 95% normal interval."""
    d = (correct.astype(np.float64) - base.astype(np.float64)).ravel()
    half = 1.96 * d.std(ddof=1) / math.sqrt(d.size) if d.size > 1 else float("inf")
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def evaluate_command(args) -> int:
    start = time.perf_counter()
    try:
        model = load_model(args.model)
    except ValueError as e:
        raise SystemExit(f"--model: {e}")
    try:
        test = video_data.read_split(args.data, "test")
    except DatasetError as e:
        raise SystemExit(f"--data: {e}")
    if test["video"].shape[1:] != (model.frames, model.resolution, model.resolution, 3):
        raise SystemExit(f"--data: test clips are {test['video'].shape[1:]}, the model reads "
                         f"{(model.frames, model.resolution, model.resolution, 3)}")
    clips = test["video"][:args.clips] if args.clips else test["video"]
    truth = test["answers"][:len(clips)]
    layers = args.layers or [model.encoder.full_attention[0]]
    bad = [layer for layer in layers if layer not in model.encoder.full_attention]
    if bad:
        raise SystemExit(f"--layers {bad}: merging runs in the full-attention layers {list(model.encoder.full_attention)}")
    rows = variants(model, args.keep, layers, args.sigma, args.sigma_t)
    fns, results = {}, []
    base_blocks = None
    sample = jnp.asarray(clips[:1])
    for name, row in tqdm(rows.items(), desc="evaluate", unit="row"):
        module = model.module(row["schedule"], row.get("merge_unit", "group"), row.get("prune"))
        predict = predict_fn(module)
        answers = np.concatenate([np.asarray(predict(model.params, jnp.asarray(clips[i:i + args.batch])))
                                  for i in range(0, len(clips), args.batch)])
        correct = answers == truth
        _, extras = predict_fn(module, extras=True)(model.params, jnp.asarray(clips[:args.batch]))
        blocks = {k: np.asarray(v) for k, v in extras["blocks"].items()}
        if base_blocks is None:
            base_blocks, base_correct = blocks, correct
        analysis = predict.lower(model.params, sample).compile().cost_analysis()
        flops = (analysis[0] if isinstance(analysis, list) else analysis)["flops"]
        fns[name] = lambda predict=predict: predict(model.params, sample)
        tokens = row["schedule"].plan(extras["merge_state"].grid, model.encoder.depth)
        results.append({"name": name, "what": row["what"], "schedule": row["schedule"].to_dict(),
                        "merge_unit": row.get("merge_unit", "group"), "prune": row.get("prune"),
                        "visual_tokens": int(extras["tokens"].shape[1]) if not row.get("prune") else row["prune"][1],
                        "encoder_units": [n for n, _ in tokens] + [tokens[-1][1]],
                        "gflops": flops / 1e9, **accuracy(correct),
                        "difference": paired_difference(correct, base_correct),
                        "fidelity": {k: mean_cosine(v, base_blocks[k]) for k, v in blocks.items()}})
    times = time_interleaved(list(fns.values()), repeats=args.repeats)
    for r, ms in zip(results, times):
        r["ms"], r["speedup"] = ms, times[0] / ms
    result = {"rows": results, "clips": len(clips), "questions": [q.key for q in video_data.QUESTIONS],
              "keep": args.keep, "layers": layers, "sigma": args.sigma, "sigma_t": args.sigma_t,
              "repeats": args.repeats, "model": model.meta(), "majority": majority(truth),
              "seconds": time.perf_counter() - start, "machine": machine_info()}
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


def majority(truth: np.ndarray) -> dict:
    """Accuracy of always giving each question's most common test answer (what chance looks like here)."""
    per = {q.key: float(np.bincount(truth[:, i]).max() / len(truth)) for i, q in enumerate(video_data.QUESTIONS)}
    return {"accuracy": float(np.mean(list(per.values()))), "per_question": per}


def table(result: dict) -> str:
    """The ablation and comparison table (markdown), shaped like the paper's."""
    keys = result["questions"]
    head = ("| method | visual tokens | GFLOPs | ms/clip | speed-up | accuracy (95% CI) | vs baseline (95% CI) | "
            "fidelity | " + " | ".join(keys) + " |")
    lines = [head, "|" + "---|" * (8 + len(keys))]
    depth = result["model"]["encoder"]["depth"]
    for r in result["rows"]:
        d, lo, hi = r["difference"]
        diff = "-" if r["name"] == "baseline" else f"{100 * d:+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f})"
        fidelity = r["fidelity"][f"block{depth - 1:02d}"]
        lines.append(f"| {r['name']} | {r['visual_tokens']} | {r['gflops']:.2f} | {r['ms']:.1f} | {r['speedup']:.2f}x | "
                     f"{100 * r['accuracy']:.1f}% ({100 * r['ci'][0]:.0f}-{100 * r['ci'][1]:.0f}%) | {diff} | "
                     f"{fidelity:.3f} | " + " | ".join(f"{100 * r['per_question'][k]:.0f}%" for k in keys) + " |")
    m = result["majority"]
    lines.append(f"| always the commonest answer | - | - | - | - | {100 * m['accuracy']:.1f}% | - | - | "
                 + " | ".join(f"{100 * m['per_question'][k]:.0f}%" for k in keys) + " |")
    model = result["model"]
    note = (f"\n{result['clips']} held-out clips x {len(keys)} questions ({model['frames']} frames at "
            f"{model['resolution']} px; demonstration seeds never trained on); merging in encoder layer(s) "
            f"{result['layers']} keeps {round(100 * result['keep'])}% of the visual tokens, switched on at "
            "evaluation of a model trained without it; GFLOPs: XLA's count of the compiled batch-1 call (encoder "
            "and answer decoder); ms/clip: median of "
            f"{result['repeats']} batch-1 calls, the rows called in turn; vs baseline: paired difference on the same "
            "questions; fidelity: mean cosine similarity of the encoder's last layer to the baseline's (unmerged "
            f"onto the grid). Evaluation took {result['seconds'] / 60:.0f} min; jax {result['machine']['jax']} on "
            f"{result['machine']['backend']} ({result['machine']['cpu']}), {result['machine']['date']}.\n")
    return "\n".join(lines) + "\n" + note


def write_outputs(result: dict, out: pathlib.Path, stem: str, readme: pathlib.Path | None, plot: pathlib.Path | None):
    out.mkdir(parents=True, exist_ok=True)
    text = table(result)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(text)
    plots.fidelity_curves({r["name"]: r["fidelity"] for r in result["rows"][1:]}, plot or out / f"{stem}.png",
                          title="encoder fidelity to the unmerged baseline, per layer")
    if readme is not None:
        replace_block(readme, "video_ablation", text)
    print(text)


def tables_command(args) -> int:
    try:
        result = json.loads(pathlib.Path(args.results).read_text())
        write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    except (OSError, json.JSONDecodeError, KeyError) as e:
        raise SystemExit(f"--results: {args.results} is not a video evaluation results file ({e!r})")
    return 0


# -- command line ------------------------------------------------------------------------------------------------
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="stmerge-video", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("make", help="clips and answers from a demonstration dataset")
    m.add_argument("--demos", required=True, help="dataset folder (stmerge_eval.data.demos)")
    m.add_argument("--out", required=True, help="video QA folder (created, or completed)")
    m.add_argument("--size", choices=sorted(VIDEO_SIZES), default="cpu", help="the model size whose input the clips are")
    m.add_argument("--clips-per-episode", type=positive_int, default=6)
    m.add_argument("--test-seeds", type=positive_int, default=10, help="each task's highest seeds held out for testing")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--smoke", action="store_true", help="the smoke size, 2 clips per episode, one test seed per task (CI)")
    m.set_defaults(run=make_command)

    t = sub.add_parser("train", help="train the answer model without merging")
    t.add_argument("--data", required=True)
    t.add_argument("--out", required=True, help="run directory (created, or resumed)")
    t.add_argument("--size", choices=sorted(VIDEO_SIZES), default="cpu")
    t.add_argument("--steps", type=positive_int, default=3000)
    t.add_argument("--batch-size", type=positive_int, default=16)
    t.add_argument("--lr", type=positive_float, default=3e-4)
    t.add_argument("--warmup", type=nonnegative_int, default=100)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--checkpoint-every", type=positive_int, default=200)
    t.add_argument("--log-every", type=positive_int, default=20)
    t.add_argument("--smoke", action="store_true", help="the smoke size for 12 steps (CI)")
    t.set_defaults(run=train_command)

    e = sub.add_parser("evaluate", help="the ablation table on the held-out clips")
    e.add_argument("--model", required=True, help="model directory (train's <out>/model)")
    e.add_argument("--data", required=True)
    e.add_argument("--keep", type=merged_share, default=0.3, help="share of the visual tokens kept")
    e.add_argument("--layers", type=int, nargs="+", default=None,
                   help="encoder layers that merge (default: the first full-attention layer)")
    e.add_argument("--sigma", type=positive_float, default=1.0, help="spatial prior scale in groups")
    e.add_argument("--sigma-t", type=positive_float, default=1.0, help="temporal prior scale in slices")
    e.add_argument("--clips", type=nonnegative_int, default=0, help="only the first N test clips (0: all)")
    e.add_argument("--batch", type=positive_int, default=8)
    e.add_argument("--repeats", type=positive_int, default=20, help="timed batch-1 calls per row")
    e.add_argument("--out", default="results")
    e.add_argument("--stem", default="video_ablation")
    e.add_argument("--plot", type=pathlib.Path, help="where to save the fidelity plot")
    e.add_argument("--readme", type=pathlib.Path, help="markdown page whose video_ablation block to refresh (docs/video.md)")
    e.add_argument("--smoke", action="store_true", help="three timed calls per row (CI)")
    e.set_defaults(run=evaluate_command)

    r = sub.add_parser("tables", help="the table and the plot again, from a results file")
    r.add_argument("--results", required=True)
    r.add_argument("--out", default="results")
    r.add_argument("--stem", default="video_ablation")
    r.add_argument("--plot", type=pathlib.Path)
    r.add_argument("--readme", type=pathlib.Path)
    r.set_defaults(run=tables_command)
    args = p.parse_args(argv)
    _check(p, args)
    return args


def _check(p: argparse.ArgumentParser, args) -> None:
    """Exit with a message naming the bad option, before any compute."""
    if getattr(args, "smoke", False):
        smoke = {"make": {"size": "smoke", "test_seeds": 1, "clips_per_episode": 2},
                 "train": {"size": "smoke", "steps": 12, "batch_size": 4, "warmup": 2, "checkpoint_every": 6,
                           "log_every": 2},
                 "evaluate": {"repeats": 3, "batch": 4}}[args.command]
        for name, value in smoke.items():
            setattr(args, name, value)
    if args.command == "make":
        _, _, args.resolution, args.frames = VIDEO_SIZES[args.size]
    if args.command == "train" and not 0 <= args.warmup < args.steps:
        p.error(f"--warmup must be in [0, --steps), got {args.warmup}")
    if args.command in ("evaluate", "tables"):
        path = args.model if args.command == "evaluate" else args.results
        if not pathlib.Path(path).exists():
            p.error(f"--{'model' if args.command == 'evaluate' else 'results'} {path} does not exist")


def main(argv=None) -> int:
    args = parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
