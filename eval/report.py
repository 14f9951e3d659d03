"""Writing benchmark results: JSON and markdown files, the generated blocks of the README, confidence intervals."""

from __future__ import annotations

import json
import math
import pathlib
import re

from eval.dataset import atomic_write


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def replace_block(path: pathlib.Path, name: str, text: str) -> None:
    """Replace what stands between the `name` markers of a markdown file with `text`."""
    start, end = markers(name)
    content = path.read_text()
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    if not pattern.search(content):
        raise ValueError(f"{path} has no {start} ... {end} block to replace")
    atomic_write(path, pattern.sub(lambda _: f"{start}\n{text}{end}", content).encode())


def write_results(out: pathlib.Path, stem: str, result: dict, table: str, readme: pathlib.Path | None, name: str):
    """results/<stem>.json and .md; the README block `name` too when a README is given."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{stem}.json", json.dumps(result, indent=1).encode())  # a killed run leaves the old file
    atomic_write(out / f"{stem}.md", table.encode())
    if readme is not None:
        replace_block(readme, name, table)
    print(table)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)
