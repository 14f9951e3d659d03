"""LIBERO's task definitions (BDDL files) read as data.

The PyPI package `libero` ships the 130 BDDL files of its five suites; they are read
from where it is installed, without importing it (`pip install --no-deps libero==0.1.1`
is enough). A file is an s-expression `(define (problem ...) (:domain ...) (:language ...)
(:regions ...) (:fixtures ...) (:objects ...) (:obj_of_interest ...) (:init ...) (:goal
(And ...)))`; a region's `:ranges` are (x_min, y_min, x_max, y_max) boxes on its target, in
metres, and predicates name regions as `<target>_<region>`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
PREDICATES = ("On", "In", "Open", "Close", "Turnon", "Turnoff")
_SECTIONS = (":domain", ":language", ":regions", ":fixtures", ":objects", ":obj_of_interest", ":init", ":goal")


class BDDLError(ValueError):
    """A BDDL text that is not a LIBERO task definition."""


@dataclasses.dataclass(frozen=True)
class Region:
    """A named region on a target (the table or a fixture): boxes (x0, y0, x1, y1) and yaw ranges."""

    target: str
    ranges: tuple[tuple[float, float, float, float], ...] = ()
    yaw_rotation: tuple[tuple[float, float], ...] = ()


@dataclasses.dataclass(frozen=True)
class Task:
    """One LIBERO task: its instruction, scene contents, initial placement and goal."""

    suite: str
    name: str
    language: str
    regions: dict[str, Region]
    fixtures: dict[str, str]  # instance -> category (e.g. main_table -> table)
    objects: dict[str, str]  # instance -> category (e.g. akita_black_bowl_1 -> akita_black_bowl)
    obj_of_interest: tuple[str, ...]
    init: tuple[tuple[str, ...], ...]  # e.g. ("On", "plate_1", "main_table_plate_region")
    goal: tuple[tuple[str, ...], ...]  # a conjunction of predicates

    def region(self, qualified: str) -> Region:
        """The region a predicate names as `<target>_<region>` (e.g. main_table_plate_region)."""
        for name, region in self.regions.items():
            if qualified == f"{region.target}_{name}":
                return region
        raise KeyError(f"task {self.name!r} has no region {qualified!r}")

    def resolve(self, arg: str) -> tuple[str, str, str | None]:
        """What a predicate argument names: ("object" | "fixture", name, None), ("region", target,
        region) for a declared region, or ("part", owner, part) for a part of an object or fixture
        that its model defines (a basket's contain_region, a cabinet's top_region)."""
        if arg in self.objects:
            return "object", arg, None
        if arg in self.fixtures:
            return "fixture", arg, None
        for name, region in self.regions.items():
            if arg == f"{region.target}_{name}":
                return "region", region.target, name
        owner = max((n for n in (*self.objects, *self.fixtures) if arg.startswith(n + "_")), key=len, default=None)
        if owner is None:
            raise KeyError(f"task {self.name!r}: {arg!r} names no object, fixture or region")
        return "part", owner, arg[len(owner) + 1:]


def tokenize(text: str) -> list[str]:
    return text.replace("(", " ( ").replace(")", " ) ").split()


def parse_sexp(text: str) -> list:
    """Nested lists of atoms; raises BDDLError on unbalanced parentheses or trailing text."""
    tokens = tokenize(text)
    if not tokens:
        raise BDDLError("empty text")
    stack: list[list] = [[]]
    for token in tokens:
        if token == "(":
            stack.append([])
        elif token == ")":
            if len(stack) == 1:
                raise BDDLError("unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(token)
    if len(stack) != 1:
        raise BDDLError(f"{len(stack) - 1} unclosed '('")
    if len(stack[0]) != 1 or not isinstance(stack[0][0], list):
        raise BDDLError("expected exactly one top-level (define ...) form")
    return stack[0][0]


def _typed(entries: list, section: str) -> dict[str, str]:
    """`a b - type c - type2` -> {a: type, b: type, c: type2}."""
    out, pending, i = {}, [], 0
    while i < len(entries):
        token = entries[i]
        if token == "-":
            if i + 1 >= len(entries) or not pending:
                raise BDDLError(f"{section}: '-' must sit between names and a type")
            out.update(dict.fromkeys(pending, entries[i + 1]))
            pending, i = [], i + 2
        elif isinstance(token, str):
            pending.append(token)
            i += 1
        else:
            raise BDDLError(f"{section}: unexpected list {token}")
    if pending:
        raise BDDLError(f"{section}: names {pending} have no type")
    return out


def _numbers(rows, width: int, what: str) -> tuple:
    try:
        out = tuple(tuple(float(v) for v in row) for row in rows)
    except (TypeError, ValueError):
        raise BDDLError(f"{what} must be lists of numbers, got {rows}") from None
    if any(len(row) != width for row in out):
        raise BDDLError(f"{what} must have {width} numbers per entry, got {rows}")
    return out


def _region(form: list) -> tuple[str, Region]:
    if not form or not isinstance(form[0], str):
        raise BDDLError(f"a region must start with its name, got {form}")
    fields = {item[0]: item[1:] for item in form[1:] if isinstance(item, list) and item}
    if ":target" not in fields or len(fields[":target"]) != 1:
        raise BDDLError(f"region {form[0]} has no (:target name)")
    ranges = _numbers(fields[":ranges"][0], 4, f"region {form[0]} :ranges") if ":ranges" in fields else ()
    yaw = _numbers(fields[":yaw_rotation"][0], 2, f"region {form[0]} :yaw_rotation") if ":yaw_rotation" in fields \
        else ()
    return form[0], Region(fields[":target"][0], ranges, yaw)


def _predicate(form, where: str) -> tuple[str, ...]:
    if not isinstance(form, list) or not form or not all(isinstance(a, str) for a in form):
        raise BDDLError(f"{where}: a predicate is (Name arg ...), got {form}")
    if form[0] not in PREDICATES:
        raise BDDLError(f"{where}: unknown predicate {form[0]!r}; known: {PREDICATES}")
    arity = 2 if form[0] in ("On", "In") else 1
    if len(form) != 1 + arity:
        raise BDDLError(f"{where}: {form[0]} takes {arity} argument(s), got {form[1:]}")
    return tuple(form)


def parse_task(text: str, suite: str = "", name: str = "") -> Task:
    """A Task from the text of one BDDL file; raises BDDLError naming what is wrong."""
    where = name or "BDDL"
    try:
        tree = parse_sexp(text)
    except BDDLError as e:
        raise BDDLError(f"{where}: {e}") from None
    if tree[:1] != ["define"]:
        raise BDDLError(f"{where}: expected (define ...), got ({tree[0] if tree else ''} ...)")
    sections = {item[0]: item[1:] for item in tree[1:] if isinstance(item, list) and item and isinstance(item[0], str)}
    missing = [s for s in _SECTIONS if s not in sections]
    if missing:
        raise BDDLError(f"{where}: missing sections {missing}")
    try:
        goal = sections[":goal"]
        if len(goal) != 1 or not isinstance(goal[0], list) or goal[0][:1] != ["And"]:
            raise BDDLError(f"the goal must be one (And ...), got {goal}")
        objects = _typed(sections[":objects"], ":objects")
        fixtures = _typed(sections[":fixtures"], ":fixtures")
        task = Task(
            suite=suite, name=name, language=" ".join(a for a in sections[":language"] if isinstance(a, str)),
            regions=dict(_region(r) for r in sections[":regions"]), fixtures=fixtures, objects=objects,
            obj_of_interest=tuple(sections[":obj_of_interest"]),
            init=tuple(_predicate(p, ":init") for p in sections[":init"]),
            goal=tuple(_predicate(p, ":goal") for p in goal[0][1:]))
    except BDDLError as e:
        raise BDDLError(f"{where}: {e}") from None
    if not task.language:
        raise BDDLError(f"{where}: empty :language")
    for arg in {a for p in task.init + task.goal for a in p[1:]} | set(task.obj_of_interest):
        try:
            task.resolve(arg)
        except KeyError as e:
            raise BDDLError(f"{where}: {e.args[0]}") from None
    return task


def bddl_root() -> pathlib.Path:
    """The bddl_files folder of the installed `libero` package (found without importing it)."""
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("LIBERO's task files come with the PyPI package `libero`: "
                                "pip install --no-deps libero==0.1.1")
    root = pathlib.Path(next(iter(spec.submodule_search_locations))) / "libero" / "bddl_files"
    if not root.is_dir():
        raise FileNotFoundError(f"the installed libero package has no bddl_files at {root}")
    return root


def load_suite(suite: str) -> list[Task]:
    """Every task of a suite, sorted by file name."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}: use one of {SUITES}")
    files = sorted((bddl_root() / suite).glob("*.bddl"))
    return [parse_task(f.read_text(), suite, f.stem) for f in files]
