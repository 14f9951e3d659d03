"""Training and evaluation over several devices (`fit(..., devices=N)`, `closed_loop.evaluate(..., devices=N)`,
`--devices N`) and training over two processes joined by jax.distributed: the same results as on one device, to
float rounding. Checked in subprocesses with two forced host devices, or two processes of one device each (XLA
reads the device count when its backend starts, and this process has one already)."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

# A linear model fitted by `train.fit`; its batches and noise depend only on the step, as the agents' do.
FIT = textwrap.dedent("""
    import json, pathlib, sys
    import jax, jax.numpy as jnp, numpy as np
    from stmerge_eval.policy import train

    config = train.TrainConfig(steps=6, batch_size=8, warmup_steps=1, checkpoint_every=3, log_every=3)
    w = jax.random.normal(jax.random.key(0), (5, 3))
    x = np.asarray(jax.random.normal(jax.random.key(1), (64, 5)))

    def loss_fn(params, inputs, rng):  # noise drawn from rng for the whole batch, as the flow-matching loss does
        xs, ys = inputs
        noise = jax.random.normal(rng, ys.shape)
        return jnp.mean((xs @ params["w"] + params["b"] - ys - 0.01 * noise) ** 2)

    def batches(start):
        for step in range(start, 10**6):
            pick = np.random.default_rng([0, step]).integers(0, len(x), config.batch_size)
            yield jnp.asarray(x[pick]), jnp.asarray(x[pick] @ np.asarray(w) + 1.0)

    def run(workdir, devices):
        params = {"w": jnp.zeros((5, 3)), "b": jnp.zeros(3)}
        result = train.fit(pathlib.Path(workdir), train.Trainer(loss_fn, config), params, config, batches,
                           progress=False, devices=devices)
        return jax.tree.map(lambda a: np.asarray(a).tolist(), result)
""")

SCRIPT = FIT + textwrap.dedent("""
    from stmerge_eval.parallel import DataParallel

    assert jax.device_count() == 2, jax.devices()
    out = {devices: run(pathlib.Path(sys.argv[1]) / f"d{devices}", devices) for devices in (1, 2)}
    errors = []
    for make in (lambda: DataParallel(3), lambda: DataParallel(2).check_batch(7), lambda: DataParallel(0),
                 lambda: DataParallel(2).split({"x": np.float32(1.0)}), lambda: DataParallel(2).check_batches(9, 4)):
        try:
            make()
        except ValueError as e:
            errors.append(str(e))
    DataParallel(2).check_batches(10, 4)  # batches of 4, 4 and 2: each splits
    print(json.dumps({"one": out[1], "two": out[2], "errors": errors}))
""")

# Each of two processes sees one CPU device; jax.distributed joins them into one run of two devices.
HOSTS = textwrap.dedent("""
    import sys
    from stmerge_eval import parallel

    parallel.initialize(sys.argv[2], 2, int(sys.argv[3]))  # before anything starts jax's backend
""") + FIT + textwrap.dedent("""
    assert (jax.process_count(), jax.device_count(), jax.local_device_count()) == (2, 2, 1), jax.devices()
    print(json.dumps(run(sys.argv[1], 2)))
""")


def _two_devices() -> dict:
    return {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                        " --xla_force_host_platform_device_count=2").strip()}


def _last_json(run: subprocess.CompletedProcess):
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_training_over_two_devices_is_the_one_device_run(tmp_path):
    pytest.importorskip("optax")
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True,
                         env=_two_devices(), timeout=600)
    out = _last_json(run)
    for key in ("w", "b"):
        np.testing.assert_allclose(out["two"][key], out["one"][key], atol=1e-6)
    assert np.abs(np.asarray(out["one"]["b"])).max() > 1e-4  # it trained (from zeros)
    assert "devices must be an int in [1, 2]" in out["errors"][0] and "got 3" in out["errors"][0]
    assert "batch size 7 must be a multiple of the devices (2)" in out["errors"][1]
    assert "got 0" in out["errors"][2]
    assert "needs a leading (batch) axis; got a scalar" in out["errors"][3]
    assert "clips in a batch (--batch, and the last one) 1 must be a multiple of the devices (2)" in out["errors"][4]


def test_training_over_two_processes_is_the_one_process_run(tmp_path):
    """Two processes joined by jax.distributed (as two hosts would be), checkpointing into one directory."""
    pytest.importorskip("optax")
    with socket.socket() as s:  # a free loopback port for the coordinator
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [str(tmp_path / "run"), f"127.0.0.1:{port}"]
    procs = [subprocess.Popen([sys.executable, "-c", HOSTS, *args, str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = []
    for proc in procs:
        stdout, stderr = proc.communicate(timeout=600)
        outs.append(_last_json(subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)))
    single = subprocess.run([sys.executable, "-c", FIT + "\nprint(json.dumps(run(sys.argv[1], 1)))",
                             str(tmp_path / "single")], capture_output=True, text=True, timeout=600)
    one = _last_json(single)
    for key in ("w", "b"):
        np.testing.assert_allclose(outs[0][key], one[key], atol=1e-6)
        np.testing.assert_allclose(outs[1][key], one[key], atol=1e-6)
    written = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert written == ["checkpoints", "loss.png", "metrics.jsonl"], written  # one set, by process 0 and orbax
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["3", "6"]
    steps = [json.loads(line)["step"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [3, 6]  # logged once, not once per process


EVALUATE = textwrap.dedent("""
    import json, sys
    from stmerge_eval import runtime
    runtime.configure()
    import jax, numpy as np
    from stmerge_eval.loops import closed_loop
    from stmerge_eval.parallel import DataParallel
    from stmerge_eval.policy.agent import load_agent
    from stmerge_eval.sim import scenes
    from stmerge_eval.sim.env import Env
    from stmerge_eval.sim.experts import episode_keys
    from stmerge_eval.sim.render import Renderer

    assert jax.device_count() == 2, jax.devices()
    agent, task = load_agent(sys.argv[1]), scenes.covered_tasks()[0]
    env, seeds, out = Env(task), closed_loop.split_seeds("validation", 4), {"chunk": {}, "loop": {}}
    reset_keys, run_keys = episode_keys(task.name, seeds)
    state = env.reset(reset_keys)
    with Renderer(env.mj_model, agent.resolution) as renderer:
        obs = agent.observation(renderer.render_state(state), np.asarray(env.robot_state(state)), [task.language] * 4)
        noise = closed_loop.policy_noise(agent, run_keys, 0)
        for devices in (1, 2):
            parallel = DataParallel(devices)
            placed = closed_loop.replicated(agent, parallel)
            chunk = placed.sample(run_keys[0], *parallel.split((obs, noise)))
            out["chunk"][devices] = np.asarray(parallel.fetch(chunk)).tolist()
            o = closed_loop.run_episodes(placed, env, renderer, seeds, 5, 12, parallel)
            out["loop"][devices] = {k: np.asarray(o[k]).tolist() for k in ("success", "length", "robot_state")}
        try:
            closed_loop.run_episodes(agent, env, renderer, seeds[:3], 5, 12, DataParallel(2))
        except ValueError as e:
            out["error"] = str(e)
    print(json.dumps(out))
""")


def test_evaluation_over_two_devices_is_the_one_device_run():
    run = subprocess.run([sys.executable, "-c", EVALUATE, str(ROOT / "agents" / "base32")], capture_output=True,
                         text=True, env=_two_devices(), timeout=600)
    out = _last_json(run)
    # the policy's actions agree to float rounding (2e-7 here, as between batch sizes on one device) ...
    np.testing.assert_allclose(out["chunk"]["2"], out["chunk"]["1"], atol=1e-5)
    # ... which 12 closed-loop steps amplify to about 1e-3 of the state; other episodes differ by far more. (Over 23
    # steps one episode's grasp came out differently on one machine's CPU: the closed loop is chaotic past contact.)
    one, two = out["loop"]["1"], out["loop"]["2"]
    assert one["length"] == two["length"] == [12] * 4 and one["success"] == two["success"]
    states = np.asarray(one["robot_state"])
    np.testing.assert_allclose(two["robot_state"], states, atol=1e-2)
    assert min(np.abs(states[i] - states[j]).max() for i in range(4) for j in range(i)) > 0.05
    assert "number of episodes in a batch 3 must be a multiple of the devices (2)" in out["error"]


VIDEO = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from stmerge_eval.loops import video_qa
    from stmerge_eval.parallel import DataParallel
    from stmerge_eval.policy.video_model import load_model, predict_fn
    from stmerge_jax.schedule import MergeSchedule, method_schedule

    assert jax.device_count() == 2, jax.devices()
    model = load_model(sys.argv[1])
    clips = np.random.default_rng(0).integers(0, 256, (8, model.frames, model.resolution, model.resolution, 3),
                                              np.uint8)
    out = {}
    for name, schedule in (("baseline", MergeSchedule()),
                           ("st-merge", video_qa.variants(model, 0.3, [model.encoder.full_attention[0]], 1.0, 1.0)
                            ["+ positional correction (ST-Merge)"]["schedule"])):
        predict = predict_fn(model.module(schedule))
        for devices in (1, 2):
            parallel = DataParallel(devices)
            answers = video_qa.answers_of(predict, parallel.replicate(model.params), clips, 4, parallel)
            out[f"{name} {devices}"] = answers.tolist()
    print(json.dumps(out))
""")


def test_video_answers_over_two_devices_are_the_one_device_answers():
    run = subprocess.run([sys.executable, "-c", VIDEO, str(ROOT / "models" / "videoqa" / "model")],
                         capture_output=True, text=True, env=_two_devices(), timeout=600)
    out = _last_json(run)
    for name in ("baseline", "st-merge"):
        assert out[f"{name} 2"] == out[f"{name} 1"] and np.asarray(out[f"{name} 1"]).shape[0] == 8
