"""Data parallelism over a device mesh, on one host or several (`jax.distributed`).

A `DataParallel` splits the leading (batch) axis of its inputs over the first `devices` of `jax.devices()`
and replicates everything else. On several hosts, `initialize` joins this process to the others first; then
`jax.devices()` lists every host's devices, and each process passes the same global values: it keeps the
slices that its own devices hold (`jax.make_array_from_callback`). Every process reading the whole batch is
simple and costs nothing here; at larger scale a loader would read only its own rows.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def initialize(coordinator: str, processes: int, process_id: int) -> None:
    """Join a run of `processes` processes through `jax.distributed` (before jax runs anything).

    coordinator: "host:port" of process 0, the same on every process; process_id in [0, processes).
    """
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"coordinator must be 'host:port', got {coordinator!r}")
    for name, value in (("processes", processes), ("process_id", process_id)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an int, got {value!r}")
    if processes < 1 or not 0 <= process_id < processes:
        raise ValueError(f"need processes >= 1 and process_id in [0, processes); got {processes}, {process_id}")
    jax.distributed.initialize(coordinator, num_processes=processes, process_id=process_id)


def is_main() -> bool:
    """Whether this is the process that writes the run's files (process 0; always, on one host)."""
    return jax.process_index() == 0


@dataclasses.dataclass(frozen=True)
class DataParallel:
    """The batch axis split over the first `devices` devices of `jax.devices()`, the rest replicated."""

    devices: int = 1

    def __post_init__(self):
        if isinstance(self.devices, bool) or not isinstance(self.devices, int) or \
                not 1 <= self.devices <= jax.device_count():
            raise ValueError(f"devices must be an int in [1, {jax.device_count()}] (jax.devices() of this run), "
                             f"got {self.devices!r}")
        if jax.process_count() > 1 and self.devices != jax.device_count():
            raise ValueError(f"on {jax.process_count()} processes every device takes part: devices must be "
                             f"{jax.device_count()}, got {self.devices}")

    @property
    def mesh(self) -> Mesh:
        return Mesh(np.asarray(jax.devices()[:self.devices]), ("data",))

    def check_batch(self, batch_size: int, what: str = "batch size") -> None:
        if batch_size % self.devices:
            raise ValueError(f"the {what} {batch_size} must be a multiple of the devices ({self.devices}) it is "
                             "split over")

    def check_batches(self, n: int, batch: int,
                      what: str = "number of clips in a batch (--batch, and the last one)") -> None:
        """`check_batch` for every batch of n items taken `batch` at a time (the last one may be smaller)."""
        for size in sorted({min(batch, n - i) for i in range(0, n, batch)}):
            self.check_batch(size, what)

    def replicate(self, tree):
        """Every leaf on every device (the same values on every process)."""
        if self.devices == 1 and jax.process_count() == 1:
            # one placement for all: a jitted step given leaves on a one-device mesh (restored checkpoints) beside
            # plain ones returns them all on the mesh, and its second call would compile again
            return jax.device_put(tree, jax.devices()[0])
        return self._place(tree, NamedSharding(self.mesh, PartitionSpec()))

    def split(self, tree):
        """Every leaf's leading axis split over the devices (the same global values on every process)."""
        if self.devices == 1 and jax.process_count() == 1:
            return tree
        for leaf in jax.tree.leaves(tree):
            if not np.ndim(leaf):
                raise ValueError("every leaf split over the devices needs a leading (batch) axis; got a scalar")
            self.check_batch(np.shape(leaf)[0], "leading axis")
        return self._place(tree, NamedSharding(self.mesh, PartitionSpec("data")))

    @staticmethod
    def _place(tree, sharding: NamedSharding):
        if jax.process_count() == 1:  # device to device, no copy through the host
            return jax.device_put(tree, sharding)

        def one(leaf):
            value = np.asarray(leaf)
            return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

        return jax.tree.map(one, tree)

    @staticmethod
    def fetch(tree):
        """Every leaf as NumPy on this process: the whole value, gathered from every host if need be."""
        if jax.process_count() == 1:
            return jax.device_get(tree)
        from jax.experimental import multihost_utils

        return jax.tree.map(lambda x: np.asarray(x) if getattr(x, "is_fully_replicated", True)
                            else multihost_utils.process_allgather(x, tiled=True), tree)
