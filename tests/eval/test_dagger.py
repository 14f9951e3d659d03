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


def test_the_expert_driving_every_chunk_is_its_own_demonstration(agent):
    """beta 1: the executed actions are the expert's, so the episode is the one the expert records alone (the same
    keys); step by step instead of in one scan, float rounding parts them after a few dozen steps."""
    (_, alone), = demos.demonstrations(TASK, [3], 1, agent.resolution, 0.1)
    (_, driven), = dagger.policy_demonstrations(agent, TASK, [3], batch=1, noise=0.1, beta=1.0, replan=5)
    assert len(driven["labels"]) == len(alone["labels"]) and bool(driven["success"]) == bool(alone["success"])
    for k in ("labels", "actions", "qpos", "state", "agentview", "wrist"):
        np.testing.assert_allclose(driven[k][:15].astype(float), alone[k][:15].astype(float), atol=1e-5, err_msg=k)


def test_the_agent_drives_and_the_expert_labels(agent):
    """beta 0: the first chunk executed is the agent's own at the first observation (its noise from the episode's
    key, as in the closed loop); the first label is the expert's at that state."""
    seeds = [5, 6]
    episodes = dict(dagger.policy_demonstrations(agent, TASK, seeds, batch=2, noise=0.1, beta=0.0, replan=5))
    (_, alone), = demos.demonstrations(TASK, [5], 1, agent.resolution, 0.1)
    env = Env(TASK)
    reset_keys, run_keys = experts.episode_keys(TASK.name, seeds)
    with Renderer(env.mj_model, agent.resolution) as renderer:
        frames, state, prompts = closed_loop.first_inputs(env, renderer, 5)
    obs = agent.observation(frames, state, prompts)
    noise = closed_loop.policy_noise(agent, run_keys[:1], 0)
    first, _ = agent.actions(agent.sample(run_keys[0], obs, noise=noise))
    np.testing.assert_allclose(episodes[5]["actions"][:5], first[0, :5], atol=1e-5)
    np.testing.assert_allclose(episodes[5]["labels"][0], alone["labels"][0], atol=1e-6)
    assert not np.allclose(episodes[5]["actions"], episodes[5]["labels"])  # the labels are not what was executed
    assert set(episodes) == set(seeds) and all(len(e["agentview"]) == len(e["labels"]) for e in episodes.values())


def test_the_mixture_is_drawn_per_episode_and_call():
    keys = jax.vmap(jax.random.key)(np.arange(400))
    draws = np.stack([dagger.mixture(keys, call, 0.3) for call in range(3)])
    assert draws.shape == (3, 400) and 0.22 < draws.mean() < 0.38 and not (draws[0] == draws[1]).all()
    np.testing.assert_array_equal(dagger.mixture(keys[7:9], 1, 0.3), draws[1, 7:9])  # its own key, any batch
    assert not dagger.mixture(keys, 0, 0.0).any() and dagger.mixture(keys, 0, 1.0).all()


def test_dagger_command_records_driven_episodes(tmp_path, capsys):
    out = tmp_path / "dagger"
    assert demos_cli.main(["--dagger", str(AGENT), "--tasks", "0", "--episodes", "1", "--first-seed", "50000",
                           "--out", str(out)]) == 0
    entry, = json.loads((out / "dataset.json").read_text())["episodes"]
    assert entry["seed"] == 50000 and entry["driver"] == str(AGENT) and "1 episodes" in capsys.readouterr().out
    assert len(dataset.Dataset(out)) == 1  # kept for training whether it succeeded or not


@pytest.mark.parametrize("args, message", [
    (["--resolution", "64"], "the agent .* sees 32 px"),
    (["--beta", "1.5"], "--beta must be in"),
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
