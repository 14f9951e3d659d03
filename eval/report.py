"""Writing benchmark results: JSON and markdown files, and the generated blocks of the README."""

from __future__ import annotations

import json
import pathlib
import re


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def replace_block(path: pathlib.Path, name: str, text: str) -> None:
    """Replace what stands between the `name` markers of a markdown file with `text`."""
    start, end = markers(name)
    content = path.read_text()
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    if not pattern.search(content):
        raise ValueError(f"{path} has no {start} ... {end} block to replace")
    path.write_text(pattern.sub(lambda _: f"{start}\n{text}{end}", content))


def write_results(out: pathlib.Path, stem: str, result: dict, table: str, readme: pathlib.Path | None, name: str):
    """results/<stem>.json and .md; the README block `name` too when a README is given."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(table)
    if readme is not None:
        replace_block(readme, name, table)
    print(table)
