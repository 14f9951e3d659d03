"""Writing files and folders so that a crash or a kill never leaves a half-written one where a reader looks."""

from __future__ import annotations

import io
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable

import numpy as np


def atomic_write(path: pathlib.Path, payload: bytes) -> None:
    """Write bytes to `path` through a temporary file in the same folder, fsynced, then renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The arrays as a compressed .npz file's bytes (for `atomic_write`)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def publish(final: pathlib.Path, save: Callable[[pathlib.Path], object]) -> None:
    """save(dir) into a staging folder beside `final`, then renamed: a run killed while saving saves again."""
    staging = final.parent / f".{final.name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    save(staging)
    staging.rename(final)
