"""Video clips of the MJX scenes with questions whose answers the simulator knows (the video QA task).

No video benchmark can be downloaded here, so the encoder of `stmerge_jax.models.qwen_vit` is
trained and measured on clips made from the expert demonstrations (`stmerge_eval.data.demos`): a robot doing a
task, one object moving, a static background. A clip is `frames` agent-view frames at a fixed
frame step from a window of one episode, drawn again at `resolution` from the recorded positions,
and played forwards or backwards (half of the clips each). Every clip asks every question of
`QUESTIONS`, in the spirit of the paper's MVP categories:

  object     Which object moves?                         robot-object interaction (the object's category, or nothing)
  gripper    Does the gripper close or open?             robot state over time (the fingers, first frame to last)
  direction  Is the clip played forwards or backwards?   temporal reasoning
  motion     Does the moving object rise or fall?        intuitive physics (its height, first frame to last)

The answers are computed from the clip's own frames' simulated positions, so a reversed clip's answers
are those of what it shows. Splits are by demonstration seed (the test split's episodes are never
trained on); a validation split, for choosing settings, comes from demonstrations of other seeds. A split is one .npz written atomically (video uint8 [N, T, R, R, 3], answers int32
[N, Q], episode int32 [N], start, step, reversed) and a JSON manifest with its SHA-256.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import pathlib
import zipfile

import numpy as np
from tqdm import tqdm

from stmerge_eval.data.dataset import Dataset, DatasetError
from stmerge_eval.files import atomic_write, npz_bytes
from stmerge_eval.sim import render, scenes

FORMAT = 1
MOVE_M = 0.03  # an object moves when it gets this far from where the clip starts
FINGERS_M = 0.01  # the gripper closes or opens when its opening changes by this much
RISE_M = 0.02  # the moving object rises or falls when its height changes by this much


SUITES = ("libero_spatial", "libero_object", "libero_goal")  # whose moved objects are the answers, fixed: a suite
# covered later would change the answer set and every trained answer model with it


def object_categories() -> tuple[str, ...]:
    """The categories of the objects that the tasks of `SUITES` move (sorted)."""
    cats = set()
    for task in (t for t in scenes.covered_tasks() if t.suite in SUITES):
        scene = scenes.build_scene(task)
        cats.update(scene.entity_category(name) for name in scene.moved)
    return tuple(sorted(cats))


@dataclasses.dataclass(frozen=True)
class Question:
    key: str
    text: str
    answers: tuple[str, ...]


QUESTIONS = (
    Question("object", "Which object moves?", object_categories() + ("nothing",)),
    Question("gripper", "Does the gripper close or open?", ("closes", "opens", "neither")),
    Question("direction", "Is the clip played forwards or backwards?", ("forwards", "backwards")),
    Question("motion", "Does the moving object rise or fall?", ("rises", "falls", "neither")),
)
NUM_ANSWERS = max(len(q.answers) for q in QUESTIONS)


def questions_json() -> list[dict]:
    """The questions as a manifest stores them (and reads them back)."""
    return json.loads(json.dumps([dataclasses.asdict(q) for q in QUESTIONS]))


def moving_object(object_pos: dict[str, np.ndarray]) -> str | None:
    """The object that gets farthest from where the clip starts (name -> [T, 3]), if it gets MOVE_M away."""
    moved = {n: float(np.linalg.norm(p - p[0], axis=-1).max()) for n, p in object_pos.items()}
    return max(moved, key=moved.get) if moved and max(moved.values()) > MOVE_M else None


def answers(object_pos: dict[str, np.ndarray], fingers: np.ndarray, category: dict[str, str], reversed_: bool) -> list[int]:
    """The answer index of every question for one clip, from the positions of its frames in display order.

    object_pos: name -> [T, 3] of each object the task moves; fingers: [T] gripper opening (m);
    category: name -> category; reversed_: the clip is played backwards.
    """
    mover = moving_object(object_pos)
    obj = QUESTIONS[0].answers.index(category[mover] if mover else "nothing")
    change = fingers[-1] - fingers[0]
    gripper = 0 if change < -FINGERS_M else 1 if change > FINGERS_M else 2
    rise = object_pos[mover][-1, 2] - object_pos[mover][0, 2] if mover else 0.0
    motion = 0 if rise > RISE_M else 1 if rise < -RISE_M else 2
    return [obj, gripper, int(reversed_), motion]


def sample_clips(lengths: list[int], frames: int, per_episode: int, seed: int) -> list[tuple[int, int, int, bool]]:
    """(episode, start, step, reversed) of `per_episode` clips of each episode, from (seed, episode) alone.

    The frame step is drawn in [1, (length - 1) // (frames - 1)] and the start uniformly where the clip
    fits, so clips cover an episode's phases (reaching, grasping, carrying, placing) at several speeds.
    """
    clips = []
    for e, n in enumerate(lengths):
        if n < frames:
            raise ValueError(f"episode {e} has {n} steps, fewer than the {frames} frames of a clip")
        rng = np.random.default_rng([seed, e])
        for _ in range(per_episode):
            step = int(rng.integers(1, (n - 1) // (frames - 1) + 1))
            start = int(rng.integers(0, n - (frames - 1) * step))
            clips.append((e, start, step, bool(rng.integers(2))))
    return clips


def make_split(demos: Dataset, episodes: list[int], resolution: int, frames: int, per_episode: int, seed: int,
               progress: bool = True) -> dict[str, np.ndarray]:
    """The clips of some of a demonstration dataset's episodes, drawn at `resolution`, with their answers."""
    tasks = {t["name"]: t for t in demos.meta["tasks"]}
    lengths = [demos.episodes[i]["length"] for i in episodes]
    clips = sample_clips(lengths, frames, per_episode, seed)
    out = {"video": np.empty((len(clips), frames, resolution, resolution, 3), np.uint8),
           "answers": np.empty((len(clips), len(QUESTIONS)), np.int32)}
    meta = {k: np.empty(len(clips), np.int32) for k in ("episode", "start", "step")}
    meta["reversed"] = np.empty(len(clips), bool)
    renderers: dict[str, tuple] = {}
    try:
        for c, (e, start, step, backwards) in enumerate(tqdm(clips, desc=f"clips at {resolution} px", unit="clip",
                                                           disable=not progress)):
            entry = demos.episodes[episodes[e]]
            if entry["task"] not in renderers:
                task = tasks[entry["task"]]
                scene = scenes.build_scene(scenes.get_task(task["suite"], task["name"]))
                renderer = render.Renderer(scene.mj_model, resolution, cameras=("agentview",))
                m = scene.mj_model
                qadr = {n: int(m.jnt_qposadr[m.joint(f"{n}/free").id]) for n in scene.moved}
                renderers[entry["task"]] = (renderer, qadr, {n: scene.entity_category(n) for n in scene.moved})
            renderer, qadr, category = renderers[entry["task"]]
            episode = demos.episode(episodes[e])
            idx = start + step * np.arange(frames)
            idx = idx[::-1] if backwards else idx
            drawn = renderer.render(episode["qpos"][idx], episode["mocap_pos"][idx], episode["mocap_quat"][idx])
            out["video"][c] = drawn["agentview"]
            object_pos = {n: episode["qpos"][idx, a:a + 3] for n, a in qadr.items()}
            fingers = episode["state"][idx, 6] - episode["state"][idx, 7]
            out["answers"][c] = answers(object_pos, fingers, category, backwards)
            meta["episode"][c], meta["start"][c], meta["step"][c], meta["reversed"][c] = episodes[e], start, step, backwards
    finally:
        for renderer, _, _ in renderers.values():
            renderer.close()
    return {**out, **meta}


def spread(indices, n: int) -> list[int]:
    """At most n of the indices, evenly spaced over them (a split lists its clips task by task, so the first n
    would cover only the first tasks); all of them where n is 0 or at least their number."""
    indices = list(indices)
    if not n or n >= len(indices):
        return indices
    return [indices[i] for i in np.linspace(0, len(indices) - 1, n).round().astype(int)]


BACKGROUND, MOVER, ROBOT, OTHER = range(4)  # what a pixel of `clip_segments` shows


def clip_segments(demos: Dataset, split: dict[str, np.ndarray], clips: list[int], resolution: int,
                  progress: bool = True) -> np.ndarray:
    """What each pixel of some clips of a split shows, drawn again from the simulator: uint8 [N, T, R, R] of
    MOVER (the object the clip's answers say moves), ROBOT (the gripper), OTHER (any other object) or
    BACKGROUND (the table, the room, fixtures). `demos` is the dataset the split was made from."""
    tasks = {t["name"]: t for t in demos.meta["tasks"]}
    frames = split["video"].shape[1]
    out = np.empty((len(clips), frames, resolution, resolution), np.uint8)
    scenes_of: dict[str, tuple] = {}
    try:
        for c, i in enumerate(tqdm(clips, desc="segments", unit="clip", disable=not progress)):
            entry = demos.episodes[int(split["episode"][i])]
            if entry["task"] not in scenes_of:
                task = tasks[entry["task"]]
                scene = scenes.build_scene(scenes.get_task(task["suite"], task["name"]))
                m = scene.mj_model
                qadr = {n: int(m.jnt_qposadr[m.joint(f"{n}/free").id]) for n in scene.moved}
                robot = np.flatnonzero(m.body_rootid == m.body("gripper").id)
                scenes_of[entry["task"]] = (render.Renderer(m, resolution, cameras=("agentview",)), m, qadr, robot)
            renderer, m, qadr, robot = scenes_of[entry["task"]]
            episode = demos.episode(int(split["episode"][i]))
            idx = int(split["start"][i]) + int(split["step"][i]) * np.arange(frames)
            idx = idx[::-1] if split["reversed"][i] else idx
            bodies = renderer.bodies(episode["qpos"][idx], episode["mocap_pos"][idx],
                                     episode["mocap_quat"][idx])["agentview"]
            mover = moving_object({n: episode["qpos"][idx, a:a + 3] for n, a in qadr.items()})
            label = np.where(bodies > 0, OTHER, BACKGROUND)  # body 0: the world's own geoms
            label = np.where(np.isin(bodies, robot), ROBOT, label)
            if mover is not None:
                label = np.where(bodies == m.body(mover).id, MOVER, label)
            out[c] = label
    finally:
        for renderer, *_ in scenes_of.values():
            renderer.close()
    return out


def split_episodes(demos: Dataset, test_seeds: int) -> tuple[list[int], list[int]]:
    """Episode indices of the train and test splits: each task's `test_seeds` highest seeds are the test's."""
    by_task: dict[str, list[tuple[int, int]]] = {}
    for i, e in enumerate(demos.episodes):
        by_task.setdefault(e["task"], []).append((e["seed"], i))
    train, test = [], []
    for task, seeds in sorted(by_task.items()):
        seeds.sort()
        if len(seeds) <= test_seeds:
            raise ValueError(f"task {task} has {len(seeds)} episodes: too few to hold {test_seeds} out for testing")
        train += [i for _, i in seeds[:-test_seeds]]
        test += [i for _, i in seeds[-test_seeds:]]
    return train, test


def check_disjoint(train_test: Dataset, validation: Dataset) -> None:
    """ValueError naming the shared episodes if `validation` holds a (task, seed) that `train_test` holds."""
    seen = {(e["task"], e["seed"]) for e in train_test.episodes}
    shared = sorted((e["task"], e["seed"]) for e in validation.episodes if (e["task"], e["seed"]) in seen)
    if shared:
        raise ValueError(f"{len(shared)} validation episodes are also in the train / test demonstrations, e.g. "
                         f"{shared[0][0]} seed {shared[0][1]}: record them with other seeds (stmerge-demos --first-seed)")


def write_split(root: pathlib.Path, name: str, arrays: dict[str, np.ndarray], settings: dict,
                source: str | None = None) -> None:
    """Write one split and list it in the manifest (with `source`, the demonstrations it came from, where
    that is not the settings' `demos`)."""
    payload = npz_bytes(arrays)
    atomic_write(root / f"{name}.npz", payload)
    manifest = root / "videoqa.json"
    meta = json.loads(manifest.read_text()) if manifest.exists() else {"format": FORMAT, "settings": settings,
                                                                       "questions": questions_json(),
                                                                       "splits": {}}
    meta["splits"][name] = {"clips": int(len(arrays["video"])), "sha256": hashlib.sha256(payload).hexdigest(),
                            **({"demos": source} if source else {})}
    atomic_write(manifest, json.dumps(meta, indent=1).encode())


def read_split(root: str | pathlib.Path, name: str) -> dict[str, np.ndarray]:
    """A split written by `write_split`, checked against the manifest; DatasetError naming what is wrong."""
    root = pathlib.Path(root)
    manifest = root / "videoqa.json"
    if not manifest.is_file():
        raise DatasetError(f"{root} is not a video QA folder: no videoqa.json")
    meta = json.loads(manifest.read_text())
    if meta.get("format") != FORMAT or name not in meta.get("splits", {}):
        raise DatasetError(f"{manifest}: format {meta.get('format')!r}, splits {sorted(meta.get('splits', {}))}; "
                           f"need format {FORMAT} with split {name!r}")
    if meta["questions"] != questions_json():
        raise DatasetError(f"{manifest} was made with other questions than this code asks: make it again")
    path = root / f"{name}.npz"
    try:
        payload = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path} is listed in the manifest but missing") from None
    if hashlib.sha256(payload).hexdigest() != meta["splits"][name]["sha256"]:
        raise DatasetError(f"{path} is corrupt or truncated: its SHA-256 does not match the manifest")
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise DatasetError(f"{path} cannot be read: {e}") from None
