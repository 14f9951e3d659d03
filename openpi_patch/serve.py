"""A websocket policy server that speaks openpi's wire protocol (its `openpi-client` works unchanged).

On connect the server sends the policy's metadata (msgpack-numpy); then each binary frame
is an observation dict, answered with the action dict plus `server_timing` (`infer_ms`,
and from the second request `prev_total_ms`); an error is answered with a text frame
holding the traceback, and the connection stays open. `GET /healthz` answers OK.

Where it does better than openpi's server: the policy is compiled (one warm-up call)
before the port opens; inference runs in a worker thread, so pings and other clients are
served meanwhile (requests are queued and run one at a time, each answered on its own
connection, or with --max-batch gathered into batched calls; `GET /stats` counts them); `infer_ms` is measured with the result on the host; a bad request (including one
holding NaN or infinity anywhere) gets an error frame and serving goes on.

  stmerge-serve --checkpoint agents/ft128/policy --method st-merge --keep 0.3 --layers 0 1   # a shipped agent's policy
  stmerge-serve --openpi-config pi05_libero --openpi-checkpoint <dir> --method st-merge --keep 0.5

(`python -m openpi_patch.serve` is the same command.) A stmerge_jax checkpoint takes openpi's model inputs
(images, masks, state, tokenized prompt), as a policy after openpi's input transforms.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import http
import json
import logging
import threading
import time
import traceback

import msgpack
import numpy as np
import websockets
import websockets.asyncio.server as ws_server

logger = logging.getLogger("openpi_patch.serve")


# openpi_client.msgpack_numpy's encoding, so that its client and ours read each other's frames.
def _pack_default(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in "VOc":
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_hook(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj) -> bytes:
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes):
    return msgpack.unpackb(data, object_hook=_unpack_hook)


def check_finite(obj, path: str = "request") -> None:
    """Raise ValueError naming the first field of a request (nested dicts, lists, arrays, numbers) that holds
    NaN or infinity: a policy would answer it with actions as if it were valid."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            check_finite(value, f"{path}[{key!r}]")
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            check_finite(value, f"{path}[{i}]")
    elif isinstance(obj, (float, np.floating, np.ndarray)) and np.asarray(obj).dtype.kind in "fc":
        bad = ~np.isfinite(np.asarray(obj))
        if bad.any():
            raise ValueError(f"{path} holds {int(bad.sum())} non-finite value(s) (NaN or infinity) of "
                             f"{np.asarray(obj).size}: every number in a request must be finite")


class PolicyServer:
    """Serves an object with `infer(obs) -> dict` (and optionally `metadata`, `example()`).

    With `max_batch` > 1 the policy must also have `prepare(obs)` (check one request, raise ValueError) and
    `infer_prepared(list) -> list[dict]` (one call for several): requests that arrive while the policy is busy,
    up to `max_batch`, are answered by one batched call, each client getting its own answer. `batch_window_ms`
    waits that long after a request for others to join it; at 0 (the default) nothing waits, so a lone request
    is as fast as without batching and batches form only under load. A batch is padded (with copies of its
    last request, whose answers are dropped) to a power of two, so that at most log2(max_batch) + 1 shapes
    are ever compiled, all of them before the port opens. `GET /stats` answers the counts as JSON.
    """

    def __init__(self, policy, host: str = "0.0.0.0", port: int = 8000, metadata: dict | None = None, *,
                 max_batch: int = 1, batch_window_ms: float = 0.0):
        if not callable(getattr(policy, "infer", None)):
            raise ValueError(f"policy must have an infer(obs) method, got {type(policy).__name__}")
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ValueError(f"max_batch must be an int >= 1, got {max_batch!r}")
        if not (isinstance(batch_window_ms, (int, float)) and 0 <= batch_window_ms <= 1000):
            raise ValueError(f"batch_window_ms must be a number in [0, 1000], got {batch_window_ms!r}")
        if max_batch > 1 and not all(callable(getattr(policy, m, None)) for m in ("prepare", "infer_prepared")):
            raise ValueError(f"max_batch {max_batch} needs a policy with prepare(obs) and infer_prepared(list); "
                             f"{type(policy).__name__} has not both: serve it with max_batch=1")
        self._policy, self._host, self._port = policy, host, port
        self._max_batch, self._window = max_batch, batch_window_ms / 1e3
        self._metadata = metadata if metadata is not None else dict(getattr(policy, "metadata", {}) or {})
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="infer")
        self._stats = {"requests": 0, "errors": 0, "batches": 0, "batched_requests": 0, "largest_batch": 0}
        self._started = time.monotonic()
        self.port: int | None = None  # the bound port, once serving

    @property
    def stats(self) -> dict:
        """Requests answered, error frames, policy calls and the requests they held, since the server started."""
        s = dict(self._stats)
        s["mean_batch"] = s["batched_requests"] / s["batches"] if s["batches"] else 0.0
        s["uptime_s"] = time.monotonic() - self._started
        s["max_batch"], s["batch_window_ms"] = self._max_batch, self._window * 1e3
        return s

    def buckets(self) -> list[int]:
        """The batch sizes a batched call is padded to: powers of two below max_batch, and max_batch."""
        sizes, b = [], 1
        while b < self._max_batch:
            sizes.append(b)
            b *= 2
        return sizes + [self._max_batch]

    def warm_up(self) -> float:
        """Compile the policy (every batch size it will be called with): its own `warm_up()`, else calls on its
        `example()`; returns ms."""
        start = time.monotonic()
        if self._max_batch > 1:
            example = self._policy.prepare(self._policy.example())
            for size in self.buckets():
                self._policy.infer_prepared([example] * size)
        elif callable(getattr(self._policy, "warm_up", None)):
            self._policy.warm_up()
        elif callable(getattr(self._policy, "example", None)):
            self._policy.infer(self._policy.example())
        else:
            logger.warning("the policy has neither warm_up() nor example(): the first request will compile it")
        return (time.monotonic() - start) * 1e3

    def serve_forever(self, started=None) -> None:
        """Serve until interrupted; `started` (a threading Event) is set once listening (for a server thread)."""
        asyncio.run(self.run(started))

    def serve_in_background(self, timeout_s: float = 600) -> int:
        """Serve from a daemon thread; return the bound port once listening (after the warm-up), or raise
        RuntimeError if that takes longer than `timeout_s`."""
        started = threading.Event()
        threading.Thread(target=self.serve_forever, args=(started,), daemon=True).start()
        if not started.wait(timeout=timeout_s):
            raise RuntimeError(f"the policy server did not start within {timeout_s:.0f} s")
        return self.port

    async def run(self, started=None) -> None:
        """Warm up, then serve until cancelled; `started.set()` (an asyncio or threading Event) once listening."""
        ms = self.warm_up()
        logger.info("warm-up took %.0f ms", ms)
        self._queue: asyncio.Queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batcher()) if self._max_batch > 1 else None
        try:
            async with ws_server.serve(self._handle, self._host, self._port, compression=None, max_size=None,
                                       process_request=self._http) as server:
                self.port = server.sockets[0].getsockname()[1]
                logger.info("serving on %s:%d (max batch %d)", self._host, self.port, self._max_batch)
                if started is not None:
                    started.set()
                await server.serve_forever()
        finally:
            if batcher is not None:
                batcher.cancel()

    def _infer(self, obs):
        start = time.monotonic()
        out = _on_host(self._policy.infer(obs))
        return out, (time.monotonic() - start) * 1e3

    def _infer_batch(self, prepared: list) -> tuple[list[dict], float]:
        start = time.monotonic()
        size = next(b for b in self.buckets() if b >= len(prepared))
        outs = self._policy.infer_prepared(prepared + [prepared[-1]] * (size - len(prepared)))
        return [_on_host(o) for o in outs[:len(prepared)]], (time.monotonic() - start) * 1e3

    async def _batcher(self) -> None:
        """Take what waits in the queue (up to max_batch, within the window), run it as one call, answer each."""
        loop = asyncio.get_running_loop()
        while True:
            items = [await self._queue.get()]
            deadline = loop.time() + self._window
            while len(items) < self._max_batch:
                try:
                    items.append(self._queue.get_nowait())
                    continue
                except asyncio.QueueEmpty:
                    pass
                if loop.time() >= deadline:
                    break
                try:
                    items.append(await asyncio.wait_for(self._queue.get(), deadline - loop.time()))
                except asyncio.TimeoutError:
                    break
            self._stats["batches"] += 1
            self._stats["batched_requests"] += len(items)
            self._stats["largest_batch"] = max(self._stats["largest_batch"], len(items))
            try:
                outs, ms = await loop.run_in_executor(self._worker, self._infer_batch, [p for p, _ in items])
            except Exception as e:  # the whole call failed: every request in it gets the error
                for _, future in items:
                    if not future.done():
                        future.set_exception(e)
                continue
            for (_, future), out in zip(items, outs):
                if not future.done():  # a client that left mid-batch has no one waiting
                    future.set_result((out, ms))

    async def _answer(self, obs) -> tuple[dict, float]:
        loop = asyncio.get_running_loop()
        check_finite(obs)
        if self._max_batch == 1:
            return await loop.run_in_executor(self._worker, self._infer, obs)
        future = loop.create_future()
        await self._queue.put((self._policy.prepare(obs), future))
        return await future

    async def _handle(self, websocket) -> None:
        await websocket.send(packb(self._metadata))
        prev_total = None
        while True:
            try:
                message = await websocket.recv()
            except websockets.ConnectionClosed:
                return
            start = time.monotonic()
            try:
                if isinstance(message, str):
                    raise ValueError("expected a binary msgpack frame with an observation dict, got a text frame")
                action, infer_ms = await self._answer(unpackb(message))
            except Exception:  # the client gets the traceback; the connection and the server go on
                self._stats["errors"] += 1
                try:
                    await websocket.send(traceback.format_exc())
                except websockets.ConnectionClosed:
                    return
                continue
            action = {**action, "server_timing": {"infer_ms": infer_ms}}
            if prev_total is not None:
                action["server_timing"]["prev_total_ms"] = prev_total
            try:
                await websocket.send(packb(action))
            except websockets.ConnectionClosed:
                return
            self._stats["requests"] += 1
            prev_total = (time.monotonic() - start) * 1e3

    def _http(self, connection, request):
        if request.path == "/stats":
            return connection.respond(http.HTTPStatus.OK, json.dumps(self.stats) + "\n")
        return _health_check(connection, request)


def _on_host(out) -> dict:
    return {k: np.asarray(v) if hasattr(v, "__array__") else v for k, v in dict(out).items()}


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


def _schedule(args, grid):
    from stmerge_jax.schedule import MergeSchedule, method_schedule

    if args.method == "none":
        return MergeSchedule()
    return method_schedule(args.method, grid, args.keep, args.layers)


def build_policy(args):
    """The policy the command line names: a stmerge_jax checkpoint or an openpi one."""
    if args.checkpoint:
        import dataclasses

        from openpi_patch.policy import Pi05Policy
        from stmerge_jax import checkpoints

        policy, params = checkpoints.load_policy(args.checkpoint)
        config = policy.config
        if args.resolution:
            config = dataclasses.replace(config, resolution=(args.resolution, args.resolution))
        config = dataclasses.replace(config, schedule=_schedule(args, config.grid))
        return Pi05Policy(type(policy)(config), params, seed=args.seed, num_steps=args.num_steps)
    import openpi_patch

    resolution = (args.resolution or 224,) * 2
    openpi_patch.enable(_schedule(args, (1, resolution[0] // 14, resolution[1] // 14)), resolution=resolution)
    from openpi.policies import policy_config
    from openpi.training import config as train_config

    from openpi_patch.policy import OpenpiPolicy

    config = train_config.get_config(args.openpi_config)
    return OpenpiPolicy(policy_config.create_trained_policy(config, args.openpi_checkpoint), config.model)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="stmerge-serve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="stmerge_jax policy checkpoint (checkpoints.save_policy)")
    source.add_argument("--openpi-config", help="openpi training config name (needs openpi installed)")
    parser.add_argument("--openpi-checkpoint", help="openpi checkpoint directory, with --openpi-config")
    parser.add_argument("--method", choices=["none", "tome", "st-merge"], default="st-merge",
                        help="merging in SigLIP: none, ToMe as published, or ST-Merge (default)")
    parser.add_argument("--keep", type=float, default=0.5, help="share of each camera's tokens kept")
    parser.add_argument("--layers", type=int, nargs="+", default=[0, 1, 2], help="SigLIP layers that merge")
    parser.add_argument("--resolution", type=int, help="image size in px (default: the checkpoint's)")
    parser.add_argument("--num-steps", type=int, default=10, help="flow-matching steps (stmerge_jax policies)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the flow-matching noise (a fresh key per call)")
    parser.add_argument("--host", default="0.0.0.0", help="address to listen on (0.0.0.0: every interface)")
    parser.add_argument("--port", type=int, default=8000, help="0: any free port")
    parser.add_argument("--max-batch", type=int, default=1,
                        help="answer up to this many concurrent requests with one batched call (stmerge_jax "
                             "checkpoints; default 1: one at a time)")
    parser.add_argument("--batch-window-ms", type=float, default=0.0,
                        help="with --max-batch: how long a request waits for others to join it (default 0: only "
                             "requests already waiting join)")
    args = parser.parse_args(argv)
    if args.openpi_config and not args.openpi_checkpoint:
        parser.error("--openpi-config needs --openpi-checkpoint")
    if not 0 < args.keep <= 1:
        parser.error(f"--keep must be in (0, 1], got {args.keep}")
    if args.max_batch < 1:
        parser.error(f"--max-batch must be >= 1, got {args.max_batch}")
    if not 0 <= args.batch_window_ms <= 1000:
        parser.error(f"--batch-window-ms must be in [0, 1000], got {args.batch_window_ms}")
    if args.max_batch > 1 and args.openpi_config:
        parser.error("--max-batch > 1 needs a stmerge_jax --checkpoint: openpi's Policy answers one example a call")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    PolicyServer(build_policy(args), args.host, args.port, max_batch=args.max_batch,
                 batch_window_ms=args.batch_window_ms).serve_forever()


if __name__ == "__main__":
    main()
