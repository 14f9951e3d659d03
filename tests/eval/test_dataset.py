"""stmerge_eval.data.dataset: round trip, batching, atomic writes, clear errors on corrupt or truncated files."""

import json

import numpy as np
import pytest

from stmerge_eval import files
from stmerge_eval.data import dataset


def _episode(n, seed, res=8):
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 255, (n, res, res, 3), np.uint8),
            "wrist": rng.integers(0, 255, (n, res, res, 3), np.uint8),
            "state": rng.normal(size=(n, 8)).astype(np.float32), "actions": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
            "labels": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
            "qpos": rng.normal(size=(n, 15)), "mocap_pos": rng.normal(size=(n, 6, 3)),
            "mocap_quat": rng.normal(size=(n, 6, 4)), "success": np.asarray(seed != 2)}


def _write(root, episodes=((5, 0), (3, 1), (4, 2))):
    w = dataset.DatasetWriter(root, 8, ("agentview", "wrist"), 20)
    for n, seed in episodes:
        w.add("libero_spatial", "task_a", "do it", seed, _episode(n, seed))
    return w


def test_round_trip_and_batches(tmp_path):
    _write(tmp_path)
    assert sorted(p.name for p in (tmp_path / "episodes").iterdir()) == ["task_a_0.npz", "task_a_1.npz", "task_a_2.npz"]
    assert not list(tmp_path.rglob("*.tmp"))  # nothing half-written left behind
    ds = dataset.Dataset(tmp_path)
    assert len(ds) == 2 and len(dataset.Dataset(tmp_path, successful_only=False)) == 3  # seed 2 failed
    ep = ds.episode(1)
    for k, v in _episode(3, 1).items():
        np.testing.assert_array_equal(ep[k], v)
    assert ep["prompt"] == "do it"
    batch = next(ds.batches(16, horizon=4, seed=0))
    assert batch["agentview"].shape == (16, 8, 8, 3) and batch["agentview"].dtype == np.uint8
    assert batch["actions"].shape == (16, 4, 7) and batch["state"].shape == (16, 8) and len(batch["prompt"]) == 16
    # The targets are the labels (the expert's noiseless intent), not the executed actions.
    labels = np.concatenate([ds.episode(i)["labels"] for i in range(len(ds))])
    executed = np.concatenate([ds.episode(i)["actions"] for i in range(len(ds))])
    assert all((labels == row).all(-1).any() and not (executed == row).all(-1).any() for row in batch["actions"][:, 0])
    # A chunk that runs past an episode's end repeats its last action, marked as padding.
    padded = batch["action_is_pad"]
    assert padded.any() and not padded[:, 0].any()
    for i in np.flatnonzero(padded[:, -1]):
        first = np.argmax(padded[i])
        np.testing.assert_array_equal(batch["actions"][i, first:], np.repeat(batch["actions"][i, first - 1:first],
                                                                              4 - first, 0))
    again = next(ds.batches(16, horizon=4, seed=0))
    np.testing.assert_array_equal(again["actions"], batch["actions"])  # reproducible


def test_resume_adds_only_new_episodes(tmp_path):
    _write(tmp_path, ((5, 0),))
    w = dataset.DatasetWriter(tmp_path, 8, ("agentview", "wrist"), 20)
    assert w.has("task_a", 0) and not w.has("task_a", 1)
    with pytest.raises(dataset.DatasetError, match="already has episode task_a seed 0"):
        w.add("libero_spatial", "task_a", "do it", 0, _episode(5, 0))
    with pytest.raises(dataset.DatasetError, match="cannot add episodes"):
        dataset.DatasetWriter(tmp_path, 16, ("agentview", "wrist"), 20)
    with pytest.raises(ValueError, match="episode array wrist has 4 steps, actions have 5"):
        w.add("libero_spatial", "task_a", "do it", 1, {**_episode(5, 1), "wrist": _episode(4, 1)["wrist"]})
    assert len(json.loads((tmp_path / "dataset.json").read_text())["episodes"]) == 1


def test_folders_read_as_one_and_entries_keep_their_provenance(tmp_path):
    _write(tmp_path / "demos")  # seed 2 failed: left out
    driven = dataset.DatasetWriter(tmp_path / "driven", 8, ("agentview", "wrist"), 20)
    taken = {"driver": "agents/x", "takeover": 12}
    driven.add("libero_spatial", "task_a", "do it", 50, _episode(6, 3), taken)
    driven.add("libero_spatial", "task_a", "do it", 52, _episode(6, 2), taken)  # failed: left out too
    driven.add("libero_spatial", "task_b", "do that", 51, _episode(2, 5), taken)
    with pytest.raises(ValueError, match=r"may not set the manifest's own fields \['seed'\]"):
        driven.add("libero_spatial", "task_b", "do that", 53, _episode(2, 5), {"seed": 1})
    ds = dataset.Dataset([tmp_path / "demos", tmp_path / "driven"])
    assert [(e["task"], e["seed"]) for e in ds.episodes] == [("task_a", 0), ("task_a", 1), ("task_a", 50),
                                                            ("task_b", 51)]
    assert {k: ds.episodes[2][k] for k in taken} == taken and "driver" not in ds.episodes[0]
    np.testing.assert_array_equal(ds.episode(2)["labels"], _episode(6, 3)["labels"])  # read from its own folder
    assert ds.language == {"task_a": "do it", "task_b": "do that"} and ds.episode(3)["prompt"] == "do that"
    assert ds.source == [str(tmp_path / "demos"), str(tmp_path / "driven")]
    assert dataset.Dataset(tmp_path / "demos").source == str(tmp_path / "demos")
    assert {b for batch in [next(ds.batches(64, 2, seed=1))] for b in batch["prompt"]} == {"do it", "do that"}
    dataset.DatasetWriter(tmp_path / "other", 16, ("agentview", "wrist"), 20).add(
        "libero_spatial", "task_a", "do it", 0, _episode(3, 0, res=16))
    with pytest.raises(dataset.DatasetError, match="only folders that agree on these read as one dataset"):
        dataset.Dataset([tmp_path / "demos", tmp_path / "other"])
    dataset.DatasetWriter(tmp_path / "renamed", 8, ("agentview", "wrist"), 20).add(
        "libero_spatial", "task_a", "do something else", 0, _episode(3, 0))
    with pytest.raises(dataset.DatasetError, match="gives task task_a the instruction 'do something else'"):
        dataset.Dataset([tmp_path / "demos", tmp_path / "renamed"])
    with pytest.raises(dataset.DatasetError, match="no dataset folder given"):
        dataset.Dataset([])


def test_corrupt_and_truncated_files(tmp_path):
    _write(tmp_path)
    path = tmp_path / "episodes" / "task_a_0.npz"
    path.write_bytes(path.read_bytes()[:-100])
    ds = dataset.Dataset(tmp_path)
    with pytest.raises(dataset.DatasetError, match="task_a_0.npz is corrupt or truncated"):
        ds.episode(0)
    with pytest.raises(dataset.DatasetError, match="task_a_0.npz is corrupt or truncated"):
        next(ds.batches(64, 2))
    (tmp_path / "episodes" / "task_a_1.npz").unlink()
    with pytest.raises(dataset.DatasetError, match="listed in the manifest but missing"):
        dataset.Dataset(tmp_path).episode(1)
    (tmp_path / "dataset.json").write_text('{"format": 1, "resol')
    with pytest.raises(dataset.DatasetError, match="dataset.json is corrupt"):
        dataset.Dataset(tmp_path)
    (tmp_path / "dataset.json").write_text('{"format": 7}')
    with pytest.raises(dataset.DatasetError, match="expected format 2, got 7"):
        dataset.Dataset(tmp_path)
    (tmp_path / "dataset.json").write_text('{"format": 1}')
    with pytest.raises(dataset.DatasetError, match=r"expected format 2, got 1 \(no labels: make it again"):
        dataset.Dataset(tmp_path)
    with pytest.raises(dataset.DatasetError, match="no dataset.json"):
        dataset.Dataset(tmp_path / "nowhere")


def test_a_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "f.bin"
    files.atomic_write(target, b"old")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(files.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        files.atomic_write(target, b"new")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["f.bin"]
