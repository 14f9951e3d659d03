"""What each patch of a camera image shows, from the simulator's segmentation.

The renderer draws the body under every pixel (`render.Renderer.bodies`); a patch shows the body under most of
its pixels, the gripper's bodies count as one thing, and the world's own geoms (the table, the room, body 0) and
pixels that show nothing are the background. `loops.object_keys` measures whether an encoder's keys group
patches this way; datasets can carry these labels (`data.dataset`, `stmerge-demos --rerender --segments-patch`)
for an objective that asks them to (`policy.key_objective`).
"""

from __future__ import annotations

import mujoco
import numpy as np

BACKGROUND = -1


def robot_bodies(mj_model: mujoco.MjModel) -> np.ndarray:
    """The ids of the gripper's bodies (those whose root is the gripper), the first of them its root."""
    return np.flatnonzero(mj_model.body_rootid == mj_model.body("gripper").id)


def patch_labels(bodies: np.ndarray, patch: int, robot: np.ndarray) -> np.ndarray:
    """What each patch shows: int [B, h * w] (row-major) of body ids, `robot`'s bodies as the first of them,
    BACKGROUND for the world's geoms (body 0) and nothing (-1); from a segmentation int [B, R, R]."""
    if bodies.ndim != 3 or bodies.shape[1] % patch or bodies.shape[2] % patch:
        raise ValueError(f"segmentation must be [B, R, R] with R a multiple of the patch ({patch}), got {bodies.shape}")
    label = np.where(bodies <= 0, BACKGROUND, bodies)
    if len(robot):
        label = np.where(np.isin(label, robot), robot[0], label)
    per_patch = cells(label, patch)
    flat = per_patch.reshape(-1, per_patch.shape[-1]) - BACKGROUND  # ids from 0, to count them
    k = int(flat.max()) + 1
    counts = np.bincount((np.arange(len(flat))[:, None] * k + flat).ravel(), minlength=len(flat) * k)
    majority = counts.reshape(len(flat), k).argmax(-1) + BACKGROUND  # ties: the lowest id
    return majority.astype(np.int64).reshape(per_patch.shape[:2])


def cells(x: np.ndarray, patch: int) -> np.ndarray:
    """[B, R, R, ...] -> [B, h * w, p * p, ...]: each patch's pixels, patches row-major (whole patches only)."""
    b, h, w = x.shape[0], x.shape[1] // patch, x.shape[2] // patch
    x = x[:, :h * patch, :w * patch].reshape((b, h, patch, w, patch) + x.shape[3:])
    x = np.moveaxis(x, 3, 2)  # (B, h, w, p, p, ...)
    return x.reshape((b, h * w, patch * patch) + x.shape[5:])
