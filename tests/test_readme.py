"""The README's Python examples run as written (openpi's parts against the stand-in where openpi is absent;
the scenes' example where the eval extra, MJX and LIBERO's task files, is installed)."""

import importlib.util
import pathlib
import re
import sys

import openpi_patch

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
STANDIN = pathlib.Path(__file__).parent / "openpi_standin"


def test_readme_examples_run(monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README.md has no python example"
    if importlib.util.find_spec("openpi") is None:
        monkeypatch.syspath_prepend(str(STANDIN))
    before = set(sys.modules)
    scope = {}
    has_scenes = all(importlib.util.find_spec(m) is not None for m in ("mujoco", "libero"))
    try:
        for block in blocks:  # later blocks build on the names of earlier ones
            if "from eval.env import" in block and not has_scenes:
                continue
            exec(compile(block, "README.md", "exec"), scope)
        assert openpi_patch.settings().resolution == (512, 512)
    finally:
        openpi_patch.disable()
        for name in set(sys.modules) - before:
            if name == "openpi" or name.startswith("openpi."):
                del sys.modules[name]
    assert scope["x"].shape == (2, 96, 1152) and scope["dense"].shape == (2, 256, 1152)
    assert scope["cos"].shape == (2, 96, 36)
    assert scope["tokens"].shape == (1, 3 * 77, 384) and scope["patches"].shape == (3, 256, 384)
    assert scope["actions"].shape == (2, 10, 8) and scope["loss"].shape == (2, 10)
    if has_scenes:
        assert scope["frames"]["wrist"].shape == (2, 64, 64, 3) and scope["request"]["observation/state"].shape == (8,)
