"""Demonstration datasets on disk: one folder, one compressed .npz per episode, a JSON manifest.

Layout (format 2):
  <root>/dataset.json        {"format": 2, "resolution", "cameras", "control_hz", "tasks": [{suite, name,
                             language}], "episodes": [{file, task, seed, length, success, sha256, ...}]}
  <root>/episodes/<task>_<seed>.npz
      agentview, wrist   uint8 [T, R, R, 3]   the cameras before each step (upright, as openpi's
                                              LIBERO client sends them after its 180-degree turn)
      state              float32 [T, 8]       openpi's LIBERO state (eef pos, eef axis-angle, fingers)
      actions            float32 [T, 7]       the action executed at each step (the expert's, with noise)
      labels             float32 [T, 7]       the expert's action at each step before its noise: what
                                              a policy learns (format 1 had no labels)
      qpos, mocap_pos, mocap_quat             the simulated positions, to re-render at another size
      success            bool []              whether the episode reached its goal (at its last step)
      agentview_things,  int16 [T, R/p, R/p]  only in a dataset whose manifest has "segments_patch": p: the
      wrist_things                            thing each p x p patch shows (`sim.segments.patch_labels`; -1:
                                              the background), for `policy.key_objective`

An entry may say more about where its episode came from: "driver" and "takeover" for one the expert took over
from an agent at that step (`loops.dagger`; the episode is recorded from there on).

A `Dataset` may read several folders of the same resolution, cameras and rate as one (demonstrations and the
expert's takeovers from an agent, say).

Every file is written to a temporary name in the same folder and renamed into place, the
manifest last, so a killed writer never leaves a half-written file under a final name and the
manifest lists only complete episodes. Loading checks each episode's SHA-256 against the
manifest and raises DatasetError naming the file if it is corrupt or truncated.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pathlib
import zipfile
from collections.abc import Iterator, Sequence

import numpy as np

from stmerge_eval.files import atomic_write

FORMAT = 2
ARRAYS = ("agentview", "wrist", "state", "actions", "labels", "qpos", "mocap_pos", "mocap_quat", "success")
THINGS = ("agentview_things", "wrist_things")  # with "segments_patch" in the manifest
ENTRY = {"file", "task", "seed", "length", "success", "sha256"}  # a manifest entry's own fields
SHARED = ("resolution", "cameras", "control_hz", "segments_patch")  # what folders read as one dataset must share


class DatasetError(ValueError):
    """A dataset folder or file that is missing, corrupt, truncated or of another format."""


class DatasetWriter:
    """Adds episodes to a dataset folder (new, or one of the same resolution and cameras)."""

    def __init__(self, root: str | os.PathLike, resolution: int, cameras: tuple[str, ...], control_hz: int,
                 segments_patch: int | None = None):
        """segments_patch: every episode also carries what each patch of this size shows (THINGS)."""
        self.root = pathlib.Path(root)
        if segments_patch is not None and (segments_patch < 1 or resolution % segments_patch):
            raise ValueError(f"segments_patch must divide the resolution {resolution}, got {segments_patch}")
        manifest = self.root / "dataset.json"
        want = {"resolution": resolution, "cameras": list(cameras), "control_hz": control_hz,
                "segments_patch": segments_patch}
        if manifest.exists():
            self.meta = _read_manifest(self.root)
            have = {k: self.meta.get(k) for k in want}
            if have != want:
                raise DatasetError(f"{self.root} holds a dataset with {have}; cannot add episodes with {want}")
        else:
            self.meta = {"format": FORMAT, **{k: v for k, v in want.items() if v is not None}, "tasks": [],
                         "episodes": []}

    def has(self, task: str, seed: int) -> bool:
        return any(e["task"] == task and e["seed"] == seed for e in self.meta["episodes"])

    def add(self, suite: str, task: str, language: str, seed: int, episode: dict[str, np.ndarray],
            provenance: dict | None = None) -> None:
        """Write one episode (arrays named as in the module docstring) and update the manifest; provenance: more
        fields of its manifest entry, where it came from (module docstring)."""
        names = ARRAYS + (THINGS if self.meta.get("segments_patch") else ())
        missing = [k for k in names if k not in episode]
        if missing:
            raise ValueError(f"episode lacks arrays {missing}")
        length = len(episode["actions"])
        for k in names:
            if k != "success" and len(episode[k]) != length:
                raise ValueError(f"episode array {k} has {len(episode[k])} steps, actions have {length}")
        if self.has(task, seed):
            raise DatasetError(f"{self.root} already has episode {task} seed {seed}")
        clash = set(provenance or {}) & ENTRY
        if clash:
            raise ValueError(f"provenance may not set the manifest's own fields {sorted(clash)}")
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **{k: np.asarray(episode[k]) for k in names})
        payload = buffer.getvalue()
        name = f"episodes/{task}_{seed}.npz"
        atomic_write(self.root / name, payload)
        if not any(t["name"] == task for t in self.meta["tasks"]):
            self.meta["tasks"].append({"suite": suite, "name": task, "language": language})
        self.meta["episodes"].append({"file": name, "task": task, "seed": int(seed), "length": int(length),
                                      "success": bool(episode["success"]),
                                      "sha256": hashlib.sha256(payload).hexdigest(), **(provenance or {})})
        atomic_write(self.root / "dataset.json", json.dumps(self.meta, indent=1).encode())


def _read_manifest(root: pathlib.Path) -> dict:
    path = root / "dataset.json"
    if not path.is_file():
        raise DatasetError(f"{root} is not a dataset: no dataset.json")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path} is corrupt: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else meta
        hint = " (no labels: make it again with stmerge-demos)" if got == 1 else ""
        raise DatasetError(f"{path}: expected format {FORMAT}, got {got!r}{hint}")
    for key in ("resolution", "cameras", "control_hz", "tasks", "episodes"):
        if key not in meta:
            raise DatasetError(f"{path} lacks {key!r}")
    return meta


class Dataset:
    """A demonstration dataset read back: episodes checked against the manifest, frames batched.

    root: one dataset folder, or several of the same resolution, cameras and rate read as one (their episodes in
    the order given). successful_only: keep only the episodes that reached their goal (what a policy should
    imitate).
    """

    def __init__(self, root: str | os.PathLike | Sequence[str | os.PathLike], successful_only: bool = True):
        self.roots = [pathlib.Path(r) for r in ([root] if isinstance(root, (str, os.PathLike)) else root)]
        if not self.roots:
            raise DatasetError("no dataset folder given")
        self.root = self.roots[0]
        metas = [_read_manifest(r) for r in self.roots]
        want = {k: metas[0].get(k) for k in SHARED}
        for other, meta in zip(self.roots[1:], metas[1:]):
            if (have := {k: meta.get(k) for k in SHARED}) != want:
                raise DatasetError(f"{other} holds episodes with {have}, {self.root} with {want}: only folders that "
                                   "agree on these read as one dataset")
        self.language, tasks = {}, []
        for folder, meta in zip(self.roots, metas):
            for t in meta["tasks"]:
                if t["name"] not in self.language:
                    self.language[t["name"]] = t["language"]
                    tasks.append(t)
                elif self.language[t["name"]] != t["language"]:
                    raise DatasetError(f"{folder} gives task {t['name']} the instruction {t['language']!r}, "
                                       f"another folder {self.language[t['name']]!r}")
        kept = [(folder, e) for folder, meta in zip(self.roots, metas) for e in meta["episodes"]
                if e["success"] or not successful_only]
        self._folders = [folder for folder, _ in kept]
        self.episodes = [e for _, e in kept]
        self.meta = {**metas[0], "tasks": tasks, "episodes": [e for meta in metas for e in meta["episodes"]]}
        self._cache: dict[tuple[pathlib.Path, str], dict[str, np.ndarray]] = {}

    @property
    def source(self) -> str | list[str]:
        """The folder it reads (normalised), or the list of them: what names the data in a run's description."""
        names = [os.path.normpath(r) for r in self.roots]
        return names[0] if len(names) == 1 else names

    @property
    def resolution(self) -> int:
        return self.meta["resolution"]

    @property
    def segments_patch(self) -> int | None:
        """The patch size of the episodes' THINGS, or None if they carry none."""
        return self.meta.get("segments_patch")

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Episode i's arrays, checked: checksum, names, shapes."""
        entry, folder = self.episodes[i], self._folders[i]
        if (folder, entry["file"]) in self._cache:
            return self._cache[folder, entry["file"]]
        path = folder / entry["file"]
        try:
            payload = path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(f"{path} is listed in the manifest but missing") from None
        if hashlib.sha256(payload).hexdigest() != entry["sha256"]:
            raise DatasetError(f"{path} is corrupt or truncated: its SHA-256 does not match the manifest")
        try:
            with np.load(io.BytesIO(payload), allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise DatasetError(f"{path} cannot be read: {e}") from None
        r, n = self.resolution, entry["length"]
        expected = {"agentview": (n, r, r, 3), "wrist": (n, r, r, 3), "state": (n, 8), "actions": (n, 7),
                    "labels": (n, 7)}
        if self.segments_patch:
            expected.update(dict.fromkeys(THINGS, (n, r // self.segments_patch, r // self.segments_patch)))
        for k, shape in expected.items():
            if k not in arrays or arrays[k].shape != shape:
                raise DatasetError(f"{path}: {k} should have shape {shape}, got "
                                   f"{arrays[k].shape if k in arrays else 'nothing'}")
        arrays["prompt"] = self.language[entry["task"]]
        self._cache[folder, entry["file"]] = arrays
        return arrays

    def batches(self, batch_size: int, horizon: int, seed: int = 0, start: int = 0) -> Iterator[dict[str, np.ndarray]]:
        """Endless random batches of training samples; batch i depends only on (seed, i), so a resumed
        run that starts at batch `start` sees what an uninterrupted one would have seen:
        agentview / wrist uint8 [B, R, R, 3], state [B, 8], prompt (list of B str),
        actions [B, horizon, 7] (the chunk of labels starting at the frame; past an episode's end the
        last one repeats) and action_is_pad bool [B, horizon]; with segments, the frame's THINGS too."""
        if batch_size < 1 or horizon < 1 or start < 0:
            raise ValueError(f"batch_size and horizon must be >= 1 and start >= 0, got {batch_size}, {horizon}, {start}")
        if not self.episodes:
            raise DatasetError(f"{self.root} has no episodes to sample (failed ones are left out unless successful_only=False)")
        lengths = np.array([e["length"] for e in self.episodes])
        starts = np.concatenate([[0], np.cumsum(lengths)])
        index = start
        while True:
            flat = np.random.default_rng([seed, index]).integers(0, starts[-1], batch_size)
            index += 1
            eps = np.searchsorted(starts, flat, side="right") - 1
            frame = ("agentview", "wrist", "state") + (THINGS if self.segments_patch else ())
            out = {**{k: [] for k in frame}, "prompt": [], "actions": [], "action_is_pad": []}
            for e, t in zip(eps, flat - starts[eps]):
                ep = self.episode(int(e))
                idx = np.arange(t, t + horizon)
                out["action_is_pad"].append(idx >= lengths[e])
                idx = np.minimum(idx, lengths[e] - 1)
                for k in frame:
                    out[k].append(ep[k][t])
                out["actions"].append(ep["labels"][idx])
                out["prompt"].append(ep["prompt"])
            yield {k: (v if k == "prompt" else np.stack(v)) for k, v in out.items()}

    def all_states_and_labels(self) -> tuple[np.ndarray, np.ndarray]:
        """Every frame's state [N, 8] and label [N, 7] (for normalisation statistics)."""
        eps = [self.episode(i) for i in range(len(self))]
        return np.concatenate([e["state"] for e in eps]), np.concatenate([e["labels"] for e in eps])
