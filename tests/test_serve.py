"""The policy server against openpi's real client (the PyPI `openpi-client`, in its own numpy < 2 venv)."""

import json
import os
import subprocess
import sys
import textwrap
import urllib.request

import jax
import numpy as np
import pytest

from openpi_patch import serve
from openpi_patch.policy import Pi05Policy
from openpi_patch.serve import PolicyServer, packb, unpackb
from stmerge_jax import checkpoints
from stmerge_jax.flops import ViTSize
from stmerge_jax.models import gemma, pi05
from stmerge_jax.schedule import method_schedule

CONFIG = pi05.Pi05Config(
    vision=ViTSize(32, 2, 64, 2, (14, 14)), paligemma_variant=gemma.GemmaConfig(32, 2, 64, 2, 1, 16),
    action_expert_variant=gemma.GemmaConfig(16, 2, 32, 2, 1, 16), action_dim=8, action_horizon=4, max_token_len=8,
    dtype="float32", vocab_size=64, resolution=(112, 112), masked_cameras=("right_wrist_0_rgb",),
    schedule=method_schedule("st-merge", (1, 8, 8), 0.5, [0]))


class _Counting(Pi05Policy):
    calls = 0

    def infer(self, obs):
        type(self).calls += 1
        return super().infer(obs)


@pytest.fixture(scope="module")
def policy():
    model = pi05.Pi05(CONFIG)
    return _Counting(model, model.init(jax.random.key(0)), fresh_noise=False)


@pytest.fixture(scope="module")
def server(policy):
    server = PolicyServer(policy, host="127.0.0.1", port=0)
    server.serve_in_background(timeout_s=120)
    return server


@pytest.fixture(scope="module")
def batching_server(policy):
    server = PolicyServer(policy, host="127.0.0.1", port=0, max_batch=4, batch_window_ms=20)
    server.serve_in_background(timeout_s=300)
    return server


@pytest.fixture(scope="module")
def client_python(tmp_path_factory):
    """A venv with the PyPI openpi-client (it pins numpy < 2), apart from ours.

    openpi-client 0.1.2 imports typing_extensions without declaring it, so it is installed too.
    """
    venv = tmp_path_factory.mktemp("openpi_client_venv")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "openpi-client", "numpy<2", "typing_extensions"], check=True,
                   env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
    return python


def _requests(count: int) -> list[dict]:
    """Distinct valid requests (their prompts differ)."""
    out = []
    for i in range(count):
        rng = np.random.default_rng(i)
        out.append({"image": {k: rng.integers(0, 256, (112, 112, 3), dtype=np.uint8) for k in CONFIG.prefix_cameras},
                    "image_mask": {k: np.True_ for k in CONFIG.prefix_cameras},
                    "state": np.zeros(8, np.float32), "tokenized_prompt": rng.integers(0, 64, 8).astype(np.int32),
                    "tokenized_prompt_mask": np.arange(8) < 3 + i % 5})
    return out


def _run_client(python, server, tmp_path, script: str, requests=None, expected=None) -> dict:
    if requests is not None:
        (tmp_path / "requests.msgpack").write_bytes(packb({"requests": requests, "expected": expected}))
    code = textwrap.dedent(f"""
        import json, sys, threading, time
        import numpy as np
        from openpi_client import msgpack_numpy, websocket_client_policy as wcp
        PORT = {server.port}
        def load():
            return msgpack_numpy.unpackb(open({str(tmp_path / 'requests.msgpack')!r}, 'rb').read())
        """) + textwrap.dedent(script)
    done = subprocess.run([str(python), "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_warm_up_before_serving_and_health(policy, server):
    assert type(policy).calls >= 1  # compiled before the port opened
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as response:
        assert response.status == 200 and response.read() == b"OK\n"


def test_metadata_and_a_round_trip(policy, server, client_python, tmp_path):
    requests = _requests(1)
    out = _run_client(client_python, server, tmp_path, """
        client = wcp.WebsocketClientPolicy("127.0.0.1", PORT)
        data = load()
        first = client.infer(data["requests"][0])
        second = client.infer(data["requests"][0])
        print(json.dumps({"metadata": client.get_server_metadata(), "shape": list(first["actions"].shape),
                          "dtype": str(first["actions"].dtype), "timing": sorted(second["server_timing"]),
                          "first_timing": sorted(first["server_timing"]),
                          "equal": bool(np.allclose(first["actions"], data["expected"][0], atol=1e-6))}))
        """, requests, [policy.infer(requests[0])["actions"]])
    assert out["metadata"] == json.loads(json.dumps(policy.metadata))
    assert out["shape"] == [4, 8] and out["dtype"] == "float32" and out["equal"]
    assert out["first_timing"] == ["infer_ms"] and out["timing"] == ["infer_ms", "prev_total_ms"]


def test_bad_requests_get_an_error_frame_and_serving_goes_on(server, client_python, tmp_path):
    requests = _requests(1)
    out = _run_client(client_python, server, tmp_path, """
        import websockets.sync.client
        client = wcp.WebsocketClientPolicy("127.0.0.1", PORT)
        good = load()["requests"][0]
        errors = []
        nan_state = np.array(good["state"], np.float32)
        nan_state[2] = np.nan
        inf_image = {**good["image"]}
        first = sorted(inf_image)[0]
        inf_image[first] = np.full(np.shape(inf_image[first]), np.inf, np.float32)
        for bad in [{**good, "state": np.zeros(3, np.float32)}, {k: v for k, v in good.items() if k != "image"},
                    {**good, "colour": np.zeros(1)}, {**good, "state": nan_state}, {**good, "image": inf_image}]:
            try:
                client.infer(bad)
            except RuntimeError as e:
                errors.append(str(e).strip().splitlines()[-1])
        after = client.infer(good)["actions"].shape
        raw = websockets.sync.client.connect(f"ws://127.0.0.1:{PORT}", compression=None, max_size=None)
        raw.recv()
        raw.send(b"not msgpack at all")
        reply = raw.recv()
        raw.send(msgpack_numpy.Packer().pack(good))
        again = msgpack_numpy.unpackb(raw.recv())["actions"].shape
        print(json.dumps({"errors": errors, "after": list(after), "raw_is_text": isinstance(reply, str),
                          "again": list(again)}))
        """, requests, [])
    assert len(out["errors"]) == 5
    assert "state must be (B, 8)" in out["errors"][0]
    assert "images must have keys" in out["errors"][1]
    assert "unknown request keys ['colour']" in out["errors"][2]
    assert "request['state'] holds 1 non-finite value(s)" in out["errors"][3]
    assert "request['image'][" in out["errors"][4] and "non-finite" in out["errors"][4]
    assert out["after"] == [4, 8] and out["raw_is_text"] and out["again"] == [4, 8]


@pytest.mark.parametrize("batching", [False, True])
def test_load_from_four_clients_loses_and_crosses_nothing_and_a_client_leaving_mid_call_harms_no_one(
        batching, policy, server, batching_server, client_python, tmp_path):
    requests = _requests(8)
    expected = [policy.infer(r)["actions"] for r in requests]
    served = batching_server if batching else server
    out = _run_client(client_python, served, tmp_path, """
        import urllib.request
        import websockets.sync.client
        data = load()
        results, lock = [], threading.Lock()
        def run(client_id):
            client = wcp.WebsocketClientPolicy("127.0.0.1", PORT)
            for i in range(30):
                index = (client_id * 3 + i) % len(data["requests"])
                start = time.monotonic()
                actions = client.infer(data["requests"][index])["actions"]
                ms = (time.monotonic() - start) * 1e3
                with lock:
                    results.append((bool(np.allclose(actions, data["expected"][index], atol=1e-5)), ms))
        def leave():  # sends a request and closes before its answer: the call goes on without it
            for _ in range(5):
                raw = websockets.sync.client.connect(f"ws://127.0.0.1:{PORT}", compression=None, max_size=None)
                raw.recv()
                raw.send(msgpack_numpy.Packer().pack(data["requests"][0]))
                raw.close()
        threads = [threading.Thread(target=run, args=(c,)) for c in range(4)] + [threading.Thread(target=leave)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        ms = sorted(r[1] for r in results)
        stats = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{PORT}/stats", timeout=10).read())
        print(json.dumps({"answered": len(results), "matching": sum(r[0] for r in results),
                          "p50_ms": ms[len(ms) // 2], "p95_ms": ms[int(len(ms) * 0.95)], "stats": stats}))
        """, requests, expected)
    print("load test:", json.dumps(out))  # pytest -s shows the figures
    assert out["answered"] == 120 and out["matching"] == 120, out
    stats = out["stats"]
    if batching:
        assert 1 < stats["largest_batch"] <= 4 and stats["mean_batch"] > 1 and stats["batched_requests"] >= 120, stats
    else:
        assert stats["batches"] == 0 and stats["requests"] >= 120, stats


def test_batching_needs_a_policy_that_can_batch(policy):
    class Plain:
        def infer(self, obs):
            return {}

    with pytest.raises(ValueError, match="max_batch 4 needs a policy with prepare"):
        PolicyServer(Plain(), max_batch=4)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="max_batch must be an int >= 1"):
            PolicyServer(policy, max_batch=bad)
    with pytest.raises(ValueError, match="batch_window_ms must be a number in \\[0, 1000\\]"):
        PolicyServer(policy, max_batch=2, batch_window_ms=-1)
    assert PolicyServer(policy, max_batch=6).buckets() == [1, 2, 4, 6]


def test_check_finite_names_the_field():
    serve.check_finite({"state": np.ones(3), "image": {"a": np.zeros((2, 2), np.uint8)}, "prompt": "hi", "n": 3})
    with pytest.raises(ValueError, match=r"request\['image'\]\['a'\] holds 2 non-finite value\(s\) .* of 4"):
        serve.check_finite({"image": {"a": np.array([[np.nan, 0], [np.inf, 1]])}})
    with pytest.raises(ValueError, match=r"request\['x'\]\[1\] holds 1 non-finite"):
        serve.check_finite({"x": [1.0, float("-inf")]})


def test_wire_format_is_openpis():
    data = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": {"d": [1, "x"]}}
    back = unpackb(packb(data))
    np.testing.assert_array_equal(back["a"], data["a"])
    assert back["b"] == 3 and back["b"].dtype == np.int64 and back["c"] == {"d": [1, "x"]}
    with pytest.raises(ValueError, match="unsupported dtype"):
        packb({"o": np.array([object()])})
    with pytest.raises(ValueError, match="must have an infer"):
        PolicyServer(object())


def test_command_line_builds_the_checkpoint_policy(tmp_path):
    model = pi05.Pi05(CONFIG)
    path = checkpoints.save_policy(tmp_path / "policy", CONFIG, model.init(jax.random.key(0)))
    args = serve.parse_args(["--checkpoint", str(path), "--method", "tome", "--keep", "0.25", "--layers", "0", "1",
                             "--resolution", "224", "--port", "0"])
    served = serve.build_policy(args)
    assert served.metadata["resolution"] == [224, 224] and served.metadata["tokens_per_camera"] == 64
    assert served.infer(served.example())["actions"].shape == (4, 8)
    unmerged = serve.build_policy(serve.parse_args(["--checkpoint", str(path), "--method", "none"]))
    assert unmerged.metadata["tokens_per_camera"] == 64 and unmerged.metadata["schedule"] == {"steps": []}
    with pytest.raises(SystemExit):
        serve.parse_args(["--checkpoint", str(path), "--keep", "1.5"])
    with pytest.raises(SystemExit):
        serve.parse_args(["--openpi-config", "pi05_libero"])
