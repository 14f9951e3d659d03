"""Episodes driven through openpi's websocket client against this project's policy server, as a robot would."""

from __future__ import annotations

import collections
import statistics
import time

import jax.numpy as jnp
import numpy as np

from stmerge_eval.loops import closed_loop
from stmerge_eval.policy.agent import Agent, AgentPolicy
from stmerge_eval.sim.bddl import Task
from stmerge_eval.sim.env import Env, openpi_observation, release_compiled
from stmerge_eval.sim.experts import episode_keys
from stmerge_eval.sim.render import Renderer


def client_episode(client, env, renderer, seed: int, replan: int, max_steps: int | None = None) -> dict:
    """One episode driven through openpi's `WebsocketClientPolicy`, as openpi's LIBERO example: ask for a chunk
    when the plan is empty, execute its first `replan` actions; until success or the step limit (the
    suite's, or `max_steps`). Returns success, length, round-trip ms."""
    state = env.reset(episode_keys(env.task.name, [seed])[0])
    plan, round_trip, server_ms = collections.deque(), [], []
    limit = env.max_steps if max_steps is None else min(max_steps, env.max_steps)
    while not bool(state.done[0]) and int(state.t[0]) < limit:
        if not plan:
            frames = renderer.render_state(state)
            (request,) = openpi_observation(frames, np.asarray(env.robot_state(state)), env.task.language)
            start = time.perf_counter()
            answer = client.infer(request)
            round_trip.append((time.perf_counter() - start) * 1e3)
            server_ms.append(answer["server_timing"]["infer_ms"])
            plan.extend(answer["actions"][:replan])
        state = env.step(state, jnp.asarray(plan.popleft())[None])
    return {"success": bool(state.success[0]), "length": int(state.t[0]), "round_trip_ms": round_trip,
            "server_infer_ms": server_ms}


def run_client(agent: Agent, tasks: list[Task], seeds: list[int], replan: int, max_steps: int | None,
               repeats: int) -> dict:
    """Serve `agent` with `openpi_patch.serve` on a loopback port, drive every (task, seed) episode through
    openpi's `WebsocketClientPolicy`, and time the same agent in process. Returns the episodes and the
    medians (each connection's first call left out: it warms up)."""
    from openpi_client import websocket_client_policy  # openpi's client, installed with --no-deps

    from openpi_patch.serve import PolicyServer  # the serve extra, needed only here

    port = PolicyServer(AgentPolicy(agent), host="127.0.0.1", port=0).serve_in_background()
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    episodes, start = [], time.perf_counter()
    for task in tasks:
        env = Env(task)
        with Renderer(env.mj_model, agent.resolution) as renderer:
            if not episodes:
                inputs = closed_loop.first_inputs(env, renderer, seeds[0])
            for seed in seeds:
                out = client_episode(client, env, renderer, seed, replan, max_steps)
                episodes.append({"task": task.name, **out})
                print(f"{task.name} seed {seed}: success {out['success']}, {out['length']} steps")
        release_compiled()
    (in_process,) = closed_loop.latencies_ms([(agent, agent.observation(*inputs))], repeats)
    trips = [ms for e in episodes for ms in e["round_trip_ms"][1:]]
    served = [ms for e in episodes for ms in e["server_infer_ms"][1:]]
    return {"resolution": agent.resolution, "episodes": episodes, "replan": replan, "max_steps": max_steps,
            "successes": sum(e["success"] for e in episodes), "count": len(episodes), "calls": len(trips),
            "repeats": repeats, "round_trip_ms": statistics.median(trips), "server_infer_ms": statistics.median(served),
            "in_process_ms": in_process, "seconds": time.perf_counter() - start}
