"""Training a pi0.5-style agent on demonstrations: openpi's flow-matching loss, AdamW, resumable checkpoints.

As openpi's `pi05_libero` fine-tuning, scaled to this CPU: AdamW (b2 0.95) with linear warm-up and
cosine decay, gradient clipping by global norm, an exponential moving average of the weights (the
agent keeps the average; its decay warms up, `ema_decay`), action chunks of the model's horizon. Three things differ on purpose:
action steps past an episode's end are left out of the loss (openpi repeats the last action and
learns it), and the geometric augmentation is a random shift (openpi crops 95% and rotates by up
to 5 degrees); as in openpi, the wrist camera is never moved, and nothing gets colour jitter.

A run lives in one directory:
  run.json            what the run is (configs, data, initial agent); a rerun must match it
  checkpoints/<step>  orbax checkpoints of params, optimiser state and average (the last few)
  metrics.jsonl       step, loss, learning rate, gradient norm, samples/s, training time so far (s), every
                      `log_every` steps
  loss.png            the training curve
  snapshots/<step>/   the agent (its weights' average) every `snapshot_every` steps, if asked: the points of
                      a learning curve (`stmerge-vla curve`)
  agent/              the finished agent (`stmerge_eval.policy.agent`)
A run that is killed continues from its last checkpoint when started again and ends with the same
parameters as one that was never interrupted: batch i, its augmentation and its noise depend only
on (seed, i).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from collections.abc import Callable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm import tqdm

from stmerge_eval import files
from stmerge_eval.data.dataset import Dataset
from stmerge_eval.data.tokenizer import SentencePieceTokenizer
from stmerge_eval.parallel import DataParallel, is_main
from stmerge_eval.policy.agent import CAMERAS, STATE_DIM, Agent, Quantiles, load_agent, model_config
from stmerge_eval.policy.key_objective import grouping_loss
from stmerge_eval.presets import MERGE_LAYERS
from stmerge_eval.report import plots
from stmerge_jax.models import pi05
from stmerge_jax.schedule import MergeSchedule


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (openpi's names where it has them)."""

    steps: int = 6000
    batch_size: int = 32
    peak_lr: float = 3e-4
    warmup_steps: int = 300
    decay_lr: float = 1.5e-5
    weight_decay: float = 1e-4
    clip_gradient_norm: float = 1.0
    ema_decay: float = 0.999
    noise_samples: int = 1  # (noise, time) pairs per example (`Pi05.compute_loss`); 1 is openpi's
    shift: float = 0.025  # largest random shift of a non-wrist camera, as a share of its resolution (openpi's crop)
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 20

    def __post_init__(self):
        for name in ("steps", "batch_size", "noise_samples", "checkpoint_every", "keep_checkpoints", "log_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if isinstance(self.warmup_steps, bool) or not isinstance(self.warmup_steps, int) or \
                not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"warmup_steps must be an int in [0, steps={self.steps}), got {self.warmup_steps!r}")
        for name in ("peak_lr", "decay_lr", "weight_decay", "clip_gradient_norm", "ema_decay", "shift"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.peak_lr <= 0 or self.decay_lr > self.peak_lr or self.ema_decay >= 1 or self.shift >= 0.5:
            raise ValueError(f"need peak_lr > 0, decay_lr <= peak_lr, ema_decay < 1, shift < 0.5; got {self.peak_lr}, "
                             f"{self.decay_lr}, {self.ema_decay}, {self.shift}")

    def schedule(self) -> optax.Schedule:
        return optax.warmup_cosine_decay_schedule(0.0, self.peak_lr, self.warmup_steps, self.steps, self.decay_lr)

    def optimizer(self) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(self.clip_gradient_norm),
                           optax.adamw(self.schedule(), b1=0.9, b2=0.95, weight_decay=self.weight_decay))


def new_agent(base: pi05.Pi05Config, data: Dataset, max_len: int, seed: int = 0,
              discrete_state: bool = False) -> Agent:
    """A freshly initialised agent for `data`: the shipped SentencePiece prompt tokenizer, the data's state and
    action quantiles, its resolution; discrete_state: the state in the prompt (pi0.5's default) or not (openpi's
    pi05_libero)."""
    tokenizer = SentencePieceTokenizer.load(max_len, discrete_state)
    for prompt in data.language.values():  # a prompt too long for max_len is found now, not mid-training
        tokenizer.encode([prompt], np.zeros((1, STATE_DIM)))
    states, labels = data.all_states_and_labels()
    policy = pi05.Pi05(model_config(base, data.resolution, tokenizer.vocab_size, max_len))
    return Agent(policy, policy.init(jax.random.key(seed)), tokenizer, Quantiles.of(states), Quantiles.of(labels))


def augment(rng: jax.Array, images: dict[str, jax.Array], max_shift: int) -> dict[str, jax.Array]:
    """Each image of every camera but the wrists' moved by up to `max_shift` pixels (see `shift_images`).

    openpi leaves its wrist cameras' geometry alone too: where the object sits in the wrist view says
    how far the hand is off it, which a shift would blur (about a centimetre a pixel here at 32 px).
    """
    keys = jax.random.split(rng, len(images))
    return {k: v if "wrist" in k else shift_images(r, v, max_shift) for r, (k, v) in zip(keys, sorted(images.items()))}


def shift_images(rng: jax.Array, images: jax.Array, max_shift: int) -> jax.Array:
    """Each image [B, H, W, C] moved by its own random (dy, dx) in [-max_shift, max_shift], edges repeated."""
    if max_shift == 0:
        return images
    b, h, w, _ = images.shape
    padded = jnp.pad(images, ((0, 0), (max_shift, max_shift), (max_shift, max_shift), (0, 0)), mode="edge")
    offsets = jax.random.randint(rng, (b, 2), 0, 2 * max_shift + 1)
    return jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (h, w, im.shape[-1])))(padded, offsets)


class Trainer:
    """The jitted training step for a loss: AdamW with clipping, and the weights' moving average.

    loss_fn(params, inputs, rng) -> scalar; `inputs` is whatever the caller's batches hold (a pytree).
    """

    def __init__(self, loss_fn: Callable, config: TrainConfig):
        self.loss_fn, self.config = loss_fn, config
        self.tx = config.optimizer()
        self.step = jax.jit(self._step, donate_argnums=0)

    def init_state(self, params) -> dict:
        # copies: the step donates its state, and the caller's arrays must outlive it
        params = jax.tree.map(jnp.array, params)
        return {"params": params, "opt_state": self.tx.init(params), "ema": jax.tree.map(jnp.array, params)}

    def _step(self, state, inputs, rng, step):
        loss, grads = jax.value_and_grad(self.loss_fn)(state["params"], inputs, rng)
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        d = ema_decay(self.config.ema_decay, step)
        ema = jax.tree.map(lambda e, p: d * e + (1 - d) * p, state["ema"], params)
        return {"params": params, "opt_state": opt_state, "ema": ema}, {"loss": loss,
                                                                        "grad_norm": optax.tree_utils.tree_norm(grads)}


def ema_decay(decay: float, step) -> jax.Array:
    """The average's decay at a (1-based) step, warmed up as (1 + step) / (10 + step) until it reaches `decay`.

    A fixed 0.999 would keep 0.999^n of the initial weights after n steps: 74% after a 300-step
    fine-tune, whose average then scored a loss of 0.24 where its weights scored 0.076.
    """
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


class AgentLoss:
    """openpi's flow-matching loss of an agent on dataset batches, with the camera shift augmentation.

    schedules: with two or more, each batch is trained under one of them (the agent's weights under each merge
    schedule, uniformly at random from the step's key): one set of weights for every budget. With none, the agent's
    own schedule.
    """

    def __init__(self, agent: Agent, config: TrainConfig, schedules: Sequence[MergeSchedule] = (),
                 key_objective: float = 0.0):
        schedules = tuple(schedules)
        if len(schedules) == 1 or not all(isinstance(s, MergeSchedule) for s in schedules):
            raise ValueError(f"schedules must be none, or two or more MergeSchedules, got {schedules!r}")
        if not key_objective >= 0:
            raise ValueError(f"key_objective must be a weight >= 0, got {key_objective!r}")
        self.agent, self.config, self.key_objective = agent, config, float(key_objective)
        self.unmerged = agent.with_config(schedule=MergeSchedule()).policy
        self.max_shift = round(config.shift * agent.resolution)
        self.policies = tuple(agent.with_config(schedule=s).policy for s in schedules)

    def __call__(self, params, inputs, rng):
        obs, actions, weight = inputs[:3]
        grouping = self._grouping(params, obs, inputs[3]) if self.key_objective else 0.0  # before the shift
        shift_rng, loss_rng = jax.random.split(rng)
        obs = obs.replace(images=augment(shift_rng, obs.images, self.max_shift))

        def loss_under(policy):
            return lambda: policy.compute_loss(params, loss_rng, obs, actions, train=True,
                                               noise_samples=self.config.noise_samples)  # [B, H]

        if self.policies:  # the draw's key is apart from the others: without schedules, batches train as before
            pick = jax.random.randint(jax.random.fold_in(rng, 1), (), 0, len(self.policies))
            per_step = jax.lax.switch(pick, [loss_under(p) for p in self.policies])
        else:
            per_step = loss_under(self.agent.policy)()
        return jnp.sum(per_step * weight) / jnp.maximum(jnp.sum(weight), 1.0) + self.key_objective * grouping

    def _grouping(self, params, obs, things):
        """`key_objective.grouping_loss` of the unmerged SigLIP's keys in the layers that merge, averaged."""
        keys = self.unmerged.image_keys(params, obs)
        views = things.reshape((-1,) + things.shape[2:])
        return sum(grouping_loss(keys[i].reshape((-1,) + keys[i].shape[2:]), views) for i in MERGE_LAYERS) / len(
            MERGE_LAYERS)

    def inputs(self, batch: dict) -> tuple:
        """A dataset batch as the model's observation, normalised action targets and loss weights [B, H]; with the
        key objective, also what each patch of the prefix cameras shows, int [B, C, N]."""
        agent = self.agent
        obs = agent.observation({"agentview": batch["agentview"], "wrist": batch["wrist"]}, batch["state"],
                                batch["prompt"])
        weight = jnp.asarray(~batch["action_is_pad"], jnp.float32)
        out = (obs, jnp.asarray(agent.model_actions(batch["actions"])), weight)
        if not self.key_objective:
            return out
        scene = {key: name for name, key in CAMERAS.items()}
        things = np.stack([batch[f"{scene[k]}_things"] for k in agent.policy.config.prefix_cameras], axis=1)
        return out + (jnp.asarray(things.reshape(things.shape[:2] + (-1,)), jnp.int32),)


def describe(agent: Agent, config: TrainConfig, data: Dataset, init: str | None,
             schedules: Sequence[MergeSchedule] = (), key_objective: float = 0.0) -> dict:
    """What identifies a run: a rerun in the same directory must describe itself the same way."""
    out = {"train": dataclasses.asdict(config), "model": agent.policy.config.to_dict(), "agent": agent.meta(),
           "data": {"root": data.source, "episodes": len(data),
                    "resolution": data.resolution}, "init": init}
    if schedules:
        out["random_schedules"] = [s.to_dict() for s in schedules]
    if key_objective:
        out["key_objective"] = key_objective
    return out


# How often a run saves itself, not what it computes: a resumed run may change them.
SAVING = ("train.checkpoint_every", "train.keep_checkpoints")


def _differences(before: dict, now: dict, prefix: str = "") -> list[str]:
    """The dotted names of the settings that differ (one level into each section)."""
    out = []
    for k in sorted(set(before) | set(now)):
        a, b = before.get(k), now.get(k)
        if a != b:
            nested = not prefix and isinstance(a, dict) and isinstance(b, dict)
            out += _differences(a, b, f"{k}.") if nested else [prefix + k]
    return out


def _check_run(workdir: pathlib.Path, description: dict) -> None:
    path = workdir / "run.json"
    description = json.loads(json.dumps(description))  # compared as JSON reads it back (tuples are lists)
    before = json.loads(path.read_text()) if path.exists() else None
    if before is not None:
        diff = [d for d in _differences(before, description) if d not in SAVING]
        if diff:
            raise ValueError(f"{workdir} holds a run with other settings ({', '.join(diff)} differ); "
                             "use a new directory or the same settings")
    if before != description and is_main():  # new, or resumed saving at another interval
        files.atomic_write(path, json.dumps(description, indent=1).encode())


def read_metrics(workdir: str | pathlib.Path) -> list[dict]:
    """The metrics a run has logged so far (metrics.jsonl's rows)."""
    return _metrics(pathlib.Path(workdir) / "metrics.jsonl", upto=None)


def _metrics(path: pathlib.Path, upto: int | None) -> list[dict]:
    """The logged metrics up to step `upto` (a resumed run drops what its lost steps logged)."""
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if upto is None or r["step"] <= upto]


def train(agent: Agent, data: Dataset, config: TrainConfig, workdir: str | pathlib.Path, *, init: str | None = None,
          on_step: Callable[[int], None] | None = None, progress: bool = True,
          snapshot_every: int | None = None, devices: int = 1, schedules: Sequence[MergeSchedule] = (),
          key_objective: float = 0.0) -> Agent:
    """Train `agent` on `data` in `workdir` (resuming what is there) and return the finished agent.

    init: where the initial agent came from (recorded in run.json). on_step(step) is called after
    each step (tests use it to interrupt a run). snapshot_every: also write the agent of every that
    many steps to `snapshots/<step>` (it changes nothing in the training). schedules: train each batch under one
    of them, drawn at random (`AgentLoss`); the agent keeps its own schedule. key_objective: the weight of
    `key_objective.grouping_loss` on the keys of the layers that merge (the data must carry segments at the
    agent's patch size); 0, the default, leaves it out.
    """
    if snapshot_every is not None and (isinstance(snapshot_every, bool) or not isinstance(snapshot_every, int)
                                       or snapshot_every < 1):
        raise ValueError(f"snapshot_every must be an int >= 1 or None, got {snapshot_every!r}")
    if snapshot_every and snapshot_every % config.checkpoint_every:
        raise ValueError(f"snapshot_every ({snapshot_every}) must be a multiple of checkpoint_every "
                         f"({config.checkpoint_every}): snapshots are taken at checkpoints")
    workdir = pathlib.Path(workdir)
    if not isinstance(data, Dataset) or len(data) == 0:
        raise ValueError("data must be a non-empty Dataset")
    if data.resolution != agent.resolution:
        raise ValueError(f"the data's frames are {data.resolution} px but the agent sees {agent.resolution} px")
    if key_objective and data.segments_patch != agent.policy.config.vision_size.patch[0]:
        raise ValueError(f"the key objective needs what each {agent.policy.config.vision_size.patch[0]}-px patch "
                         f"shows, and {data.root} has " + (f"{data.segments_patch}-px patches" if data.segments_patch
                                                           else "no segments (stmerge-demos --rerender "
                                                                "--segments-patch)"))
    final = workdir / "agent"
    loss = AgentLoss(agent, config, schedules, key_objective)
    start_run(workdir, describe(agent, config, data, init, schedules, key_objective))
    if (final / "agent.json").exists():
        return load_agent(final)

    def snapshot(step: int, params) -> None:
        if snapshot_every and step % snapshot_every == 0 and is_main() and \
                not (path := snapshot_dir(workdir, step)).exists():
            path.parent.mkdir(exist_ok=True)
            files.publish(path, dataclasses.replace(agent, params=params).save)

    params = fit(workdir, Trainer(loss, config), agent.params, config,
                 lambda start: (loss.inputs(b) for b in data.batches(config.batch_size, agent.horizon, seed=config.seed,
                                                                     start=start)),
                 on_step=on_step, progress=progress, on_checkpoint=snapshot, devices=devices)
    finished = dataclasses.replace(agent, params=params)
    if is_main():
        files.publish(final, finished.save)
    return finished


def snapshot_dir(workdir: str | pathlib.Path, step: int) -> pathlib.Path:
    return pathlib.Path(workdir) / "snapshots" / f"{step:07d}"


def snapshots(workdir: str | pathlib.Path) -> dict[int, pathlib.Path]:
    """step -> agent directory of the snapshots a run has written so far."""
    root = pathlib.Path(workdir) / "snapshots"
    found = sorted(root.glob("[0-9]" * 7)) if root.is_dir() else []
    return {int(p.name): p for p in found if (p / "agent.json").is_file()}


def run_description(agent_dir: str | pathlib.Path) -> dict | None:
    """The run.json of the run that made an agent directory: shipped beside its weights (agents/...), or the run's
    own for its final `agent/` or one of its `snapshots/`; None where none is recorded."""
    agent_dir = pathlib.Path(agent_dir)
    places = [agent_dir] + ([agent_dir.parent] if agent_dir.name == "agent" else []) + \
        ([agent_dir.parent.parent] if agent_dir.parent.name == "snapshots" else [])
    for place in places:
        if (path := place / "run.json").is_file():
            return json.loads(path.read_text())
    return None


def weights_label(agent_dir: str | pathlib.Path) -> str:
    """How an agent's weights were trained, as a results row's "weights" says it: "every budget" for a run that
    drew a merge schedule per batch (`--every-budget`), "no merging" otherwise."""
    run = run_description(agent_dir)
    return "every budget" if run and run.get("random_schedules") else "no merging"


def start_run(workdir: pathlib.Path, description: dict) -> None:
    """Create the run directory with its run.json, or check that the run there is this one (on several
    processes, every one checks; the main one writes)."""
    workdir.mkdir(parents=True, exist_ok=True)
    if is_main() or (workdir / "run.json").exists():
        _check_run(workdir, description)


def fit(workdir: pathlib.Path, trainer: Trainer, params, config: TrainConfig,
        batches: Callable[[int], Iterator], *, on_step: Callable[[int], None] | None = None,
        progress: bool = True, on_checkpoint: Callable[[int, object], None] | None = None, devices: int = 1):
    """The resumable loop: steps from the last checkpoint in `workdir` to `config.steps`; returns the average.

    devices: split every batch over the first `devices` of `jax.devices()` (data parallel: the state is
    replicated, XLA partitions the step); the same run as on one device up to float rounding, since the
    random draws do not depend on how the batch is split. Not part of the run's identity: a run may resume
    on another count. On several processes (`parallel.initialize`), every process runs this with the same
    arguments and batches, all of them save the checkpoints together (orbax; `workdir` on a file system they
    share), and only process 0 writes the metrics and the plot.

    batches(start) yields the inputs of steps start + 1, start + 2, ... (each a function of its step
    alone, so that a resumed run sees what an uninterrupted one saw). Logs metrics.jsonl every
    `log_every` steps, checkpoints every `checkpoint_every` (then calls on_checkpoint(step, average
    params)), draws loss.png at the end.
    """
    parallel = DataParallel(devices)
    parallel.check_batch(config.batch_size)
    state = parallel.replicate(trainer.init_state(params))
    main = is_main()
    options = ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True,
                                           enable_async_checkpointing=False)
    with ocp.CheckpointManager((workdir / "checkpoints").resolve(), options=options) as manager:
        start = manager.latest_step() or 0
        if start:
            state = manager.restore(start, args=ocp.args.StandardRestore(state))
        metrics_path = workdir / "metrics.jsonl"
        rows = _metrics(metrics_path, start)
        if main:
            files.atomic_write(metrics_path, "".join(json.dumps(r) + "\n" for r in rows).encode())
        inputs = batches(start)
        base_rng, schedule = jax.random.key(config.seed), config.schedule()
        bar = tqdm(total=config.steps, initial=start, desc="train", unit="step", disable=not (progress and main))
        tick, done_since = time.perf_counter(), 0
        elapsed = rows[-1]["elapsed_s"] if rows else 0.0  # wall time of the steps kept, across restarts
        with bar, (metrics_path.open("a") if main else open(os.devnull, "w")) as log:
            for step in range(start + 1, config.steps + 1):
                state, out = trainer.step(state, parallel.split(next(inputs)), jax.random.fold_in(base_rng, step), step)
                done_since += 1
                if step % config.log_every == 0 or step == config.steps:
                    out = parallel.fetch(out)
                    seconds = time.perf_counter() - tick
                    elapsed += seconds
                    row = {"step": step, "loss": float(out["loss"]), "grad_norm": float(out["grad_norm"]),
                           "lr": float(schedule(step - 1)), "samples_per_s": done_since * config.batch_size / seconds,
                           "elapsed_s": elapsed}
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                    rows.append(row)
                    bar.set_postfix(loss=f"{row['loss']:.4f}", samples_s=f"{row['samples_per_s']:.0f}")
                    tick, done_since = time.perf_counter(), 0
                bar.update()
                if step % config.checkpoint_every == 0 or step == config.steps:
                    manager.save(step, args=ocp.args.StandardSave(state))
                    if on_checkpoint is not None:
                        on_checkpoint(step, parallel.fetch(state["ema"]))
                if on_step is not None:
                    on_step(step)
    if rows and main:
        plots.training_curve(rows, workdir / "loss.png", title=f"training {workdir.name}")
    return parallel.fetch(state["ema"])
