"""The repository stands alone: no file of it refers to a path outside it, so a fresh clone in an empty
folder works (a folder beside the checkout, or this machine's absolute paths, would not be there)."""

import pathlib
import re
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
# A folder beside the checkout, and absolute paths that exist only on some machine.
OUTSIDE = re.compile(r"""\.\./shared\b|["']shared["']\s*/\s*["']fixtures["']|(?<![\w.~-])/(?:work|root|home|tmp|mnt|opt|Users)/""")
PARENTS = re.compile(r"__file__\)(?:\.resolve\(\))?\.parents\[(\d+)\]")


def project_files() -> list[pathlib.Path]:
    """The files git tracks (or would: untracked but not ignored), so that a clone has the same."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                         capture_output=True, check=True).stdout
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


def text(path: pathlib.Path) -> str | None:
    data = path.read_bytes()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def test_no_file_refers_outside_the_repository():
    files = project_files()
    assert len(files) > 50 and ROOT / "tests" / "test_repository.py" in files
    offending = []
    for path in files:
        if path == pathlib.Path(__file__).resolve() or (content := text(path)) is None:
            continue
        rel = path.relative_to(ROOT)
        for number, line in enumerate(content.splitlines(), 1):
            if OUTSIDE.search(line):
                offending.append(f"{rel}:{number}: {line.strip()[:120]}")
            # parents[k] of a file n names deep (folders and itself) is the repository for k = n - 1, above it after
            for k in PARENTS.findall(line) if path.suffix == ".py" else ():
                if int(k) >= len(rel.parts):
                    offending.append(f"{rel}:{number}: parents[{k}] leaves the repository: {line.strip()[:120]}")
    assert not offending, "files refer to paths outside the repository:\n" + "\n".join(offending)


def test_the_check_finds_what_it_must():
    assert OUTSIDE.search('FIXTURES = pathlib.Path(__file__).parents[2] / "shared" / "fixtures"')
    assert OUTSIDE.search("data = np.load('../shared/fixtures/x.npz')")
    assert OUTSIDE.search('"root": "/work/main/data/demos32"')
    assert OUTSIDE.search("Checkpoint commit was successful to /root/runs/x")
    assert not OUTSIDE.search('"root": "data/demos32"') and not OUTSIDE.search("see docs/results/vla.json")
    assert not OUTSIDE.search("https://github.com/google/tmp/x") and not OUTSIDE.search("~/work/x")
    assert PARENTS.findall("ROOT = pathlib.Path(__file__).resolve().parents[2]") == ["2"]
