"""Command-line options shared by the benchmarks that sweep resolutions and merge schedules."""

from __future__ import annotations

import argparse
import pathlib


def schedule_parser(doc: str, keeps: list[float]) -> argparse.ArgumentParser:
    """A parser with --resolutions, --keeps, --layers, --repeats, --smoke, --out and --readme."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[224, 512, 1024], help="image sizes in px")
    parser.add_argument("--keeps", type=float, nargs="+", default=keeps, help="fractions of tokens kept")
    parser.add_argument("--layers", type=int, nargs="+", default=[0, 1, 2], help="SigLIP layers that merge")
    parser.add_argument("--repeats", type=int, default=2, help="timed calls per method (the median is reported)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, for CI")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results"), help="folder for JSON and markdown")
    parser.add_argument("--readme", type=pathlib.Path, help="README whose benchmark block to refresh")
    return parser


def check_schedule_arguments(args: argparse.Namespace, depth: int, patch: int) -> None:
    """Exits with a message naming the bad option, before any compute."""
    for name, values, low in (("resolutions", args.resolutions, patch), ("repeats", [args.repeats], 1)):
        if min(values) < low:
            raise SystemExit(f"--{name} must be >= {low}, got {values}")
    if not all(0 < k <= 1 for k in args.keeps):
        raise SystemExit(f"--keeps must be fractions in (0, 1], got {args.keeps}")
    if not all(0 <= layer < depth for layer in args.layers):
        raise SystemExit(f"--layers must be SigLIP layers in [0, {depth}), got {args.layers}")
