"""XLA's per-op times of a jitted call, grouped by what each op does.

`op_profile` takes a compiled call (`jax.jit(fn).lower(*args).compile()`, the one a benchmark times), runs it
once untraced, then `calls` times under `jax.profiler.trace`, and sums the trace's op events (each names its HLO instruction) per category. An op's category comes from the
instructions it runs, read from the compiled module's text (a fusion: those of the computation it calls):

- "matmul": a dot or a convolution, or a custom call to a matrix library (the work the FLOPs model counts);
- "data movement": only slices, copies, transposes, concatenations, pads, broadcasts and updates in place
  (e.g. a layer's weights cut out of a stacked tree, outputs written into a scan's stack);
- "merge bookkeeping": a gather, scatter, sort or other custom call (a merge's top-r, its token gathers);
- "other": everything else (softmax, normalisation, elementwise).

Loops and calls are not counted themselves: the ops inside them are traced on their own. Ops run on several
threads at once, so the categories' sum can exceed the call's wall time; shares are of that sum.
"""

from __future__ import annotations

import collections
import gzip
import json
import pathlib
import re
import tempfile

import jax

CATEGORIES = ("matmul", "data movement", "merge bookkeeping", "other")
_MATMUL = {"dot", "convolution"}
_MERGE = {"gather", "scatter", "sort"}
_MOVEMENT = {"slice", "dynamic-slice", "copy", "transpose", "concatenate", "pad", "broadcast", "reshape",
             "dynamic-update-slice", "reverse", "iota"}
_PLUMBING = {"parameter", "constant", "bitcast", "tuple", "get-tuple-element"}
_CONTAINERS = {"while", "call", "conditional"}
_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\{$")
_INSTRUCTION = re.compile(r"^\s+(?:ROOT )?%?([\w.\-]+) = (.*)$")


def _opcode(rhs: str) -> str:
    """The opcode of an instruction's right-hand side `<type> <opcode>(...)`; the type may be a tuple. A custom call
    is named with its target, `custom-call:<target>`, since libraries' matrix products are custom calls too."""
    depth, i = 0, 0
    if rhs.startswith("("):
        for i, ch in enumerate(rhs):
            depth += {"(": 1, ")": -1}.get(ch, 0)
            if depth == 0:
                break
    rest = rhs[i + 1:].lstrip() if rhs.startswith("(") else rhs.split(" ", 1)[1]
    opcode = rest.split("(", 1)[0].strip()
    target = re.search(r'custom_call_target="([^"]*)"', rest) if opcode == "custom-call" else None
    return f"custom-call:{target[1]}" if target else opcode


def hlo_opcodes(hlo_text: str) -> dict[str, set[str]]:
    """Instruction name -> the opcodes it runs (its own, or for a fusion those of the computations it calls)."""
    computations: dict[str, list[tuple[str, str, str | None]]] = {}
    current = None
    for line in hlo_text.splitlines():
        if m := _COMPUTATION.match(line):
            current = computations.setdefault(m[1], [])
        elif current is not None and (m := _INSTRUCTION.match(line)):
            called = re.search(r"calls=%?([\w.\-]+)", m[2])
            current.append((m[1], _opcode(m[2]), called[1] if called else None))

    def runs(computation: str) -> set[str]:
        out = set()
        for _, opcode, called in computations.get(computation, []):
            out |= runs(called) if opcode == "fusion" and called else {opcode}
        return out

    return {name: (runs(called) if opcode == "fusion" and called else {opcode})
            for instructions in computations.values() for name, opcode, called in instructions}


def category(opcodes: set[str]) -> str | None:
    """The category of an op running `opcodes` (module docstring); None for loops and calls."""
    calls = {op.partition(":")[2].lower() for op in opcodes if op.startswith("custom-call")}
    if opcodes & _CONTAINERS:
        return None
    if opcodes & _MATMUL or any("matmul" in t or "conv" in t or "gemm" in t for t in calls):
        return "matmul"
    if opcodes & _MERGE or calls:
        return "merge bookkeeping"
    if opcodes - _PLUMBING <= _MOVEMENT:
        return "data movement"
    return "other"


def _trace_events(directory: pathlib.Path) -> list[dict]:
    files = sorted(directory.glob("**/*.trace.json.gz"))
    if not files:
        raise RuntimeError(f"jax.profiler wrote no trace under {directory}")
    with gzip.open(files[-1]) as f:
        return json.load(f)["traceEvents"]


def op_profile(compiled: jax.stages.Compiled, *args, calls: int = 2, top: int = 10) -> dict:
    """Per-category op milliseconds per call of `compiled(*args)` (module docstring), their shares, the call's
    wall time per call (traced) and the `top` costliest ops with their category."""
    if not isinstance(compiled, jax.stages.Compiled):
        raise TypeError(f"compiled must be jax.jit(fn).lower(*args).compile(), got {type(compiled).__name__}")
    if calls < 1 or top < 0:
        raise ValueError(f"calls must be >= 1 and top >= 0, got {calls} and {top}")
    text = compiled.as_text()
    module = re.search(r"^HloModule ([\w.\-]+)", text, re.M)
    kinds = hlo_opcodes(text)
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            for _ in range(calls):
                jax.block_until_ready(compiled(*args))
        events = _trace_events(pathlib.Path(tmp))
    per_op: collections.Counter = collections.Counter()
    first, last = float("inf"), 0.0
    for e in events:
        op = e.get("args", {}).get("hlo_op")
        if e.get("ph") != "X" or op is None or (module and e["args"].get("hlo_module") != module[1]):
            continue
        first, last = min(first, e["ts"]), max(last, e["ts"] + e["dur"])
        per_op[op] += e["dur"] / 1e3 / calls
    by_category = dict.fromkeys(CATEGORIES, 0.0)
    named = {}
    for op, ms in per_op.items():
        kind = category(kinds.get(op, {"unknown"}))
        if kind is not None:
            by_category[kind] += ms
            named[op] = (kind, ms)
    total = sum(by_category.values())
    return {"calls": calls, "op_ms": total, "traced_wall_ms": (last - first) / 1e3 / calls,
            "categories": {k: {"ms": v, "share": v / total if total else 0.0} for k, v in by_category.items()},
            "top": [{"op": op, "category": kind, "ms": ms}
                    for op, (kind, ms) in sorted(named.items(), key=lambda kv: -kv[1][1])[:top]]}
