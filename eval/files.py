"""Writing files and folders so that a crash or a kill never leaves a half-written one where a reader looks."""

from __future__ import annotations

import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable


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


def publish(final: pathlib.Path, save: Callable[[pathlib.Path], object]) -> None:
    """save(dir) into a staging folder beside `final`, then renamed: a run killed while saving saves again."""
    staging = final.parent / f".{final.name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    save(staging)
    staging.rename(final)
