"""Merging under openpi's sharding: the merge step, SigLIP with a schedule and pi0.5 give the results of one device
with the batch sharded over a (batch, fsdp) mesh and the parameters sharded FSDP-style, as openpi shards them.

The check runs in a subprocess with four forced host devices (XLA reads the device count when its backend
starts, and this process has one already). openpi's rule (`openpi.training.sharding.fsdp_sharding`): a
parameter of two or more dimensions and at least `min_size_mbytes` is split along its largest axis that the
fsdp axis divides, everything else replicated; the batch is split over both mesh axes together. Here the
size threshold is 0 so that the small test models' parameters are split too.
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

TESTS = pathlib.Path(__file__).resolve().parent

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    import stmerge_jax as sm
    from stmerge_jax.models import pi05, siglip

    assert jax.device_count() == 4, jax.devices()
    # openpi's mesh (`sharding.make_mesh`) has Auto axes under its jax 0.5.3; newer jax makes Explicit ones by
    # default (sharding in types), which this project does not support yet
    import inspect
    typed = "axis_types" in inspect.signature(jax.make_mesh).parameters
    mesh = jax.make_mesh((2, 2), ("batch", "fsdp"), **({"axis_types": (jax.sharding.AxisType.Auto,) * 2} if typed else {}))
    data_axis = NamedSharding(mesh, P(("batch", "fsdp")))
    replicated = NamedSharding(mesh, P())

    def fsdp(tree):
        # openpi's rule with no size threshold: the largest axis the fsdp axis divides, for arrays of rank >= 2
        def one(x):
            if x.ndim < 2:
                return jax.device_put(x, replicated)
            for axis in np.argsort(x.shape)[::-1]:
                if x.shape[axis] % mesh.shape["fsdp"] == 0:
                    spec = [None] * x.ndim
                    spec[axis] = "fsdp"
                    return jax.device_put(x, NamedSharding(mesh, P(*spec)))
            return jax.device_put(x, replicated)
        return jax.tree.map(one, tree)

    def batch(tree):
        return jax.tree.map(lambda x: jax.device_put(x, data_axis), tree)

    def diff(a, b):
        return max(float(jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32))))
                   for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    out, sharded_params = {}, 0
    # 1. one merge step (ST-Merge, local window) and ToMe as published, batch sharded
    grid = (2, 8, 8)
    x = jax.random.normal(jax.random.key(0), (8, 128, 32))
    keys = jax.random.normal(jax.random.key(1), (8, 128, 2, 16))
    for name, config, r in (("st-merge", sm.MergeConfig(stride=(1, 2, 2), sigma=1.5, window=2), 80),
                            ("tome", sm.tome_config(), 40)):
        step = jax.jit(lambda x, k, c=config, r=r: sm.merge(x, k, sm.init_state(8, grid), r, c))
        one, many = step(x, keys), step(batch(x), batch(keys))
        out[f"merge {name}"] = diff(one, many)
        out[f"merge {name} sources equal"] = bool(jnp.all(one[1].source == many[1].source))
        out[f"merge {name} output sharded"] = not many[0].sharding.is_fully_replicated

    # 2. SigLIP with a merge schedule, parameters FSDP-sharded
    images = jax.random.uniform(jax.random.key(2), (4, 1, 112, 112, 3), minval=-1, maxval=1)
    schedule = sm.keep_ratio_schedule((1, 8, 8), 0.3, sm.MergeConfig(stride=(1, 2, 2), sigma=1.5, window=2), [0, 1])
    img = siglip.Module(num_classes=64, variant="S/14", pool_type="none", scan=True, dtype_mm="float32",
                        schedule=schedule)
    params = img.init(jax.random.key(3), images)["params"]
    apply = jax.jit(lambda p, x: img.apply({"params": p}, x)[0])
    sharded = fsdp(params)
    sharded_params += sum(not a.sharding.is_fully_replicated for a in jax.tree.leaves(sharded))
    out["siglip"] = diff(apply(params, images), apply(sharded, batch(images)))

    # 3. pi0.5 (the openpi fixture's small config, ST-Merge in its SigLIP): loss and sampled actions
    sys.path.insert(0, sys.argv[1])
    from openpi_fixtures import pi05_small

    _, config, params, small = pi05_small()
    config = dataclasses.replace(config, schedule=sm.keep_ratio_schedule(
        config.grid, 0.3, sm.MergeConfig(sigma=2.0, window=2), [0, 1]))
    policy = pi05.Pi05(config)
    obs = jax.tree.map(lambda a: np.concatenate([a] * 4)[:4], small)  # a batch of 4: one example a device
    actions = jax.random.normal(jax.random.key(4), (4, config.action_horizon, config.action_dim))
    noise = jax.random.normal(jax.random.key(5), (4, config.action_horizon, config.action_dim))
    loss = jax.jit(lambda p, o, a: policy.compute_loss(p, jax.random.key(6), o, a))
    sample = jax.jit(lambda p, o, n: policy.sample_actions(p, jax.random.key(7), o, num_steps=3, noise=n))
    sharded = fsdp(params)
    sharded_params += sum(not a.sharding.is_fully_replicated for a in jax.tree.leaves(sharded))
    obs_s = pi05.Observation(images=batch(obs.images), image_masks=batch(obs.image_masks), state=batch(obs.state),
                             tokenized_prompt=batch(obs.tokenized_prompt),
                             tokenized_prompt_mask=batch(obs.tokenized_prompt_mask))
    out["pi05 loss"] = diff(loss(params, obs, actions), loss(sharded, obs_s, batch(actions)))
    out["pi05 actions"] = diff(sample(params, obs, noise), sample(sharded, obs_s, batch(noise)))
    out["sharded parameters"] = sharded_params
    print(json.dumps(out))
""")


def test_merging_gives_one_devices_results_under_openpis_sharding(tmp_path):
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_force_host_platform_device_count=4").strip()}
    script = tmp_path / "sharded.py"
    script.write_text(SCRIPT)
    run = subprocess.run([sys.executable, str(script), str(TESTS)], capture_output=True, text=True, env=env,
                         timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["sharded parameters"] > 10
    for name in ("st-merge", "tome"):
        assert out[f"merge {name} sources equal"] and out[f"merge {name} output sharded"], out
        assert out[f"merge {name}"] < 1e-5, out
    assert out["siglip"] < 1e-4 and out["pi05 loss"] < 1e-4 and out["pi05 actions"] < 1e-4, out
