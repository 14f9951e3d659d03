"""Argument types shared by the command lines: each parses one value and rejects it naming what is allowed.

    parser.add_argument("--episodes", type=positive_int, default=20)
    parser.add_argument("--keeps", type=keep_ratio, nargs="+")

argparse reports a rejected value as "argument --episodes: must be an integer >= 1, got '0'" and exits
before any compute.
"""

from __future__ import annotations

import argparse


def _number(text: str, kind: type, allowed: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {allowed}, got {text!r}") from None


def positive_int(text: str) -> int:
    """An int >= 1 (counts: episodes, steps, repeats, batch sizes)."""
    value = _number(text, int, "an integer >= 1")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    """An int >= 0 (0 meaning "none" or "all", as the option says)."""
    value = _number(text, int, "an integer >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def keep_ratio(text: str) -> float:
    """The share of tokens a schedule keeps, in (0, 1] (1: no merging)."""
    value = _number(text, float, "a share of tokens kept in (0, 1]")
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a share of tokens kept in (0, 1], got {text!r}")
    return value


def merged_share(text: str) -> float:
    """A share of tokens kept that merges something, in (0, 1)."""
    value = _number(text, float, "a share of tokens kept in (0, 1)")
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be a share of tokens kept in (0, 1), got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A float > 0 (scales: sigma, learning rates)."""
    value = _number(text, float, "a number > 0")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value
