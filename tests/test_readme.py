"""The Python examples of the README and the docs pages run as written, each page's blocks in order in one
scope (openpi's parts against the stand-in where openpi is absent; the scenes' example where the eval extra,
MJX and LIBERO's task files, is installed); the pages link only to files that exist."""

import importlib.util
import pathlib
import re
import sys

import pytest

import openpi_patch

ROOT = pathlib.Path(__file__).resolve().parents[1]
STANDIN = pathlib.Path(__file__).parent / "openpi_standin"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
HAS_SCENES = all(importlib.util.find_spec(m) is not None for m in ("mujoco", "libero"))


def run_page(path: pathlib.Path, monkeypatch, check=lambda scope: None) -> dict:
    """Exec the page's blocks in one scope; `check(scope)` runs before the openpi patch is switched off."""
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
    if importlib.util.find_spec("openpi") is None:
        monkeypatch.syspath_prepend(str(STANDIN))
    before = set(sys.modules)
    scope = {}
    try:
        for block in blocks:
            exec(compile(block, str(path.relative_to(ROOT)), "exec"), scope)
        check(scope)
    finally:
        openpi_patch.disable()
        for name in set(sys.modules) - before:
            if name == "openpi" or name.startswith("openpi."):
                del sys.modules[name]
    return scope


def test_readme_examples_run(monkeypatch):
    def patched(scope):
        assert openpi_patch.settings().resolution == (512, 512) and scope["schedule"].steps

    scope = run_page(ROOT / "README.md", monkeypatch, patched)
    assert scope["x"].shape == (2, 96, 1152) and scope["dense"].shape == (2, 256, 1152)
    assert scope["cos"].shape == (2, 96, 36)


def test_models_page_examples_run(monkeypatch):
    scope = run_page(ROOT / "docs" / "models.md", monkeypatch)
    assert scope["tokens"].shape == (1, 3 * 77, 384) and scope["patches"].shape == (3, 256, 384)
    assert scope["actions"].shape == (2, 10, 8) and scope["loss"].shape == (2, 10)


def test_tuner_page_example_runs(monkeypatch):
    scope = run_page(ROOT / "docs" / "tuner.md", monkeypatch)
    assert scope["result"].cost <= 0.3


@pytest.mark.skipif(not HAS_SCENES, reason="the scenes need the eval extra (MJX) and LIBERO's task files")
def test_scenes_page_example_runs(monkeypatch):
    scope = run_page(ROOT / "docs" / "scenes.md", monkeypatch)
    assert scope["frames"]["wrist"].shape == (2, 64, 64, 3) and scope["request"]["observation/state"].shape == (8,)


def test_every_page_with_python_is_run_here():
    tested = {"README.md", "models.md", "tuner.md", "scenes.md"}
    with_code = {p.name for p in PAGES if "```python" in p.read_text()}
    assert with_code <= tested, f"pages with Python examples that no test runs: {sorted(with_code - tested)}"


def test_links_point_at_files_that_exist():
    broken = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"(https?:|mailto:|#)", target):
                continue
            if not (page.parent / target.split("#")[0]).exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_readme_fits_on_a_screen_or_two():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250
