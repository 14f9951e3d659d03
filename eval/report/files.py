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


class Progress:
    """The finished runs of one long job (an evaluation's (entry, task) runs, a benchmark's tasks), written to a JSON
    file after each: a job killed and started again with the same arguments (`key`) runs only what is missing (a
    run's seeds fix its episodes and noise, so the rows are those of an uninterrupted job)."""

    def __init__(self, path: pathlib.Path, key: dict):
        self.path, self.key = path, json.loads(json.dumps(key))
        self.done: dict[str, dict] = {}
        if path.exists():
            saved = json.loads(path.read_text())
            before = saved.get("key", {})
            if before != self.key:
                changed = sorted(k for k in set(before) | set(self.key) if before.get(k) != self.key.get(k))
                raise ValueError(f"{path} holds the progress of another job (it differs in {changed}): "
                                 f"remove it to start afresh, or write this one elsewhere")
            self.done = saved["done"]

    def record(self, run: str, result: dict) -> None:
        self.done[run] = result
        atomic_write(self.path, json.dumps({"key": self.key, "done": self.done}).encode())
