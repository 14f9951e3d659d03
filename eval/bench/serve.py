"""Benchmark: the policy server under load, batching off and on, through openpi's own websocket client.

One server (`openpi_patch.serve.PolicyServer`, in this process) serves a shipped agent's policy with fixed
noise, so that every distinct request has one right answer, computed here first. For each mode and client
count, a separate process (openpi-client's `WebsocketClientPolicy`, one thread and connection per client)
sends `--requests` requests per client as fast as answers come back; it reports requests per second,
latency percentiles, and how many answers matched their request's (nothing lost or crossed). Modes: one
request per call (batching off) and `--max-batch` requests per call (batching on, no waiting window: a
batch is what queued while the policy was busy).

    stmerge-bench-serve --readme docs/openpi.md     # agents/ft128, 1 / 4 / 16 clients (~5 min)
    stmerge-bench-serve --smoke                      # tiny, for CI
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import textwrap

import numpy as np

from openpi_patch.policy import Pi05Policy
from openpi_patch.serve import PolicyServer, packb
from stmerge_eval.arguments import positive_int
from stmerge_eval.presets import apply_smoke
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import describe_machine, machine_info
from stmerge_jax import checkpoints

ROOT = pathlib.Path(__file__).resolve().parents[2]  # the repository (an editable install)
AGENT = ROOT / "agents" / "ft128"

CLIENTS = textwrap.dedent("""
    import json, sys, threading, time
    import numpy as np
    from openpi_client import msgpack_numpy, websocket_client_policy as wcp
    port, clients, per_client, path = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    data = msgpack_numpy.unpackb(open(path, "rb").read())
    out, lock = [], threading.Lock()
    connections = [wcp.WebsocketClientPolicy("127.0.0.1", port) for _ in range(clients)]
    def run(c):
        for i in range(per_client):
            index = (c * 7 + i) % len(data["requests"])
            start = time.monotonic()
            actions = connections[c].infer(data["requests"][index])["actions"]
            ms = (time.monotonic() - start) * 1e3
            with lock:
                out.append((ms, bool(np.allclose(actions, data["expected"][index], atol=1e-4))))
    start = time.monotonic()
    threads = [threading.Thread(target=run, args=(c,)) for c in range(clients)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    wall = time.monotonic() - start
    print(json.dumps({"wall_s": wall, "ms": [o[0] for o in out], "matching": sum(o[1] for o in out)}))
""")


def requests_for(policy: Pi05Policy, count: int) -> list[dict]:
    """Distinct valid requests for the policy: random camera images, states and prompts."""
    c, out = policy.config, []
    for i in range(count):
        rng = np.random.default_rng(i)
        out.append({"image": {k: rng.integers(0, 256, (*c.resolution, 3), dtype=np.uint8) for k in c.prefix_cameras},
                    "image_mask": {k: np.True_ for k in c.prefix_cameras},
                    "state": rng.standard_normal(c.action_dim).astype(np.float32),
                    "tokenized_prompt": rng.integers(1, c.vocab_size, c.max_token_len).astype(np.int32),
                    "tokenized_prompt_mask": np.arange(c.max_token_len) < 4 + i % 8})
    return out


def run(agent: pathlib.Path, client_counts: list[int], per_client: int, max_batch: int, distinct: int) -> dict:
    model, params = checkpoints.load_policy(agent / "policy")
    policy = Pi05Policy(model, params, fresh_noise=False)
    requests = requests_for(policy, distinct)
    expected = [policy.infer(r)["actions"] for r in requests]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "requests.msgpack"
        path.write_bytes(packb({"requests": requests, "expected": expected}))
        for batch in (1, max_batch):
            server = PolicyServer(policy, host="127.0.0.1", port=0, max_batch=batch)
            server.serve_in_background(timeout_s=900)
            for clients in client_counts:
                before = server.stats
                done = subprocess.run([sys.executable, "-c", CLIENTS, str(server.port), str(clients),
                                       str(per_client), str(path)], capture_output=True, text=True, timeout=3600)
                if done.returncode != 0:
                    raise RuntimeError(f"the clients failed: {done.stderr[-2000:]}")
                out, after = json.loads(done.stdout.strip().splitlines()[-1]), server.stats
                calls = after["batches"] - before["batches"] if batch > 1 else after["requests"] - before["requests"]
                ms = np.asarray(out["ms"])
                rows.append({"max_batch": batch, "clients": clients, "requests": len(ms), "matching": out["matching"],
                             "requests_per_s": len(ms) / out["wall_s"], "p50_ms": float(np.percentile(ms, 50)),
                             "p90_ms": float(np.percentile(ms, 90)), "p99_ms": float(np.percentile(ms, 99)),
                             "policy_calls": calls, "mean_batch": len(ms) / max(calls, 1)})
                print(json.dumps(rows[-1]))
    return {"agent": str(agent.relative_to(ROOT)) if agent.is_relative_to(ROOT) else str(agent),
            "resolution": list(model.config.resolution), "tokens_per_camera": model.config.tokens_per_camera,
            "per_client": per_client, "distinct_requests": distinct, "machine": machine_info(), "rows": rows}


def markdown(result: dict) -> str:
    lines = ["| batching | clients | requests/s | p50 ms | p90 ms | p99 ms | policy calls | requests per call | "
             "answers right |", "|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        mode = "off" if r["max_batch"] == 1 else f"on (max {r['max_batch']})"
        lines.append(f"| {mode} | {r['clients']} | {r['requests_per_s']:.1f} | {r['p50_ms']:.0f} | {r['p90_ms']:.0f} | "
                     f"{r['p99_ms']:.0f} | {r['policy_calls']} | {r['mean_batch']:.2f} | "
                     f"{r['matching']}/{r['requests']} |")
    m = result["machine"]
    lines += ["", f"`{result['agent']}`'s policy ({result['resolution'][0]} px, {result['tokens_per_camera']} tokens "
              f"per camera, no merging) served on localhost with fixed noise; openpi-client's `WebsocketClientPolicy`, "
              f"one connection and thread per client in another process, {result['per_client']} requests each over "
              f"{result['distinct_requests']} distinct requests, every answer checked against the request's own. "
              f"jax {m['jax']} on {m['backend']} ({describe_machine(m)}), {m['date']}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="stmerge-bench-serve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agent", type=pathlib.Path, default=AGENT, help="agent directory whose policy to serve")
    p.add_argument("--clients", type=positive_int, nargs="+", default=[1, 4, 16], help="concurrent clients")
    p.add_argument("--requests", type=positive_int, default=25, help="requests per client")
    p.add_argument("--max-batch", type=positive_int, default=16, help="the batching mode's largest batch")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results"))
    p.add_argument("--readme", type=pathlib.Path, help="markdown page whose bench_serve block to refresh (docs/openpi.md)")
    p.add_argument("--smoke", action="store_true", help="the 32-px agent, 1 and 2 clients, 3 requests each (CI)")
    args = p.parse_args(argv)
    if args.smoke:
        apply_smoke(args, "bench serve")
        args.agent = ROOT / "agents" / args.agent
    if args.max_batch < 2:
        p.error(f"--max-batch must be >= 2 for a batching mode, got {args.max_batch}")
    if not (args.agent / "policy").is_dir():
        p.error(f"--agent: {args.agent} has no policy/ folder (an agent directory, e.g. agents/ft128)")
    result = run(args.agent, args.clients, args.requests, args.max_batch, distinct=8)
    write_results(args.out, "bench_serve_smoke" if args.smoke else "bench_serve", result, markdown(result),
                  args.readme, "bench_serve")


if __name__ == "__main__":
    main()
