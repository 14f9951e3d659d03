"""A synthetic tabletop picture and its patches: the demo's and the encoder benchmark's structured input."""

from __future__ import annotations

import numpy as np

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
