"""Benchmark: the cost of one merge step against one So400m-sized SigLIP layer.

Both are timed in the same process and run, jitted, at N = 256, 1296 and 5329 tokens
(224, 512 and 1024 px with patch 14; openpi's VALID patch conv floors 512/14 and
1024/14 to 36 and 73). Each step removes about half of the tokens (N/2, or ToMe's cap
on an odd grid): local-window ST-Merge with stride (1, 2, 2) (sigma 1, the window that covers its prior, so it matches
exactly what the dense matcher matches), the same prior with the dense matcher, and
ToMe's dense bipartite matching.

  stmerge-bench-merge                     # full sizes, about 3 minutes on 2 cores
  stmerge-bench-merge --smoke             # tiny sizes, seconds (CI)
  stmerge-bench-merge --readme docs/benchmarks.md  # also refresh the docs table
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import dataclasses
import pathlib

import jax
import jax.numpy as jnp
from tqdm import tqdm

import stmerge_jax as sm
from stmerge_eval.report.files import write_results
from stmerge_eval.report.timing import describe_machine, machine_info, time_call
from stmerge_jax.models.siglip import Encoder1DBlock


@dataclasses.dataclass(frozen=True)
class Sizes:
    width: int
    mlp: int
    heads: int
    grids: dict  # label -> (T, H, W)
    repeats: int


FULL = Sizes(width=1152, mlp=4304, heads=16, grids={"224px": (1, 16, 16), "512px": (1, 36, 36), "1024px": (1, 73, 73)},
             repeats=5)
SMOKE = Sizes(width=64, mlp=128, heads=4, grids={"smoke-a": (1, 8, 8), "smoke-b": (1, 16, 16)}, repeats=2)

def methods(grid) -> dict[str, tuple[sm.MergeConfig, int]]:
    """The merge steps to time: name -> (config, r), all removing the same r (about N/2)."""
    state = sm.init_state(1, grid)
    prior = sm.MergeConfig(stride=(1, 2, 2), sigma=1.0)
    configs = {
        "st-merge window": dataclasses.replace(prior, window=sm.covering_window(prior, grid)),
        "st-merge dense": prior,
        "tome dense": sm.tome_config(),
    }
    r = min(state.num_tokens // 2, *(sm.max_merge(state, c) for c in configs.values()))
    return {name: (config, r) for name, config in configs.items()}


def run(sizes: Sizes) -> dict:
    layer = Encoder1DBlock(mlp_dim=sizes.mlp, num_heads=sizes.heads)  # one SigLIP layer
    head_dim = sizes.width // sizes.heads
    rows = []
    for label, grid in tqdm(sizes.grids.items(), desc="bench_merge", unit="size"):
        n = grid[0] * grid[1] * grid[2]
        kx, kk, kp = jax.random.split(jax.random.key(n), 3)
        x = jax.random.normal(kx, (1, n, sizes.width), jnp.float32)
        keys = jax.random.normal(kk, (1, n, sizes.heads, head_dim), jnp.float32)
        params = layer.init(kp, x)
        row = {"resolution": label, "grid": list(grid), "tokens": n,
               "layer_ms": time_call(jax.jit(lambda p, x: layer.apply(p, x)[0]), params, x, repeats=sizes.repeats)}
        state = sm.init_state(1, grid)
        for name, (config, r) in methods(grid).items():
            step = jax.jit(lambda x, k, s, config=config, r=r: sm.merge(x, k, s, r, config)[0])
            ms = time_call(step, x, keys, state, repeats=sizes.repeats)
            row[name] = {"ms": ms, "percent_of_layer": 100.0 * ms / row["layer_ms"], "us_per_token": 1e3 * ms / n,
                         "r": r, "window": config.window}
        rows.append(row)
    return {"sizes": dataclasses.asdict(sizes), "machine": machine_info(), "rows": rows}


def markdown(result: dict) -> str:
    names = [k for k in result["rows"][0] if isinstance(result["rows"][0][k], dict)]
    head = "| resolution | N | layer ms | " + " | ".join(f"{n} ms (% of layer, us/token)" for n in names) + " |"
    lines = [head, "|" + "---|" * (3 + len(names))]
    for row in result["rows"]:
        cells = [f"{row[n]['ms']:.1f} ({row[n]['percent_of_layer']:.1f}%, {row[n]['us_per_token']:.2f})" for n in names]
        lines.append(f"| {row['resolution']} | {row['tokens']} | {row['layer_ms']:.1f} | " + " | ".join(cells) + " |")
    m, s = result["machine"], result["sizes"]
    lines.append("")
    lines.append(
        f"Layer: width {s['width']}, mlp {s['mlp']}, {s['heads']} heads, float32, batch 1; each step removes "
        f"about N/2 tokens; median of {s['repeats']} calls; jax {m['jax']} on {m['backend']} ({describe_machine(m)}), {m['date']}."
    )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="stmerge-bench-merge", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, for CI")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results"), help="folder for JSON and markdown")
    parser.add_argument("--readme", type=pathlib.Path, help="markdown page whose bench_merge block to refresh (docs/benchmarks.md)")
    args = parser.parse_args(argv)
    result = run(SMOKE if args.smoke else FULL)
    stem = "bench_merge_smoke" if args.smoke else "bench_merge"
    write_results(args.out, stem, result, markdown(result), args.readme, "bench_merge")

if __name__ == "__main__":
    main()
