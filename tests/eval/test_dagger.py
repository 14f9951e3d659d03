"""stmerge_eval.loops.dagger and `stmerge-demos --dagger`: the agent drives, the expert labels every state."""

import json
import pathlib
import re

import jax
import numpy as np
import pytest

from stmerge_eval.cli import demos as demos_cli
from stmerge_eval.data import dataset, demos
from stmerge_eval.loops import closed_loop, dagger
from stmerge_eval.policy.agent import load_agent
from stmerge_eval.sim import experts, scenes
from stmerge_eval.sim.env import Env
from stmerge_eval.sim.render import Renderer

ROOT = pathlib.Path(__file__).resolve().parents[2]
AGENT = ROOT / "agents" / "base32"
TASK = scenes.covered_tasks()[0]


@pytest.fixture(scope="module")
def agent():
    return load_agent(AGENT)


def test_a_takeover_at_the_first_step_is_the_experts_own_demonstration(agent):
    """takeover 0: the expert drives from the reset, with the keys of its own demonstration of that seed; step by
    step instead of in one scan, float rounding parts the two after a few dozen steps."""
    (_, alone), = demos.demonstrations(TASK, [3], 1, agent.resolution, 0.1)
    (seed, taken, entry), = dagger.policy_demonstrations(agent, TASK, [3], batch=1, noise=0.1, takeover=0.0, replan=5,
                                                         driver="me")
    assert seed == 3 and entry == {"driver": "me", "takeover": 0}
    assert len(taken["labels"]) == len(alone["labels"]) and bool(taken["success"]) == bool(alone["success"])
    for k in ("labels", "actions", "qpos", "state", "agentview", "wrist"):
        np.testing.assert_allclose(taken[k][:15].astype(float), alone[k][:15].astype(float), atol=1e-5, err_msg=k)


def test_the_agent_drives_until_the_expert_takes_over(agent):
    """The episode is recorded from its takeover step on, where the agent's own closed loop (the same seed, noise and
    replanning) has brought the robot; from there the expert's phase machine starts afresh and finishes it."""
    (seed, taken, entry), = dagger.policy_demonstrations(agent, TASK, [50000], batch=1, noise=0.1, takeover=0.5,
                                                         replan=5, driver="me")
    first = entry["takeover"]
    assert first == dagger.takeover_steps(experts.episode_keys(TASK.name, [50000])[1], 0.5, Env(TASK).max_steps)[0]
    assert first > 10  # this seed's draw: the agent drives for a while
    env = Env(TASK)
    with Renderer(env.mj_model, agent.resolution) as renderer:
        driven = closed_loop.run_episodes(agent, env, renderer, [50000], 5, max_steps=first)
    np.testing.assert_allclose(taken["state"][0], driven["robot_state"][0], atol=1e-5)
    assert bool(taken["success"]) and (taken["labels"][:, 6] > 0).any() and (taken["labels"][:, 6] < 0).any()
    assert len(taken["agentview"]) == len(taken["labels"]) == len(taken["qpos"])


def test_takeover_steps_are_drawn_per_episode():
    keys = jax.vmap(jax.random.key)(np.arange(400))
    steps = dagger.takeover_steps(keys, 0.5, 220)
    assert steps.min() >= 0 and steps.max() <= 110 and len(set(steps.tolist())) > 50
    np.testing.assert_array_equal(dagger.takeover_steps(keys[7:9], 0.5, 220), steps[7:9])  # its own key, any batch
    assert not dagger.takeover_steps(keys, 0.0, 220).any()


def test_dagger_command_records_driven_episodes(tmp_path, capsys):
    out = tmp_path / "dagger"
    assert demos_cli.main(["--dagger", str(AGENT), "--tasks", "0", "--episodes", "1", "--first-seed", "50000",
                           "--out", str(out)]) == 0
    entry, = json.loads((out / "dataset.json").read_text())["episodes"]
    assert entry["seed"] == 50000 and entry["driver"] == str(AGENT) and 0 <= entry["takeover"] <= 110
    assert "1 episodes" in capsys.readouterr().out and len(dataset.Dataset(out)) == int(entry["success"])


@pytest.mark.parametrize("args, message", [
    (["--resolution", "64"], "the agent .* sees 32 px"),
    (["--takeover", "1"], "--takeover must be in"),
    (["--replan", "11"], "--replan must be in"),
    (["--rerender", "x"], "not with --rerender"),
    (["--first-seed", "99999", "--episodes", "2"], "reach the evaluation's seeds"),
    (["--suite", "libero_goal", "--tasks", "0"], "are not in the vocabulary"),
])
def test_dagger_command_refuses_bad_settings(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        demos_cli.main(["--dagger", str(AGENT), "--out", str(tmp_path / "d"), *args])
    assert e.value.code != 0
    assert re.search(message, capsys.readouterr().err + str(e.value.code))
    assert not (tmp_path / "d" / "episodes").exists()
