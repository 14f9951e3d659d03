"""Pictures of merges: which patches ended up in which token."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def group_borders(groups: np.ndarray) -> np.ndarray:
    """bool (H, W): pixels whose right or lower neighbour belongs to another group."""
    border = np.zeros(groups.shape, bool)
    border[:, :-1] |= groups[:, :-1] != groups[:, 1:]
    border[:-1, :] |= groups[:-1, :] != groups[1:, :]
    return border


def merge_map(image: np.ndarray, groups: np.ndarray, patch: int) -> np.ndarray:
    """The image as the merged tokens see it: each group filled with its mean colour, borders dark.

    Args:
      image: float (H*patch, W*patch, 3) in [0, 1].
      groups: int (H, W) token index of every patch (one frame of a source map).
      patch: patch size in pixels.
    Returns:
      float (H*patch, W*patch, 3).
    """
    rows, cols = groups.shape
    if image.shape[:2] != (rows * patch, cols * patch):
        raise ValueError(f"image {image.shape[:2]} does not match {rows}x{cols} patches of {patch} px")
    pixels = np.kron(groups, np.ones((patch, patch), groups.dtype))
    flat = pixels.ravel()
    sums = np.zeros((flat.max() + 1, 3))
    np.add.at(sums, flat, image.reshape(-1, 3))
    out = (sums / np.maximum(np.bincount(flat, minlength=len(sums)), 1)[:, None])[pixels]
    out[group_borders(pixels)] = 0.1
    return out


def save_panels(panels: list[tuple[str, np.ndarray]], path, title: str | None = None, columns: int | None = None,
                size: float = 3.2) -> None:
    """Images in a grid (one row unless `columns` is given), each with its caption; float images
    in [0, 1] or uint8."""
    columns = columns or len(panels)
    rows = -(-len(panels) // columns)
    aspect = panels[0][1].shape[0] / panels[0][1].shape[1]
    fig, axes = plt.subplots(rows, columns, figsize=(size * columns, (size * aspect + 0.7) * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (caption, img) in zip(axes.ravel(), panels):
        ax.imshow(img if img.dtype == np.uint8 else np.clip(img, 0, 1), interpolation="nearest")
        ax.set_title(caption, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93) if title else None)
    fig.savefig(path, dpi=110)
    plt.close(fig)
