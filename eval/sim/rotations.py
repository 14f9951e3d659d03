"""Rotations about the vertical axis, as quaternions (w, x, y, z): the scenes turn objects and the hand only by yaw."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def yaw_of(q: jax.Array) -> jax.Array:
    """Rotation about z of quaternions (w, x, y, z) [..., 4]."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Quaternions (w, x, y, z) [..., 4] of rotations by `yaw` about z."""
    return jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)
