"""Parameter checkpoints in openpi's orbax layout: a PyTree checkpoint holding {"params": tree}.

`restore_params` reads openpi's released checkpoints and the `params` folder of its
training checkpoints (whose leaves end in an nnx "value" key, removed here) as well as
what `save_params` writes. A policy checkpoint (`save_policy`) is a directory with
`config.json` (the `Pi05Config`) and `params/` in that layout.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import flax.traverse_util
import jax
import numpy as np
import orbax.checkpoint as ocp

from stmerge_jax.models import pi05


def save_params(path: str | pathlib.Path, params: dict) -> pathlib.Path:
    """Write params to a new checkpoint directory `path` (never over an existing one)."""
    path = pathlib.Path(path).resolve()
    if path.exists():
        raise ValueError(f"{path} exists; choose a new directory (a checkpoint is never overwritten)")
    if not isinstance(params, dict) or not jax.tree.leaves(params):
        raise ValueError("params must be a non-empty dict of arrays")
    with ocp.PyTreeCheckpointer() as checkpointer:
        checkpointer.save(path, {"params": params})  # orbax writes to a temporary directory, then renames
    # orbax's marker names the absolute path it saved to; only commit-file (cloud) storage reads it, and a
    # checkpoint that is shipped or moved must not carry this machine's paths.
    (path / "commit_success.txt").unlink(missing_ok=True)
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


def save_policy(path: str | pathlib.Path, config: pi05.Pi05Config, params: dict) -> pathlib.Path:
    """Write a new policy checkpoint directory: config.json and params/."""
    path = pathlib.Path(path).resolve()
    if path.exists():
        raise ValueError(f"{path} exists; choose a new directory (a checkpoint is never overwritten)")
    text = json.dumps(config.to_dict(), indent=1)  # fails before anything is written
    path.mkdir(parents=True)
    save_params(path / "params", params)
    (path / "config.json").write_text(text)
    return path


def load_policy(path: str | pathlib.Path, **overrides) -> tuple[pi05.Pi05, dict]:
    """(Pi05 policy, params) of a `save_policy` directory; `overrides` replace config fields (e.g. schedule)."""
    path = pathlib.Path(path).resolve()
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a policy checkpoint (no config.json)")
    config = pi05.Pi05Config.from_dict(json.loads((path / "config.json").read_text()))
    config = dataclasses.replace(config, **overrides)
    return pi05.Pi05(config), restore_params(path / "params")
