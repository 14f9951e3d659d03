"""What `pip install` puts where: namespaced packages only, every subpackage listed, no import cycles, and
importing the library changes nothing in the process (entry points call `runtime.configure()` themselves)."""

import ast
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
FOLDERS = {"stmerge_jax": "stmerge_jax", "openpi_patch": "openpi_patch", "stmerge_eval": "eval"}  # name -> folder


def modules() -> dict[str, pathlib.Path]:
    """Every module of the three packages by its installed dotted name."""
    out = {}
    for name, folder in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            out[".".join((name, *parts[:-1])) if parts[-1] == "__init__" else ".".join((name, *parts))] = path
    return out


@pytest.mark.filterwarnings(r"ignore:Support for `\[tool.setuptools\]`")
def test_every_package_is_installed_under_a_namespaced_name():
    from setuptools.config.pyprojecttoml import read_configuration

    tool = read_configuration(ROOT / "pyproject.toml")["tool"]["setuptools"]
    found = sorted(m for m, p in modules().items() if p.name == "__init__.py")
    assert sorted(tool["packages"]) == found, "pyproject.toml's packages must list every folder with an __init__.py"
    assert tool["package-dir"] == {"stmerge_eval": "eval"}
    assert not any(p == "eval" or p.startswith("eval.") for p in tool["packages"])


def test_eval_is_not_importable_outside_the_repository(tmp_path):
    probe = ("import importlib.util as u, json; print(json.dumps([u.find_spec('eval') is None, "
             "u.find_spec('stmerge_eval') is not None]))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, check=True)
    no_eval, has_ours = json.loads(out.stdout)
    if not has_ours:
        pytest.skip("the project is not installed in this interpreter")
    assert no_eval, "an installed top-level `eval` package would shadow other distributions' and read as a builtin"


def imports(path: pathlib.Path, name: str, known: set[str]) -> set[str]:
    """The project modules a module imports anywhere in it (top level, functions, TYPE_CHECKING blocks)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1] + ([base] if base else []))
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m for m in found if m in known and m != name}


def test_no_import_cycles():
    mods = modules()
    graph = {name: imports(path, name, set(mods)) for name, path in mods.items()}
    # A package's __init__ re-exporting its modules is not a cycle with them unless a module imports the package.
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, f"import cycles: {cycles}"


ENTRY_POINTS = ("stmerge_eval.cli.", "stmerge_eval.bench.")


def test_importing_the_library_changes_nothing_in_the_process():
    library = sorted(m for m in modules() if not m.startswith(ENTRY_POINTS) or m.endswith((".cli", ".bench")))
    probe = f"""
import importlib, json, os, sys
before = dict(os.environ)
skipped = []
for name in {library!r}:
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as e:  # an optional dependency this interpreter lacks (e.g. mujoco under openpi's pins)
        if e.name.split(".")[0] in ("stmerge_jax", "stmerge_eval", "openpi_patch"):
            raise
        skipped.append(name)
changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k))
print(json.dumps({{"changed": changed, "skipped": skipped}}))
"""
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={k: v for k, v in __import__("os").environ.items() if k not in ("XLA_FLAGS", "MUJOCO_GL")})
    result = json.loads(out.stdout.splitlines()[-1])
    assert result["changed"] == [], f"importing the library changed the environment: {result['changed']}"
    assert len(result["skipped"]) < len(library)
