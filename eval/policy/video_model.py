"""The trained video answer model as a whole: its sizes, input format, parameters, predictions and training.

`answer_model.AnswerModel` is the Flax module (the RoPE ViT and the answer decoder); a `VideoModel` is what a
model directory holds (`model.json`, `params/`), and `train` fits one on video QA clips, resumably
(`policy.train.fit`), without merging.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_eval.data import video_clips as video_data
from stmerge_eval.files import atomic_write, publish
from stmerge_eval.policy import answer_model
from stmerge_eval.policy import train as train_lib
from stmerge_jax import checkpoints
from stmerge_jax.models import qwen_vit
from stmerge_jax.schedule import MergeSchedule, method_schedule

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
               prune: tuple[int, int] | None = None, prefix: str = "merged") -> answer_model.AnswerModel:
        return answer_model.AnswerModel(self.encoder, self.decoder, len(video_data.QUESTIONS), video_data.NUM_ANSWERS,
                                        schedule, merge_unit, prune, prefix)

    def grid(self, merge_unit: str = "group") -> tuple[int, int, int]:
        """The merge units' grid (slices, rows, cols) of one clip."""
        return qwen_vit.unit_grid(self.encoder, (1, self.frames, self.resolution, self.resolution, 3), merge_unit)[0]

    def tome_schedule(self, keep: float, layers) -> MergeSchedule:
        """ToMe as published keeping `keep` of the groups after `layers` (on into the next full-attention layers
        where it must: it removes at most half a layer's tokens)."""
        return method_schedule("tome", self.grid(), keep, layers, depth=self.encoder.depth,
                               mergeable=self.encoder.full_attention)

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


def train(model: VideoModel, data: dict, config: train_lib.TrainConfig, workdir: pathlib.Path,
          data_root: str, devices: int = 1, schedules: Sequence[MergeSchedule] = (),
          init: str | pathlib.Path | None = None, init_encoder: str | pathlib.Path | None = None) -> pathlib.Path:
    """Fit `model` (its params ignored: initialised from config.seed, or the model directory `init` of the same
    architecture, which a fine-tune starts from, or with the encoder of the model directory `init_encoder`, whose
    encoder and input are this one's, and a new decoder) on the clips `data` ({"video", "answers"}) in `workdir`,
    resuming what is there, each batch split over `devices` devices; returns the finished model's directory.
    schedules: with two or more, each batch is trained under one of them, uniformly at random from the step's key
    (one set of weights for every budget); with none, unmerged."""
    schedules = tuple(schedules)
    if len(schedules) == 1 or not all(isinstance(s, MergeSchedule) for s in schedules):
        raise ValueError(f"schedules must be none, or two or more MergeSchedules, got {schedules!r}")
    if init is not None and init_encoder is not None:
        raise ValueError("start from a whole model (init) or from a model's encoder (init_encoder), not both")
    start = None if init is None else load_model(init)
    if start is not None and start.meta() != model.meta():
        raise ValueError(f"{init} is another model ({start.meta()['encoder']}, {start.meta()['decoder']}) than the one "
                         f"to train ({model.meta()['encoder']}, {model.meta()['decoder']})")
    donor = None if init_encoder is None else load_model(init_encoder)
    if donor is not None and (donor.encoder, donor.resolution, donor.frames) != (
            model.encoder, model.resolution, model.frames):
        raise ValueError(f"{init_encoder}'s encoder reads {donor.frames} frames at {donor.resolution} px with "
                         f"{dataclasses.asdict(donor.encoder)}; the model to train needs {model.frames} frames at "
                         f"{model.resolution} px with {dataclasses.asdict(model.encoder)}")
    module = model.module()
    meta = {"train": dataclasses.asdict(config), "model": model.meta(),
            "data": {"root": os.path.normpath(data_root), "clips": len(data["video"])}}
    if schedules:
        meta["random_schedules"] = [s.to_dict() for s in schedules]
    if init is not None:
        meta["init"] = os.path.normpath(init)
    if init_encoder is not None:
        meta["init_encoder"] = os.path.normpath(init_encoder)
    train_lib.start_run(workdir, meta)
    final = workdir / "model"
    if (final / "model.json").exists():
        return final
    questions = jnp.asarray(QUESTION_IDS)
    sample = jnp.zeros((1, model.frames, model.resolution, model.resolution, 3), jnp.float32)
    params = start.params if start is not None else module.init(jax.random.key(config.seed), sample,
                                                                  questions[None])["params"]
    if donor is not None:
        params = {**params, "encoder": donor.params["encoder"]}

    modules = tuple(model.module(s) for s in schedules)

    def loss_fn(params, inputs, rng):
        video, answers = inputs
        asked = jnp.broadcast_to(questions, (video.shape[0], len(questions)))

        def logits_under(m):
            return lambda: m.apply({"params": params}, to_float(video), asked)[0]

        if modules:  # the draw's key is apart from the others: without schedules, batches train as before
            pick = jax.random.randint(jax.random.fold_in(rng, 1), (), 0, len(modules))
            logits = jax.lax.switch(pick, [logits_under(m) for m in modules])
        else:
            logits = logits_under(module)()
        logp = jax.nn.log_softmax(masked_logits(logits), axis=-1)
        return -jnp.mean(jnp.take_along_axis(logp, answers[..., None], axis=-1))

    def batches(start):
        index = start
        while True:
            pick = np.random.default_rng([config.seed, index]).integers(0, len(data["video"]), config.batch_size)
            index += 1
            yield jnp.asarray(data["video"][pick]), jnp.asarray(data["answers"][pick])

    params = train_lib.fit(workdir, train_lib.Trainer(loss_fn, config), params, config, batches, devices=devices)
    publish(final, dataclasses.replace(model, params=params).save)
    return final
