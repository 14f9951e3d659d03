"""Training over several devices (`fit(..., devices=N)`, `stmerge-vla train --devices N`): the same run as on one
device, to float rounding. Checked in a subprocess with two forced host devices (XLA reads the device count
when its backend starts, and this process has one already)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, pathlib, sys
    import jax, jax.numpy as jnp, numpy as np
    from stmerge_eval.policy import train

    assert jax.device_count() == 2, jax.devices()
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

    out = {}
    params = {"w": jnp.zeros((5, 3)), "b": jnp.zeros(3)}
    for devices in (1, 2):
        result = train.fit(pathlib.Path(sys.argv[1]) / f"d{devices}", train.Trainer(loss_fn, config), params,
                           config, batches, progress=False, devices=devices)
        out[devices] = jax.tree.map(lambda a: np.asarray(a).tolist(), result)
    errors = []
    for bad in ((3, 8), (2, 7), (0, 8)):
        try:
            train.data_parallel(*bad)
        except ValueError as e:
            errors.append(str(e))
    print(json.dumps({"one": out[1], "two": out[2], "errors": errors}))
""")


def test_training_over_two_devices_is_the_one_device_run(tmp_path):
    pytest.importorskip("optax")
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_force_host_platform_device_count=2").strip()}
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True, text=True, env=env,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    import numpy as np

    for key in ("w", "b"):
        np.testing.assert_allclose(out["two"][key], out["one"][key], atol=1e-6)
    assert np.abs(np.asarray(out["one"]["b"])).max() > 1e-4  # it trained (from zeros)
    assert "devices must be an int in [1, 2]" in out["errors"][0] and "got 3" in out["errors"][0]
    assert "batch size 7 must be a multiple of the devices (2)" in out["errors"][1]
    assert "got 0" in out["errors"][2]
