"""Parameter checkpoints in openpi's orbax layout: a PyTree checkpoint holding {"params": tree}.

`restore_params` reads openpi's released checkpoints and the `params` folder of its
training checkpoints (whose leaves end in an nnx "value" key, removed here) as well as
what `save_params` writes.
"""

from __future__ import annotations

import pathlib

import flax.traverse_util
import jax
import numpy as np
import orbax.checkpoint as ocp


def save_params(path: str | pathlib.Path, params: dict) -> pathlib.Path:
    """Write params to a new checkpoint directory `path` (never over an existing one)."""
    path = pathlib.Path(path).resolve()
    if path.exists():
        raise ValueError(f"{path} exists; choose a new directory (a checkpoint is never overwritten)")
    if not isinstance(params, dict) or not jax.tree.leaves(params):
        raise ValueError("params must be a non-empty dict of arrays")
    with ocp.PyTreeCheckpointer() as checkpointer:
        checkpointer.save(path, {"params": params})  # orbax writes to a temporary directory, then renames
    return path


def restore_params(path: str | pathlib.Path, *, dtype=None, as_numpy: bool = False) -> dict:
    """Read the params of a checkpoint written by openpi or by `save_params`.

    dtype: cast every leaf (e.g. jnp.bfloat16); None keeps the stored dtypes.
    as_numpy: host NumPy arrays instead of jax Arrays.
    """
    path = pathlib.Path(path).resolve()
    if not path.is_dir():
        raise ValueError(f"no checkpoint directory at {path}")
    restore_type = np.ndarray if as_numpy else jax.Array
    sharding = None if as_numpy else jax.sharding.NamedSharding(  # replicated on every local device
        jax.sharding.Mesh(jax.devices(), ("x",)), jax.sharding.PartitionSpec())
    with ocp.PyTreeCheckpointer() as checkpointer:
        metadata = checkpointer.metadata(path)
        tree = getattr(metadata, "item_metadata", metadata)  # orbax >= 0.11.14 wraps the tree
        tree = getattr(tree, "tree", tree)
        if "params" not in tree:
            raise ValueError(f"{path} holds no 'params' entry (found {sorted(tree)})")
        item = {"params": tree["params"]}
        args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(restore_type=restore_type, dtype=dtype, sharding=sharding), item)
        params = checkpointer.restore(path, args=ocp.args.PyTreeRestore(item=item, restore_args=args))["params"]
    flat = flax.traverse_util.flatten_dict(params)
    if flat and all(k[-1] == "value" for k in flat):  # openpi's training checkpoints store nnx.State
        flat = {k[:-1]: v for k, v in flat.items()}
    return flax.traverse_util.unflatten_dict(flat)
