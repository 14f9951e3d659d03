"""Demo: merge the patch tokens of a synthetic tabletop image with ToMe and with ST-Merge.

The tokens are the image's raw 14x14 patches and the matching keys their centred
pixels, so a merged token's feature is the mean of its patches and `unmerge` gives
back the picture the later layers would see. At equal token budgets the demo
prints how faithful that picture is (PSNR) and how far merged patches lie from their
token's position (spread: what a position-aware decoder loses), and saves the merge
maps side by side.

  python -m eval.demo                 # writes results/demo_merge_maps.png
"""

from __future__ import annotations

import eval  # noqa: F401  (XLA flags before jax)

import argparse
import dataclasses
import pathlib

import jax.numpy as jnp
import numpy as np

import stmerge_jax as sm
from eval.plots import merge_map, panels

PATCH = 14


def tabletop(size: int = 224, seed: int = 0) -> np.ndarray:
    """float (size, size, 3) in [0, 1]: a wall, a wooden table, a box, a can, a bowl and a gripper."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    img = np.empty((size, size, 3))
    img[:] = [0.78, 0.78, 0.8]
    table = yy > 0.35
    img[table] = [0.55, 0.38, 0.22]
    img[table] += 0.04 * np.sin(60 * xx[table] + 8 * yy[table])[:, None]  # wood grain
    img[(yy > 0.55) & (yy < 0.75) & (xx > 0.12) & (xx < 0.32)] = [0.8, 0.15, 0.12]  # box
    img[(yy - 0.5) ** 2 / 0.01 + (xx - 0.55) ** 2 / 0.004 < 1] = [0.15, 0.6, 0.25]  # can
    ring = (yy - 0.72) ** 2 + (xx - 0.75) ** 2
    img[(ring < 0.012) & (ring > 0.006)] = [0.15, 0.3, 0.8]  # bowl rim
    img[ring <= 0.006] = [0.85, 0.85, 0.9]  # bowl inside
    for left in (0.42, 0.5):  # gripper fingers
        img[(yy > 0.1) & (yy < 0.33) & (xx > left) & (xx < left + 0.035)] = [0.2, 0.2, 0.22]
    img[(yy > 0.05) & (yy < 0.12) & (xx > 0.4) & (xx < 0.56)] = [0.3, 0.3, 0.32]
    return np.clip(img + 0.015 * rng.standard_normal(img.shape), 0, 1)


def patches(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (rows*cols, PATCH*PATCH*3) in raster order."""
    rows, cols = image.shape[0] // PATCH, image.shape[1] // PATCH
    return image.reshape(rows, PATCH, cols, PATCH, 3).transpose(0, 2, 1, 3, 4).reshape(rows * cols, -1)


def run_schedule(tokens: np.ndarray, grid, steps: list[tuple[sm.MergeConfig, int]]):
    x = jnp.asarray(tokens[None], jnp.float32)
    state = sm.init_state(1, grid)
    for config, r in steps:
        keys = x - x.mean(axis=1, keepdims=True)
        x, state = sm.merge(x, keys, state, r, config)
    return x, state


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/demo_merge_maps.png"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    image = tabletop(seed=args.seed)
    tokens = patches(image)
    rows = cols = image.shape[0] // PATCH
    grid, n = (1, rows, cols), rows * cols
    tome = sm.tome_config()

    def st_merge(stride):
        prior = sm.MergeConfig(stride=stride, sigma=1.5)
        return dataclasses.replace(prior, window=sm.covering_window(prior, grid))

    # ToMe's bipartite split removes at most half of the tokens per step (a second step
    # re-splits what the first left); ST-Merge's K queues remove up to (K-1)/K in one step.
    schedules = {
        "ToMe, keep 50%": [(tome, n // 2)],
        "ST-Merge, keep 50%": [(st_merge((1, 2, 2)), n // 2)],
        "ToMe, keep 25% (2 steps)": [(tome, n // 2), (tome, n // 4)],
        "ST-Merge, keep 25% (1 step)": [(st_merge((1, 3, 3)), 3 * n // 4)],
    }
    coords = sm.grid_coords(grid)
    items = [("input, %d tokens" % n, image)]
    print("PSNR: the image as the merged tokens carry it; spread: RMS distance of a patch from its token's centroid")
    print(f"{'schedule':30s} {'tokens':>6s} {'PSNR dB':>8s} {'spread':>7s} {'max reach':>9s}")
    for name, steps in schedules.items():
        x, state = run_schedule(tokens, grid, steps)
        recon = np.asarray(sm.unmerge(x, state))[0]
        psnr = 10 * np.log10(1.0 / np.mean((recon - tokens) ** 2))
        source, root = np.asarray(state.source[0]), np.asarray(state.root[0])
        spread = np.sqrt(np.mean(np.sum((coords - np.asarray(state.pos[0])[source]) ** 2, -1)))
        reach = np.linalg.norm(coords - coords[root[source]], axis=-1).max()  # patch -> its token's anchor
        print(f"{name:30s} {x.shape[1]:6d} {psnr:8.2f} {spread:7.2f} {reach:9.2f}")
        items.append((f"{name}\nPSNR {psnr:.1f} dB, spread {spread:.2f}", merge_map(image, source.reshape(rows, cols), PATCH)))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    panels(items, args.out, title="Merge groups (mean colour per merged token)")
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
