"""openpi_patch on openpi's real Pi0 (pi05=True, dummy gemma, a small SigLIP); skipped where openpi is absent.

openpi is not on PyPI: put its src/ on PYTHONPATH (with its pinned jax 0.5.3 / flax 0.10.2 /
numpy < 2 and its own dependencies) to run this module.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pi0_config = pytest.importorskip("openpi.models.pi0_config", reason="openpi is not installed")

import flax.nnx as nnx  # noqa: E402
import flax.traverse_util  # noqa: E402
from openpi.models import model as _model  # noqa: E402
from openpi.models import siglip as openpi_siglip  # noqa: E402

import openpi_patch  # noqa: E402
import stmerge_jax as sm  # noqa: E402
from stmerge_jax.models import siglip  # noqa: E402

SMALL = {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 4, "patch_size": (14, 14)}  # the pi05 fixture's
WRIST = "right_wrist_0_rgb"
CONFIG = pi0_config.Pi0Config(pi05=True, paligemma_variant="dummy", action_expert_variant="dummy", action_horizon=10,
                              max_token_len=16, dtype="float32")


@pytest.fixture(autouse=True)
def small_siglip(monkeypatch):
    """Pi0 asks for So400m/14; both factories get the fixture's small SigLIP instead."""
    monkeypatch.setattr(openpi_siglip, "decode_variant", lambda variant: dict(SMALL))
    monkeypatch.setattr(siglip, "decode_variant", lambda variant: dict(SMALL))
    yield
    openpi_patch.disable()


def _observation(resolution=224, wrist=(False, True)):
    rng = np.random.default_rng(0)
    images = {k: jnp.asarray(rng.uniform(-1, 1, (2, resolution, resolution, 3)), jnp.float32) for k in _model.IMAGE_KEYS}
    masks = {k: jnp.ones(2, bool) for k in _model.IMAGE_KEYS} | {WRIST: jnp.asarray(wrist)}
    return _model.Observation(images=images, image_masks=masks, state=jnp.zeros((2, 32)),
                              tokenized_prompt=jnp.asarray(rng.integers(0, 1000, (2, 16)), jnp.int32),
                              tokenized_prompt_mask=jnp.ones((2, 16), bool))


def _shapes(state):
    return {k: np.shape(v) for k, v in flax.traverse_util.flatten_dict(state.to_pure_dict()).items()}


def _with_params(model, params):
    nnx.update(model, params)
    return model


def _sample(model, obs):
    noise = jax.random.normal(jax.random.key(1), (2, 10, 32))
    return np.asarray(model.sample_actions(jax.random.key(0), obs, noise=noise))


@pytest.fixture(scope="module")
def reference():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(openpi_siglip, "decode_variant", lambda variant: dict(SMALL))
        model = CONFIG.create(jax.random.key(0))
        # perturb every parameter (openpi zero-initialises the SigLIP head and adaRMS, which would hide the images)
        state = nnx.state(model)
        leaves, treedef = jax.tree.flatten(state)
        keys = jax.random.split(jax.random.key(3), len(leaves))
        state = treedef.unflatten([x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])
        model = _with_params(model, state)
        return model, state, _sample(model, _observation())


def test_patch_without_merging_is_openpis_model(reference):
    _, params, actions = reference
    with openpi_patch.enabled():
        model = CONFIG.create(jax.random.key(0))
    assert _shapes(nnx.state(model)) == _shapes(params)
    np.testing.assert_allclose(_sample(_with_params(model, params), _observation()), actions, atol=1e-5)


def test_merging_inside_openpi(reference):
    _, params, actions = reference
    schedule = sm.keep_ratio_schedule((1, 16, 16), 0.3, sm.MergeConfig(sigma=1.5, window=2), [0, 1])
    with openpi_patch.enabled(schedule):
        model = _with_params(CONFIG.create(jax.random.key(0)), params)
    tokens, mask, _ = model.embed_prefix(_model.preprocess_observation(None, _observation()))
    assert tokens.shape == (2, 3 * 77 + 16, 64) and mask.shape == (2, 3 * 77 + 16)
    merged = _sample(model, _observation())
    assert np.isfinite(merged).all() and not np.allclose(merged, actions, atol=1e-3)
    loss = model.compute_loss(jax.random.key(2), _observation(), jnp.asarray(actions), train=False)
    assert loss.shape == (2, 10) and np.isfinite(loss).all()


def test_dropping_the_masked_wrist_camera_is_exact(reference):
    _, params, _ = reference
    obs = _observation(wrist=(False, False))
    plain = _sample(_with_params(CONFIG.create(jax.random.key(0)), params), obs)
    with openpi_patch.enabled(masked_cameras=[WRIST]):  # applies to calls made while enabled
        model = _with_params(CONFIG.create(jax.random.key(0)), params)
        np.testing.assert_allclose(_sample(model, obs), plain, atol=2e-6)
        with pytest.raises(Exception, match="dropped by openpi_patch"):
            _sample(model, _observation(wrist=(False, True)))


def test_higher_resolution_with_224_weights(reference):
    _, params, _ = reference
    with openpi_patch.enabled(resolution=(448, 448)):
        model = CONFIG.create(jax.random.key(0))
        assert _shapes(nnx.state(model)) == _shapes(params)
        model = _with_params(model, params)
        actions = _sample(model, _observation(448))
        tokens, _, _ = model.embed_prefix(_model.preprocess_observation(None, _observation(448)))
    assert tokens.shape == (2, 3 * 1024 + 16, 64) and np.isfinite(actions).all()


def test_serving_an_openpi_policy(reference):
    import asyncio
    import threading

    import websockets.sync.client
    from openpi.policies import policy as openpi_policy

    from openpi_patch.policy import OpenpiPolicy
    from openpi_patch.serve import PolicyServer, packb, unpackb

    model, _, _ = reference
    served = OpenpiPolicy(openpi_policy.Policy(model, metadata={"name": "dummy pi05"}), CONFIG)
    server = PolicyServer(served, host="127.0.0.1", port=0)
    started = threading.Event()
    threading.Thread(target=lambda: asyncio.run(server.run(started)), daemon=True).start()
    assert started.wait(300)
    obs = jax.tree.map(lambda x: np.asarray(x[0]), _observation()).to_dict()
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
        assert unpackb(ws.recv()) == {"name": "dummy pi05"}
        ws.send(packb(obs))
        reply = unpackb(ws.recv())
    assert reply["actions"].shape == (10, 32) and "infer_ms" in reply["server_timing"]


FSDP = """
import jax, jax.numpy as jnp, numpy as np
import flax.nnx as nnx
from openpi.models import model as _model, pi0_config, siglip as openpi_siglip
from openpi.training import sharding
import openpi_patch
import stmerge_jax as sm
from stmerge_jax.models import siglip

assert jax.device_count() == 4, jax.devices()
small = {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 4, "patch_size": (14, 14)}
openpi_siglip.decode_variant = siglip.decode_variant = lambda variant: dict(small)
config = pi0_config.Pi0Config(pi05=True, paligemma_variant="dummy", action_expert_variant="dummy", action_horizon=10,
                              max_token_len=16, dtype="float32")
rng = np.random.default_rng(0)
images = {k: rng.uniform(-1, 1, (4, 224, 224, 3)).astype(np.float32) for k in _model.IMAGE_KEYS}
obs = _model.Observation(images=images, image_masks={k: np.ones(4, bool) for k in _model.IMAGE_KEYS},
                         state=np.zeros((4, 32), np.float32),
                         tokenized_prompt=rng.integers(0, 1000, (4, 16)).astype(np.int32),
                         tokenized_prompt_mask=np.ones((4, 16), bool))
noise = jax.random.normal(jax.random.key(1), (4, 10, 32))
schedule = sm.keep_ratio_schedule((1, 16, 16), 0.3, sm.MergeConfig(sigma=1.5, window=2), [0, 1])
with openpi_patch.enabled(schedule):
    model = config.create(jax.random.key(0))
graphdef, state = nnx.split(model)
leaves, treedef = jax.tree.flatten(state)  # perturbed: openpi zero-initialises the SigLIP head and adaRMS
keys = jax.random.split(jax.random.key(3), len(leaves))
state = treedef.unflatten([x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])

def sample(state, obs, noise):
    return nnx.merge(graphdef, state).sample_actions(jax.random.key(0), obs, noise=noise)

one = np.asarray(jax.jit(sample)(state, obs, noise))
mesh = sharding.make_mesh(num_fsdp_devices=2)  # openpi's (batch, fsdp) mesh and its parameter rule
state_sharding = sharding.fsdp_sharding(state, mesh, min_size_mbytes=0)
data = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(sharding.DATA_AXIS))
split = [s for s in jax.tree.leaves(state_sharding) if any(a is not None for a in s.spec)]
with sharding.set_mesh(mesh):
    sharded = np.asarray(jax.jit(sample, in_shardings=(state_sharding, data, data))(
        jax.device_put(state, state_sharding), jax.device_put(obs, data), jax.device_put(noise, data)))
print("split", len(split), "of", len(jax.tree.leaves(state_sharding)))
print("diff", float(np.abs(sharded - one).max()), float(np.abs(one).max()))
"""


def test_merging_under_openpis_fsdp_sharding():
    """openpi's mesh (batch x fsdp) and fsdp_sharding, the patched model merging: the one-device actions."""
    import os
    import re
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_force_host_platform_device_count=4").strip()}
    run = subprocess.run([sys.executable, "-c", FSDP], capture_output=True, text=True, env=env, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    split, total = map(int, re.search(r"split (\d+) of (\d+)", run.stdout).groups())
    diff, scale = map(float, re.search(r"diff (\S+) (\S+)", run.stdout).groups())
    assert split > total // 4 and diff < 1e-4 and scale > 0.1, run.stdout
