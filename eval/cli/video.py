"""Video QA with the RoPE ViT: clips from the demonstrations, training, and the paper's ablation table.

    stmerge-video make --demos data/demos32 --out data/videoqa       # clips and answers, train / test split
    stmerge-video make --demos data/demos32 --validation-demos data/demos32_val --out data/videoqa  # + validation
    stmerge-video train --data data/videoqa --out runs/videoqa --steps 3000
    stmerge-video train ... --every-budget 0.5 0.3 0.1      # one model for every budget (random schedules)
    stmerge-video train ... --init models/videoqa/model --every-budget 0.5 0.3 0.1 --steps 1000   # as a fine-tune
    stmerge-video evaluate --model runs/videoqa/model --readme docs/video.md
    stmerge-video flops --out docs/results --readme docs/video.md      # Qwen2.5-VL-7B's FLOPs, by the model

`make` draws clips of the demonstrations' episodes again at the encoder's resolution (`stmerge_eval.data.video_clips`);
`train` fits the answer model (`stmerge_eval.policy.answer_model`: `qwen_vit.VARIANTS["cpu"]` and a 2-layer decoder)
without merging, resumably (`stmerge_eval.policy.train.fit`); `evaluate` answers the held-out clips with every row of
the ablation switched on at inference (training-free) and writes accuracy with 95% intervals, the
paired difference to the baseline, GFLOPs (XLA's count of the compiled call), batch-1 latency per clip
(all rows timed in turn in one run) and the fidelity of the encoder's output to the unmerged one.
`flops` gives the FLOPs model's count for Qwen2.5-VL-7B on standard video inputs beside the paper's
(`stmerge_eval.report.paper_scale`). `--smoke` runs each at a tiny size (CI).
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import json
import pathlib
import sys

import numpy as np

from stmerge_eval.arguments import merged_share, nonnegative_int, positive_float, positive_int
from stmerge_eval.cli import devices
from stmerge_eval.data import video_clips as video_data
from stmerge_eval.data.dataset import Dataset, DatasetError
from stmerge_eval.files import atomic_write
from stmerge_eval.loops import video_budgets, video_mechanism, video_qa, video_sweep
from stmerge_eval.policy import train as train_lib
from stmerge_eval.policy import video_model
from stmerge_eval.policy.video_model import VideoModel, load_model
from stmerge_eval.presets import VIDEO_SIZES, apply_smoke
from stmerge_eval.report import paper_scale, plots
from stmerge_eval.report.files import replace_block, write_results
from stmerge_eval.report.results import VideoResults
from stmerge_eval.report.tables import video_table
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import MergeSchedule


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
    jobs = [("train", demos, train_eps, args.seed), ("test", demos, test_eps, args.seed + 1)]
    if args.validation_demos:
        try:
            validation = Dataset(args.validation_demos)
            video_data.check_disjoint(demos, validation)
        except (DatasetError, ValueError) as e:
            raise SystemExit(f"--validation-demos: {e}")
        jobs.append(("validation", validation, list(range(len(validation.episodes))), args.seed + 2))
    for name, source, episodes, seed in jobs:
        if manifest.exists() and name in json.loads(manifest.read_text())["splits"]:
            continue
        split = video_data.make_split(source, episodes, args.resolution, args.frames, args.clips_per_episode, seed)
        video_data.write_split(out, name, split, settings,
                               str(pathlib.Path(args.validation_demos).resolve()) if name == "validation" else None)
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
    schedules = every_budget(model, args.every_budget, args.chosen) if args.every_budget else ()
    workdir = pathlib.Path(args.out)
    try:
        final = video_model.train(model, data, config, workdir, args.data, devices=args.devices, schedules=schedules,
                                  init=args.init, init_encoder=args.init_encoder)
    except ValueError as e:
        raise SystemExit(f"stmerge-video train: {e}")
    print(f"model: {final}; curve: {workdir / 'loss.png'}")
    return 0


def every_budget(model: VideoModel, keeps: list[float], chosen: dict | None) -> list[MergeSchedule]:
    """`video_budgets.budget_schedules` in its order, or exit naming the fault."""
    _check_layers(model, (chosen or video_budgets.default_settings(model))["layers"])
    try:
        return list(video_budgets.budget_schedules(model, keeps, chosen).values())
    except ValueError as e:
        raise SystemExit(f"--every-budget: {e}")


# -- evaluate ----------------------------------------------------------------------------------------------------
def _model_and_split(args, name: str) -> tuple[VideoModel, dict]:
    """--model and the split `name` of --data, checked against each other, or exit naming the fault."""
    model = _load(args.model, "--model")
    return model, _split_for(args, name, model)


def _load(path: str, option: str) -> VideoModel:
    try:
        return load_model(path)
    except ValueError as e:
        raise SystemExit(f"{option}: {e}")


def _split_for(args, name: str, model: VideoModel) -> dict:
    """The split `name` of --data, whose clips `model` reads, or exit naming the fault."""
    try:
        split = video_data.read_split(args.data, name)
    except DatasetError as e:
        hint = " (make it with `stmerge-video make --validation-demos`)" if name == "validation" else ""
        raise SystemExit(f"--data: {e}{hint}")
    if split["video"].shape[1:] != (model.frames, model.resolution, model.resolution, 3):
        raise SystemExit(f"--data: {name} clips are {split['video'].shape[1:]}, the model reads "
                         f"{(model.frames, model.resolution, model.resolution, 3)}")
    return split


def evaluate_command(args) -> int:
    model, split = _model_and_split(args, args.split)
    clips = split["video"][:args.clips] if args.clips else split["video"]
    truth = split["answers"][:len(clips)]
    layers = args.layers or [model.encoder.full_attention[0]]
    _check_layers(model, layers)
    result = video_qa.evaluate(model, clips, truth, args.keep, layers, args.sigma, args.sigma_t, args.batch, args.repeats,
                               devices=args.devices, stride=args.stride, settings=args.settings_source,
                               split=args.split, trained=_how_trained(args.model))
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


def _check_layers(model: VideoModel, layers) -> None:
    bad = [layer for layer in layers if layer not in model.encoder.full_attention]
    if bad:
        raise SystemExit(f"--layers {bad}: merging runs in the full-attention layers {list(model.encoder.full_attention)}")


# -- budgets -----------------------------------------------------------------------------------------------------
def budgets_command(args) -> int:
    models = {}
    for path in args.models:
        model = _load(path, "--models")
        _check_layers(model, (args.chosen or video_budgets.default_settings(model))["layers"])
        label = pathlib.Path(path).resolve().parent.name if pathlib.Path(path).name == "model" else pathlib.Path(path).name
        if label in models:
            raise SystemExit(f"--models: two models are both called {label!r} (name each by its own run directory)")
        models[label] = (model, path)
    split = _split_for(args, args.split, next(iter(models.values()))[0])  # compare checks the others' sizes
    chosen = video_data.spread(range(len(split["video"])), args.clips)
    try:
        result = video_budgets.compare({k: m for k, (m, _) in models.items()}, split["video"][chosen],
                                       split["answers"][chosen], args.keeps, args.chosen, args.batch, args.repeats,
                                       pathlib.Path(args.work), args.split, devices=args.devices, profile=args.profile)
    except ValueError as e:
        raise SystemExit(f"stmerge-video budgets: {e}")
    result["trained"] = {label: _how_trained(path) for label, (_, path) in models.items()}
    out = pathlib.Path(args.out)
    write_results(out, args.stem, result, video_budgets.markdown(result, result["trained"]), args.readme, args.stem)
    plots.cost_curves(video_budgets.curves(result), "share of the visual tokens kept", f"{args.split} accuracy (%)",
                      args.plot or out / f"{args.stem}.png", title="one model for every budget against training-free merging")
    return 0


def _how_trained(model_dir: str) -> str:
    """What the run beside a model directory says of its training (steps, start, random schedules)."""
    run = pathlib.Path(model_dir).parent / "run.json"
    if not run.is_file():
        return "whose training is not recorded (no run.json beside it)"
    try:
        meta = json.loads(run.read_text())
        steps = meta["train"]["steps"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{run}: not the description of a training run ({e!r})")
    how = (f"fine-tuned for {steps} steps from {meta['init']}" if meta.get("init") else
           f"trained for {steps} steps from the encoder of {meta['init_encoder']}" if meta.get("init_encoder") else
           f"trained for {steps} steps")
    drawn = meta.get("random_schedules")
    return f"{how}, each batch under one of {len(drawn)} schedules drawn at random" if drawn else f"{how} without merging"


# -- mechanism ---------------------------------------------------------------------------------------------------
def mechanism_command(args) -> int:
    model, split = _model_and_split(args, "validation")
    entry = json.loads((pathlib.Path(args.data) / "videoqa.json").read_text())["splits"]["validation"]
    if "demos" not in entry:
        raise SystemExit("--data: the manifest does not say which demonstrations its validation split came from "
                         "(make it again with `stmerge-video make --validation-demos`)")
    try:
        demos = Dataset(entry["demos"])
    except DatasetError as e:
        raise SystemExit(f"--data: the validation split's demonstrations: {e}")
    nothing = video_data.QUESTIONS[0].answers.index("nothing")
    moving = video_data.spread(np.flatnonzero(split["answers"][:, 0] != nothing).tolist(), args.clips)
    stride, layers, keep, chosen = (2, 2, 2), [model.encoder.full_attention[0]], 0.3, None
    if args.chosen:
        c = args.chosen
        stride, layers, keep, chosen = c["stride"], list(c["layers"]), c["keep"], (c["sigma"], c["sigma_t"])
    _check_layers(model, layers)
    segments = video_data.clip_segments(demos, split, moving, model.resolution)
    result = video_mechanism.mechanism(model, split["video"][moving], split["answers"][moving], segments,
                                       video_mechanism.schedules(model, stride, layers, keep, chosen), args.batch)
    out = pathlib.Path(args.out)
    write_results(out, args.stem, result, video_mechanism.markdown(result), args.readme, "video_mechanism")
    plots.fates(result, args.plot or out / f"{args.stem}.png",
                title="what the moving object's groups were merged with, and the accuracy")
    return 0


# -- sweep -------------------------------------------------------------------------------------------------------
def sweep_command(args) -> int:
    model, split = _model_and_split(args, "validation")
    chosen = video_data.spread(range(len(split["video"])), args.clips)
    result = video_sweep.sweep(model, split["video"][chosen], split["answers"][chosen], args.batch, pathlib.Path(args.work),
                               args.max_keep, video_sweep.GRIDS[args.grid], devices=args.devices)
    out = pathlib.Path(args.out)
    write_results(out, args.stem, result, video_sweep.markdown(result), args.readme, "video_sweep")
    plots.sweep_points(result, args.plot or out / f"{args.stem}.png",
                       title="validation accuracy of each setting against the tokens kept")
    return 0


def write_outputs(result: VideoResults, out: pathlib.Path, stem: str, readme: pathlib.Path | None,
                  plot: pathlib.Path | None):
    text = video_table(result)
    result.write(out / f"{stem}.json")
    atomic_write(out / f"{stem}.md", text.encode())
    plots.fidelity_curves({r.name: r.fidelity for r in result.rows[1:]}, plot or out / f"{stem}.png",
                          title="encoder fidelity to the unmerged baseline, per layer")
    if readme is not None:
        replace_block(readme, "video_ablation", text)
    print(text)


def tables_command(args) -> int:
    try:
        result = VideoResults.read(args.results)
    except (OSError, ValueError) as e:
        raise SystemExit(f"--results: {e}")
    write_outputs(result, pathlib.Path(args.out), args.stem, args.readme, args.plot)
    return 0


def flops_command(args) -> int:
    result = paper_scale.table(keeps=args.keeps, text_tokens=args.text_tokens)
    write_results(pathlib.Path(args.out), args.stem, result, paper_scale.markdown(result), args.readme, "video_flops")
    return 0


# -- command line ------------------------------------------------------------------------------------------------
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="stmerge-video", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("make", help="clips and answers from a demonstration dataset")
    m.add_argument("--demos", required=True, help="dataset folder (stmerge_eval.data.demos)")
    m.add_argument("--out", required=True, help="video QA folder (created, or completed)")
    m.add_argument("--validation-demos", help="dataset folder of other seeds whose episodes make the validation split "
                                              "(stmerge-demos --first-seed), for `sweep`")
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
    t.add_argument("--every-budget", type=merged_share, nargs="+", metavar="KEEP",
                   help="one model for every budget: each batch unmerged, or ToMe or ST-Merge keeping one of these "
                        "shares, drawn at random")
    t.add_argument("--settings", type=pathlib.Path, help="a sweep results file: ST-Merge's stride, layers and prior "
                                                        "for --every-budget")
    t.add_argument("--init", type=pathlib.Path, help="a model directory of the same size to start from (a fine-tune, "
                                                    "e.g. --every-budget from the unmerged model)")
    t.add_argument("--init-encoder", type=pathlib.Path, help="a model directory whose encoder (of this size) to start "
                                                            "from, with a new decoder (e.g. --size cpu-llm)")
    devices.add_arguments(t, hosts=True)
    t.add_argument("--smoke", action="store_true", help="the smoke size for 12 steps (CI)")
    t.set_defaults(run=train_command)

    e = sub.add_parser("evaluate", help="the ablation table on the held-out clips")
    e.add_argument("--model", required=True, help="model directory (train's <out>/model)")
    e.add_argument("--data", required=True)
    e.add_argument("--settings", type=pathlib.Path,
                   help="a sweep results file (`sweep`): its chosen keep, layers, sigma, sigma_t and stride")
    e.add_argument("--keep", type=merged_share, help="share of the visual tokens kept (default 0.3)")
    e.add_argument("--layers", type=int, nargs="+", default=None,
                   help="encoder layers that merge (default: the first full-attention layer)")
    e.add_argument("--sigma", type=positive_float, help="spatial prior scale in groups (default 1)")
    e.add_argument("--sigma-t", type=positive_float, help="temporal prior scale in slices (default 1)")
    e.add_argument("--stride", type=positive_int, nargs=3, help="ST-Merge's anchor stride t y x (default 2 2 2)")
    e.add_argument("--split", choices=("test", "validation"), default="test",
                   help="the clips to answer (validation: to look before the test table is measured once)")
    e.add_argument("--clips", type=nonnegative_int, default=0, help="only the first N clips of the split (0: all)")
    e.add_argument("--batch", type=positive_int, default=8)
    e.add_argument("--repeats", type=positive_int, default=20, help="timed batch-1 calls per row")
    _output_arguments(e, "video_ablation", "video_ablation")
    devices.add_arguments(e, hosts=False)
    e.add_argument("--smoke", action="store_true", help="three timed calls per row (CI)")
    e.set_defaults(run=evaluate_command)

    w = sub.add_parser("sweep", help="choose ST-Merge's settings on the validation split")
    _validation_arguments(w, "video_sweep")
    w.add_argument("--max-keep", type=merged_share, default=0.3, help="the chosen setting keeps at most this share")
    w.add_argument("--clips", type=nonnegative_int, default=0,
                   help="N validation clips evenly spread over the split (0: all)")
    w.add_argument("--grid", choices=sorted(video_sweep.GRIDS), default="full", help="the values each stage tries")
    w.add_argument("--work", default="runs/video_sweep", help="folder of each scored setting's answers (resumes)")
    devices.add_arguments(w, hosts=False)
    w.add_argument("--smoke", action="store_true", help="the first 8 validation clips (CI)")
    w.set_defaults(run=sweep_command)

    h = sub.add_parser("mechanism", help="where the moving object's groups go when tokens merge (validation)")
    _validation_arguments(h, "video_mechanism")
    h.add_argument("--settings", type=pathlib.Path, help="a sweep results file: its stride, layers, keep and prior")
    h.add_argument("--clips", type=positive_int, default=300,
                   help="N validation clips with a moving object, evenly spread over the split")
    h.add_argument("--smoke", action="store_true", help="the first 4 clips (CI)")
    h.set_defaults(run=mechanism_command)

    b = sub.add_parser("budgets", help="models under ToMe and ST-Merge at several keeps, paired on the same clips")
    b.add_argument("--models", required=True, nargs="+",
                   help="model directories, all of one size; the first is the reference (e.g. the training-free one)")
    b.add_argument("--data", required=True)
    b.add_argument("--split", choices=("validation", "test"), default="validation",
                   help="the clips to answer (test: once, after everything was chosen on validation)")
    b.add_argument("--keeps", type=merged_share, nargs="+", default=[0.5, 0.3, 0.1])
    b.add_argument("--settings", type=pathlib.Path, help="a sweep results file: ST-Merge's stride, layers and prior")
    b.add_argument("--clips", type=nonnegative_int, default=0, help="N clips evenly spread over the split (0: all)")
    b.add_argument("--batch", type=positive_int, default=8)
    b.add_argument("--repeats", type=positive_int, default=20,
                   help="timed batch-1 calls per schedule (and as many calls of --batch clips)")
    b.add_argument("--profile", action="store_true",
                   help="also XLA's per-op times of each schedule's batch-1 call, by category")
    b.add_argument("--work", default="runs/video_budgets", help="folder of each model's scored answers (resumes)")
    _output_arguments(b, "video_budgets")
    devices.add_arguments(b, hosts=False)
    b.add_argument("--smoke", action="store_true", help="the first clips, three timed calls (CI)")
    b.set_defaults(run=budgets_command)

    f = sub.add_parser("flops", help="Qwen2.5-VL-7B's FLOPs on standard video inputs, by the FLOPs model")
    f.add_argument("--keeps", type=merged_share, nargs="+", default=[0.5, 0.3], help="shares of visual tokens kept")
    f.add_argument("--text-tokens", type=nonnegative_int, default=64, help="prompt tokens beside the video")
    f.add_argument("--out", default="results")
    f.add_argument("--stem", default="video_flops_7b")
    f.add_argument("--readme", type=pathlib.Path, help="markdown page whose video_flops block to refresh")
    f.set_defaults(run=flops_command)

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


def _validation_arguments(p: argparse.ArgumentParser, stem: str) -> None:
    """The options `sweep` and `mechanism` share: the model, the folder with a validation split, the outputs."""
    p.add_argument("--model", required=True, help="model directory (train's <out>/model)")
    p.add_argument("--data", required=True, help="video QA folder with a validation split")
    p.add_argument("--batch", type=positive_int, default=8)
    _output_arguments(p, stem, stem)


def _output_arguments(p: argparse.ArgumentParser, stem: str, block: str | None = None) -> None:
    """Where a command writes: the results folder and stem, the picture, the docs page whose block it fills (`block`,
    or the one named as the stem)."""
    p.add_argument("--out", default="results")
    p.add_argument("--stem", default=stem)
    p.add_argument("--plot", type=pathlib.Path, help="where to save the picture (default <out>/<stem>.png)")
    p.add_argument("--readme", type=pathlib.Path, help=f"markdown page whose {block or '<stem>'} block to refresh "
                                                       "(docs/video.md)")


def _check(p: argparse.ArgumentParser, args) -> None:
    """Exit with a message naming the bad option, before any compute."""
    if getattr(args, "smoke", False):
        apply_smoke(args, f"video {args.command}")
    if args.command == "make":
        _, _, args.resolution, args.frames = VIDEO_SIZES[args.size]
    if args.command == "train" and not 0 <= args.warmup < args.steps:
        p.error(f"--warmup must be in [0, --steps), got {args.warmup}")
    if args.command == "train":
        devices.start(p, args, args.batch_size)
    if args.command in ("mechanism", "train", "budgets"):
        if args.command == "train" and args.init and args.init_encoder:
            p.error("--init starts from a whole model, --init-encoder from a model's encoder: give one")
        if args.command == "train" and args.settings and not args.every_budget:
            p.error("--settings is for --every-budget's ST-Merge schedules; give --every-budget too")
        args.chosen = _read_settings(p, args.settings)[0] if args.settings else None
    if args.command == "evaluate":
        _settings(p, args)
    if args.command in ("evaluate", "sweep", "budgets"):
        devices.start(p, args, args.batch)
    if args.command in ("evaluate", "sweep", "tables"):
        option = "results" if args.command == "tables" else "model"
        if not pathlib.Path(getattr(args, option)).exists():
            p.error(f"--{option} {getattr(args, option)} does not exist")


def _settings(p: argparse.ArgumentParser, args) -> None:
    """evaluate's ST-Merge settings: from --settings (a sweep's choice) or the options, never both."""
    given = [k for k in ("keep", "layers", "sigma", "sigma_t", "stride") if getattr(args, k) is not None]
    if args.settings is None:
        defaults = {"keep": 0.3, "sigma": 1.0, "sigma_t": 1.0, "stride": (2, 2, 2)}
        for k, v in defaults.items():
            setattr(args, k, tuple(getattr(args, k)) if k == "stride" and getattr(args, k) else
                    getattr(args, k) if getattr(args, k) is not None else v)
        args.settings_source = "set by hand"
        return
    if given:
        p.error(f"--settings gives keep, layers, sigma, sigma_t and stride: drop {['--' + k.replace('_', '-') for k in given]}")
    chosen, args.settings_source = _read_settings(p, args.settings)
    for k, v in chosen.items():
        setattr(args, k, list(v) if k == "layers" else v)


def _read_settings(p: argparse.ArgumentParser, path: pathlib.Path) -> tuple[dict, str]:
    """The chosen settings of a sweep results file and where they came from, or exit naming the fault."""
    try:
        result = json.loads(path.read_text())
        if not isinstance(result, dict) or result.get("split") != "validation":
            raise ValueError(f"it was measured on split {result.get('split') if isinstance(result, dict) else None!r}, "
                             "not on validation")
        chosen = video_sweep.settings_of(result.get("chosen"))
    except (OSError, json.JSONDecodeError, ValueError) as e:
        p.error(f"--settings {path}: {e}")
    return chosen, f"chosen on {result['clips']} validation clips by `stmerge-video sweep` ({path.name})"


def main(argv=None) -> int:
    args = parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
