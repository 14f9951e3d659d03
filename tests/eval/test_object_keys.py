"""Do the encoder's keys group patches by object (`stmerge_eval.loops.object_keys`, `stmerge-vla keys`)."""

import json
import pathlib

import numpy as np
import pytest

from stmerge_eval.cli import vla
from stmerge_eval.loops import object_keys
from stmerge_eval.sim import segments

ROOT = pathlib.Path(__file__).resolve().parents[2]
B = segments.BACKGROUND


def test_nearest_patch_fates_and_their_chance():
    labels = np.array([[5, 5, B, 7]])
    features = np.array([[[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9]]])
    # 0 and 1 find each other (same thing), 3 finds the background patch 2; patch 2 is not counted
    assert object_keys.nearest_fates(features, labels) == {"same": 2, "background": 1, "other": 0}
    chance = object_keys.chance_fates(labels)  # thing 5: 2 patches, thing 7: 1, of 4
    assert chance == pytest.approx({"same": 2 / 3, "background": 1.0, "other": 4 / 3})
    assert sum(chance.values()) == pytest.approx(3)  # every thing patch has one fate


def test_keys_command_measures_each_layer_beside_pixels_and_chance(tmp_path):
    assert vla.main(["keys", "--agents", str(ROOT / "agents" / "base32"), "--tasks", "1", "--episodes", "1",
                     "--out", str(tmp_path), "--stem", "k"]) == 0
    (agent,) = json.loads((tmp_path / "k.json").read_text())["agents"]
    assert agent["resolution"] == 32 and agent["patches"] > 0 and 0 < agent["background_share"] < 1
    assert [r["name"] for r in agent["rows"]] == ["chance", "pixels"] + [f"keys, layer {i}" for i in range(4)] + [
        f"keys, layer {i} (untrained)" for i in range(4)]
    for r in agent["rows"]:
        assert sum(r[f] for f in object_keys.FATES) == pytest.approx(1)
    assert "| base32 | 32 |" in (tmp_path / "k.md").read_text()
