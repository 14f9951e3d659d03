"""Writing benchmark results: JSON and markdown files, and the generated blocks of the docs pages."""

from __future__ import annotations

import json
import pathlib
import re

from stmerge_eval.files import atomic_write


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
    """results/<stem>.json and .md; the block `name` of a markdown page too when one is given."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{stem}.json", json.dumps(result, indent=1).encode())  # a killed run leaves the old file
    atomic_write(out / f"{stem}.md", table.encode())
    if readme is not None:
        replace_block(readme, name, table)
    print(table)
