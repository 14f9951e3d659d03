"""The README's Python examples run as written."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README.md has no python example"
    scope = {}
    for block in blocks:  # later blocks build on the names of earlier ones
        exec(compile(block, "README.md", "exec"), scope)
    assert scope["x"].shape == (2, 96, 1152) and scope["dense"].shape == (2, 256, 1152)
    assert scope["cos"].shape == (2, 96, 36)
    assert scope["tokens"].shape == (1, 3 * 77, 384) and scope["patches"].shape == (3, 256, 384)
