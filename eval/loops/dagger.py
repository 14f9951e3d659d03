"""Episodes an agent drives while the expert labels every state it reaches (DAgger, Ross et al. 2011).

A policy trained on the expert's states drifts, in the closed loop, into states the expert never visited and
has no label for there. Here the agent drives as in the closed loop (`loops.closed_loop`: both cameras and the
state at each call, a chunk predicted, its first `replan` actions executed) while the expert runs beside it on
the same states, its phase machine fed what the agent did; the expert's intent at every step is that step's
label. With probability `beta` a chunk's actions are the expert's own (noisy) ones instead, per episode and
call (DAgger's mixture; 0: the agent alone). Episodes are written as demonstrations are
(`data.dataset`, with the agent as their "driver"): their frames drawn afterwards from the recorded positions,
so that training reads them like any other, failed ones too (their labels are still the expert's).

Episode `seed` of a task is placed as the demonstrations' and the evaluation's episodes of that seed are, and
its policy noise and mixture draws come from its own key, so an episode does not depend on its batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_eval.loops.closed_loop import policy_noise
from stmerge_eval.policy.agent import STATE_DIM, Agent
from stmerge_eval.sim import experts
from stmerge_eval.sim.env import Env
from stmerge_eval.sim.render import Renderer


def mixture(keys: jax.Array, call: int, beta: float) -> np.ndarray:
    """Whether each episode [B] executes the expert's actions in this call's chunk: each its own draw."""
    return np.asarray(jax.vmap(lambda k: jax.random.bernoulli(jax.random.fold_in(jax.random.fold_in(k, call), 1),
                                                              beta))(keys))


def policy_demonstrations(agent: Agent, task, seeds: list[int], batch: int, noise: float, beta: float, replan: int):
    """Yield (seed, episode arrays as `data.demos.demonstrations` gives them) for each seed, `batch` at a time: the
    agent drives, the expert labels (module docstring). noise: the expert's action noise (its executed actions, in
    the mixture's chunks, and the draws of its phase machine)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta (the share of chunks the expert drives) must be in [0, 1], got {beta}")
    if not 1 <= replan <= agent.horizon:
        raise ValueError(f"replan must be in [1, {agent.horizon}] (the agent's horizon), got {replan}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    agent.tokenizer.encode([task.language], np.zeros((1, STATE_DIM)))  # a prompt it cannot read: refused now
    env = Env(task)
    expert = experts.Expert(env, noise=noise)
    label = jax.jit(expert.__call__)
    positions = jax.jit(lambda s: {"state": env.robot_state(s), "qpos": s.data.qpos, "mocap_pos": s.data.mocap_pos,
                                   "mocap_quat": s.data.mocap_quat})
    with Renderer(env.mj_model, agent.resolution) as renderer:
        for start in range(0, len(seeds), batch):
            chunk = list(seeds[start:start + batch])
            reset_keys, run_keys = experts.episode_keys(task.name, chunk)
            state = env.reset(reset_keys)
            carry = expert.init(state, jax.vmap(jax.random.fold_in, (0, None))(run_keys, env.max_steps))
            steps, prompts = [], [task.language] * len(chunk)
            call = 0
            while not bool(np.all(state.done)) and len(steps) < env.max_steps:
                obs = agent.observation(renderer.render_state(state), np.asarray(env.robot_state(state)), prompts)
                actions, _ = agent.actions(agent.sample(run_keys[0], obs, noise=policy_noise(agent, run_keys, call)))
                by_expert = mixture(run_keys, call, beta)[:, None]
                for k in range(min(replan, env.max_steps - len(steps))):
                    t = len(steps)
                    carry, executed, intent = label(carry, state, jax.vmap(jax.random.fold_in, (0, None))(run_keys, t))
                    executed = jnp.where(by_expert, executed, jnp.asarray(actions[:, k]))
                    steps.append({**positions(state), "actions": executed, "labels": intent})
                    state = env.step(state, executed)
                call += 1
            final = jax.device_get(state)
            trajectory = {k: np.stack([jax.device_get(s[k]) for s in steps]) for k in steps[0]}
            for i, seed in enumerate(chunk):
                n = int(final.t[i])
                episode = {k: v[:n, i] for k, v in trajectory.items()}
                frames = renderer.render(episode["qpos"], episode["mocap_pos"], episode["mocap_quat"])
                yield seed, {**frames, **episode, "success": np.asarray(final.success[i])}
