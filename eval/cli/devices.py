"""Options for the devices a command runs on, and the hosts a training joins, shared by the command lines.

    stmerge-vla train ... --devices 2                                   # one host, two of its devices
    stmerge-vla train ... --coordinator HOST0:1234 --processes 2 --process-id 0    # on host 0
    stmerge-vla train ... --coordinator HOST0:1234 --processes 2 --process-id 1    # on host 1
"""

from __future__ import annotations

import argparse

import jax

from stmerge_eval import parallel
from stmerge_eval.arguments import nonnegative_int, positive_int


def add_arguments(parser: argparse.ArgumentParser, hosts: bool) -> None:
    """--devices, and with `hosts` the jax.distributed options (--coordinator, --processes, --process-id)."""
    parser.add_argument("--devices", type=positive_int,
                        help="split each batch over this many of jax.devices() (data parallel; default 1, or every "
                             "device of every host with --processes)")
    if hosts:
        group = parser.add_argument_group("several hosts (jax.distributed; the same command on each, the run "
                                          "directory on a file system they share)")
        group.add_argument("--coordinator", help="host:port of process 0, the same on every host")
        group.add_argument("--processes", type=positive_int, help="how many processes (hosts) take part")
        group.add_argument("--process-id", type=nonnegative_int, help="this process's index in [0, --processes)")


def start(parser: argparse.ArgumentParser, args: argparse.Namespace, batch_size: int) -> None:
    """Join the other hosts if asked (before anything starts jax's backend), then check --devices against what
    jax sees; exits naming the bad option.

    Sets args.devices to the number of devices to use."""
    given = [getattr(args, k, None) is not None for k in ("coordinator", "processes", "process_id")]
    if any(given) and not all(given):
        parser.error("--coordinator, --processes and --process-id go together")
    if all(given):
        try:
            parallel.initialize(args.coordinator, args.processes, args.process_id)
        except ValueError as e:
            parser.error(str(e))
    count = jax.device_count()
    if args.devices is None:
        args.devices = count if jax.process_count() > 1 else 1
    if args.devices > count:
        parser.error(f"--devices {args.devices}: there are {count} device(s) ({jax.process_count()} process(es))")
    if jax.process_count() > 1 and args.devices != count:
        parser.error(f"--devices {args.devices}: on several hosts every device takes part ({count})")
    if batch_size % args.devices:
        parser.error(f"--devices {args.devices}: the batch ({batch_size}) must be a multiple of it")
