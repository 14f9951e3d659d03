"""Demo: merge the patch tokens of a synthetic tabletop image with ToMe and with ST-Merge.

The tokens are the image's raw 14x14 patches and the matching keys their centred
pixels, so a merged token's feature is the mean of its patches and `unmerge` gives
back the picture the later layers would see. At equal token budgets the demo
prints how faithful that picture is (PSNR) and how far merged patches lie from their
token's position (spread: what a position-aware decoder loses), and saves the merge
maps side by side.

  stmerge-demo                 # writes results/demo_merge_maps.png and results/demo.json
  stmerge-demo --out docs/demo_merge_maps.png --results docs/results   # the docs' copy
"""

from __future__ import annotations

# isort: off
from stmerge_eval import runtime

runtime.configure()  # an entry point: XLA's flag and headless OpenGL before jax starts or mujoco is imported
# isort: on

import argparse
import dataclasses
import json
import pathlib

import jax.numpy as jnp
import numpy as np

import stmerge_jax as sm
from stmerge_eval.data.tabletop import PATCH, patches, tabletop
from stmerge_eval.files import atomic_write
from stmerge_eval.report.plots import merge_map, panels


def run_schedule(tokens: np.ndarray, grid, steps: list[tuple[sm.MergeConfig, int]]):
    x = jnp.asarray(tokens[None], jnp.float32)
    state = sm.init_state(1, grid)
    for config, r in steps:
        keys = x - x.mean(axis=1, keepdims=True)
        x, state = sm.merge(x, keys, state, r, config)
    return x, state


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="stmerge-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/demo_merge_maps.png"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results", type=pathlib.Path, default=pathlib.Path("results"),
                        help="folder for demo.json, the printed table as data")
    args = parser.parse_args(argv)

    image = tabletop(seed=args.seed)
    tokens = patches(image)
    rows = cols = image.shape[0] // PATCH
    grid, n = (1, rows, cols), rows * cols
    tome = sm.tome_config()

    def st_merge(stride, sigma=1.5):
        prior = sm.MergeConfig(stride=stride, sigma=sigma)
        return dataclasses.replace(prior, window=sm.covering_window(prior, grid)) if sigma else prior

    # ToMe's bipartite split removes at most half of the tokens per step (a second step
    # re-splits what the first left); ST-Merge's K queues remove up to (K-1)/K in one step.
    schedules = {
        "ToMe, keep 50%": [(tome, n // 2)],
        "ST-Merge, keep 50%": [(st_merge((1, 2, 2)), n // 2)],
        "ToMe, keep 25% (2 steps)": [(tome, n // 2), (tome, n // 4)],
        "ST-Merge, keep 25% (1 step)": [(st_merge((1, 3, 3)), 3 * n // 4)],
        # The prior prefers near over similar: at keep 25% it pairs patches across colour edges, which the
        # PSNR (colour only) counts and the spread (position) does not. Without it the same queues win on PSNR too.
        "ST-Merge, no prior, keep 25%": [(st_merge((1, 3, 3), sigma=None), 3 * n // 4)],
    }
    coords, table = sm.grid_coords(grid), []
    items = [("input, %d tokens" % n, image)]
    print("PSNR: the image as the merged tokens carry it (colour only); spread: RMS distance in patches of a patch "
          "from its token's centroid (what a position-aware decoder loses); max reach: the farthest patch from its "
          "token's anchor")
    print(f"{'schedule':30s} {'tokens':>6s} {'PSNR dB':>8s} {'spread':>7s} {'max reach':>9s}")
    for name, steps in schedules.items():
        x, state = run_schedule(tokens, grid, steps)
        recon = np.asarray(sm.unmerge(x, state))[0]
        psnr = 10 * np.log10(1.0 / np.mean((recon - tokens) ** 2))
        source, root = np.asarray(state.source[0]), np.asarray(state.root[0])
        spread = np.sqrt(np.mean(np.sum((coords - np.asarray(state.pos[0])[source]) ** 2, -1)))
        reach = np.linalg.norm(coords - coords[root[source]], axis=-1).max()  # patch -> its token's anchor
        print(f"{name:30s} {x.shape[1]:6d} {psnr:8.2f} {spread:7.2f} {reach:9.2f}")
        table.append({"schedule": name, "tokens": int(x.shape[1]), "psnr_db": float(psnr), "spread": float(spread),
                      "max_reach": float(reach)})
        items.append((f"{name}\nPSNR {psnr:.1f} dB, spread {spread:.2f}", merge_map(image, source.reshape(rows, cols), PATCH)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    panels(items, args.out, columns=3, title="Merge groups: each region outlined in dark is one merged token, filled "
           "with its patches' mean colour\nPSNR: colour fidelity of the merged image; spread: RMS distance (patches) "
           "of a patch from its token's centroid")
    atomic_write(args.results / "demo.json", json.dumps({"seed": args.seed, "patch": PATCH, "rows": table},
                                                         indent=1).encode())
    print(f"saved {args.out} and {args.results / 'demo.json'}")


if __name__ == "__main__":
    main()
