"""Command-line options shared by the benchmarks that sweep resolutions and merge schedules."""

from __future__ import annotations

import argparse
import pathlib

from stmerge_eval.arguments import keep_ratio, positive_int


def schedule_parser(prog: str, doc: str, keeps: list[float]) -> argparse.ArgumentParser:
    """A parser with --resolutions, --keeps, --layers, --repeats, --smoke, --out and --readme."""
    parser = argparse.ArgumentParser(prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resolutions", type=int, nargs="+", default=[224, 512, 1024], help="image sizes in px")
    parser.add_argument("--keeps", type=keep_ratio, nargs="+", default=keeps, help="fractions of tokens kept")
    parser.add_argument("--layers", type=int, nargs="+", default=[0, 1, 2], help="SigLIP layers that merge")
    parser.add_argument("--repeats", type=positive_int, default=2, help="timed calls per method (the median is reported)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, for CI")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results"), help="folder for JSON and markdown")
    parser.add_argument("--readme", type=pathlib.Path, help="markdown page whose benchmark block to refresh (docs/models.md)")
    return parser


def check_schedule_arguments(args: argparse.Namespace, depth: int, patch: int) -> None:
    """Exits with a message naming the bad option, before any compute."""
    if min(args.resolutions) < patch:
        raise SystemExit(f"--resolutions must be >= the patch size {patch}, got {args.resolutions}")
    if not all(0 <= layer < depth for layer in args.layers):
        raise SystemExit(f"--layers must be SigLIP layers in [0, {depth}), got {args.layers}")
