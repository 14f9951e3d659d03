"""Demonstrations that start where an agent went: the agent drives, then the expert takes over and finishes.

A policy trained on the expert's states drifts, in the closed loop, into states the expert never visited, and
nothing in its data shows how to get out of them. DAgger (Ross et al. 2011) asks the expert what to do in the
states the agent reaches; the scripted experts cannot answer that for a state they did not drive to: each is a
phase machine whose phase advances only when the hand reaches the phase's goal, so run beside an agent it stays in
its first phase and labels nearly every step "rise to the approach height, fingers open" (measured: 0.1% of 41318
such labels closed the fingers, against 64% of the demonstrations'; an agent fine-tuned on them succeeded 0 times
in 200, docs/closed_loop.md). Here the expert takes over instead (as in human-gated DAgger, where a person takes the
controls): each episode is driven by the agent as in the closed loop (`loops.closed_loop`: both cameras and the
state at each call, a chunk predicted, its first `replan` actions executed) up to a takeover step drawn per
episode, then the expert drives it to the end from the state the agent left, its phase machine started afresh but
going on from the phase that state is in (`sim.experts`: from the lift with the object already between closed
fingers, from the descent with open fingers over its grasp point; started from its approach instead, the first form
opened the fingers on a held object in a quarter of the takeovers, docs/closed_loop.md).
The episode is recorded from the takeover on, as demonstrations are (`data.dataset`; its frames drawn afterwards
from the recorded positions, its labels the expert's intent, its manifest entry naming the agent and the step),
so that training reads the expert's recoveries from the agent's own mistakes like any other demonstration (the
failed ones are left out, as failed demonstrations are).

Episode `seed` of a task is placed as the demonstrations' and the evaluation's episodes of that seed are, and its
takeover step and policy noise come from its own key, so an episode does not depend on its batch. An episode the
agent finishes before its takeover is not recorded.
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


def takeover_steps(keys: jax.Array, share: float, limit: int) -> np.ndarray:
    """The step [B] at which the expert takes each episode over: uniform in [0, share * limit], each its own draw."""
    last = int(share * limit)
    return np.asarray(jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 1 << 30), (), 0, last + 1))(keys))


def policy_demonstrations(agent: Agent, task, seeds: list[int], batch: int, noise: float, takeover: float,
                          replan: int, driver: str):
    """Yield (seed, episode arrays as `data.demos.demonstrations` gives them, its manifest entry's extra fields) for
    each seed the agent has not finished by its takeover step, `batch` at a time (module docstring). noise: the
    expert's action noise; takeover: the latest takeover as a share of the suite's step limit, in [0, 1); driver:
    how the manifest names the agent."""
    if not 0.0 <= takeover < 1.0:
        raise ValueError(f"takeover (the latest takeover step, as a share of the step limit) must be in [0, 1), "
                         f"got {takeover}")
    if not 1 <= replan <= agent.horizon:
        raise ValueError(f"replan must be in [1, {agent.horizon}] (the agent's horizon), got {replan}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    agent.tokenizer.encode([task.language], np.zeros((1, STATE_DIM)))  # a prompt it cannot read: refused now
    env = Env(task)
    expert = experts.Expert(env, noise=noise)
    act = jax.jit(expert.__call__)
    positions = jax.jit(lambda s: {"state": env.robot_state(s), "qpos": s.data.qpos, "mocap_pos": s.data.mocap_pos,
                                   "mocap_quat": s.data.mocap_quat})
    limit = env.max_steps
    with Renderer(env.mj_model, agent.resolution) as renderer:
        for start in range(0, len(seeds), batch):
            chunk = list(seeds[start:start + batch])
            reset_keys, run_keys = experts.episode_keys(task.name, chunk)
            handover = takeover_steps(run_keys, takeover, limit)
            state = env.reset(reset_keys)
            fresh = expert.init(state, jax.vmap(jax.random.fold_in, (0, None))(run_keys, limit))  # the demos' draws
            carry, steps, actions, prompts = fresh, [], None, [task.language] * len(chunk)
            while not bool(np.all(state.done)) and len(steps) < limit:
                t = len(steps)
                if t % replan == 0 and t < handover.max():
                    obs = agent.observation(renderer.render_state(state), np.asarray(env.robot_state(state)), prompts)
                    actions, _ = agent.actions(agent.sample(run_keys[0], obs, noise=policy_noise(agent, run_keys,
                                                                                                  t // replan)))
                if (handover == t).any():  # the expert's machine starts afresh (at the state's phase) here
                    taking = jnp.asarray(handover == t)
                    carry = jax.tree.map(lambda f, c: jnp.where(taking.reshape((-1,) + (1,) * (c.ndim - 1)), f, c),
                                         fresh, carry)
                carry, executed, intent = act(carry, state, jax.vmap(jax.random.fold_in, (0, None))(run_keys, t))
                if t < handover.max():
                    executed = jnp.where(jnp.asarray(handover <= t)[:, None], executed,
                                         jnp.asarray(actions[:, t % replan]))
                steps.append({**positions(state), "actions": executed, "labels": intent})
                state = env.step(state, executed)
            final = jax.device_get(state)
            trajectory = {k: np.stack([jax.device_get(s[k]) for s in steps]) for k in steps[0]}
            for i, seed in enumerate(chunk):
                first, n = int(handover[i]), int(final.t[i])
                if n <= first:  # the agent finished (or the limit came) before the takeover: nothing of the expert's
                    continue
                episode = {k: v[first:n, i] for k, v in trajectory.items()}
                frames = renderer.render(episode["qpos"], episode["mocap_pos"], episode["mocap_quat"])
                yield seed, {**frames, **episode, "success": np.asarray(final.success[i])}, \
                    {"driver": driver, "takeover": first}
