"""Results as typed records: closed-loop rows, their success summaries and files (`stmerge-vla evaluate`), and
video QA rows and files (`stmerge-video evaluate`).

The JSON layout is the dataclasses' fields as they are (`to_dict`), so a results file reads back into the
same objects (`ClosedLoopResults.read`); a file lacking a field, or holding one it should not, is refused
naming the file and the fields. Files written before the evaluation had seed splits lack `split` and
`first_seed`: they were scored on the validation seeds, which is what they read back as.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import numpy as np

from stmerge_eval.files import atomic_write
from stmerge_eval.presets import SPLITS
from stmerge_eval.report.stats import paired_difference, wilson

# How far (m) an object must leave its starting place to count as moved, and rise above it to count as lifted: in the
# expert's demonstrations every target travels farther, 98.4% of the other objects less (median 2 mm;
# docs/results/demo_travel.json).
MOVED_M = 0.03
# How a closed-loop episode ended (`loops.closed_loop.episode_ends`), in the order the tables give them.
ENDS = ("success", "target lifted, not placed", "target moved, not lifted", "other object moved", "nothing moved",
        "fixture not done")


@dataclasses.dataclass(frozen=True)
class Summary:
    """Successes out of episodes, the rate and its 95% Wilson interval."""

    successes: int
    episodes: int
    rate: float
    ci95: tuple[float, float]

    @classmethod
    def of(cls, successes: int, episodes: int) -> Summary:
        if episodes < 1 or not 0 <= successes <= episodes:
            raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes} of {episodes}")
        return cls(successes, episodes, successes / episodes, wilson(successes, episodes))


@dataclasses.dataclass(frozen=True)
class TaskResult:
    suite: str
    successes: int
    episodes: int
    outcomes: tuple[int, ...] = ()  # each episode's success (1) or not (0), in seed order; () in older files
    ends: tuple[str, ...] = ()  # how each episode ended (`ENDS`), in seed order; () in older files

    def __post_init__(self):
        if self.outcomes and (len(self.outcomes) != self.episodes or sum(self.outcomes) != self.successes
                              or not set(self.outcomes) <= {0, 1}):
            raise ValueError(f"outcomes must be {self.episodes} zeros and ones summing to {self.successes}, got "
                             f"{list(self.outcomes)}")
        if self.ends and (len(self.ends) != len(self.outcomes) or not set(self.ends) <= set(ENDS) or
                          any((e == "success") != bool(o) for e, o in zip(self.ends, self.outcomes))):
            raise ValueError(f"ends must be one of {ENDS} per episode, 'success' where the outcome is 1 (outcomes "
                             f"{list(self.outcomes)}), got {list(self.ends)}")


def summarise(tasks: dict[str, TaskResult]) -> dict[str, Summary]:
    """Per suite and over all ("all") of a row's tasks."""
    def of(results):
        return Summary.of(sum(r.successes for r in results), sum(r.episodes for r in results))

    suites = sorted({r.suite for r in tasks.values()})
    return {**{s: of([r for r in tasks.values() if r.suite == s]) for s in suites}, "all": of(list(tasks.values()))}


@dataclasses.dataclass(frozen=True)
class Row:
    """One evaluated policy: how it is named and was trained, what it costs, how often it succeeded."""

    name: str  # e.g. "baseline", "st-merge 10%", "+queues 10%"
    trained: str  # how its weights were trained, e.g. "no merging"
    resolution: int
    tokens_per_camera: int
    schedule: dict  # `MergeSchedule.to_dict()`
    gflops: float  # the analytic model, whole policy call
    latency_ms: float  # batch-1 policy call, timed interleaved with the run's other rows
    loop_ms_per_call: float  # median call inside the batched episode loop
    calls: int
    seconds: float
    clipped_share: float  # share of action entries the environment clipped to [-1, 1]
    invalid_actions: int
    tasks: dict[str, TaskResult]
    suites: dict[str, Summary]

    @property
    def success(self) -> Summary:
        return self.suites["all"]

    @classmethod
    def from_dict(cls, data: Any, source: str = "the row") -> Row:
        """A row as `dataclasses.asdict` writes it (a results file's rows, a learning curve's points)."""
        _check_keys(cls, data, source, "a closed-loop row")
        tasks = {k: TaskResult(**{**v, **{f: tuple(v.get(f, ())) for f in ("outcomes", "ends")}})
                 for k, v in data["tasks"].items()}
        suites = {k: Summary(v["successes"], v["episodes"], v["rate"], tuple(v["ci95"])) for k, v in data["suites"].items()}
        return cls(**{**data, "tasks": tasks, "suites": suites})


def paired(row: Row, other: Row) -> tuple[float, float, float] | None:
    """Success difference of `row` to `other` on the same episodes, episode by episode, and its 95% interval;
    None if they were not evaluated on the same tasks or a file lacks the episodes' outcomes."""
    if row.tasks.keys() != other.tasks.keys() or not all(t.outcomes for r in (row, other) for t in r.tasks.values()):
        return None
    names = sorted(row.tasks)
    a, b = (np.concatenate([r.tasks[n].outcomes for n in names]) for r in (row, other))
    if a.shape != b.shape:
        return None
    return paired_difference(a, b)


@dataclasses.dataclass(frozen=True)
class TunerRow(Row):
    """A row of notebook 3's tuner comparison: a `Row` plus the schedule's merges and calibration scores."""

    steps: tuple[tuple[int, int], ...] = ()  # (layer, tokens removed)
    encoder_flops: float = 1.0  # share of the unmerged encoder's
    fidelity: float = 1.0
    action_error: float = 0.0

    @classmethod
    def extend(cls, row: Row, **extra) -> TunerRow:
        return cls(**{f.name: getattr(row, f.name) for f in dataclasses.fields(Row)}, **extra)


# what must agree between evaluate runs whose rows are shown in one table
SHARED_SETTINGS = ("suites", "tasks", "episodes", "split", "max_steps", "replan", "horizon", "repeats", "num_steps",
                   "demo_seeds")


class _ResultsFile:
    """Reading and writing a results record as JSON (the dataclass's fields as they are)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def read(cls, path: str | pathlib.Path):
        """A results file; ValueError naming the file if it is not JSON or not one of this kind."""
        try:
            data = json.loads(pathlib.Path(path).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is not JSON ({e})") from None
        return cls.from_dict(data, str(path))

    def write(self, path: str | pathlib.Path) -> None:
        atomic_write(pathlib.Path(path), json.dumps(self.to_dict(), indent=1).encode())


@dataclasses.dataclass(frozen=True)
class ClosedLoopResults(_ResultsFile):
    """A results file: every row evaluated on the same episodes (the first `episodes` seeds of `split` for each
    task), and how they were evaluated."""

    rows: tuple[Row, ...]
    suites: tuple[str, ...]
    tasks: tuple[str, ...]
    task_counts: dict[str, int]
    episodes: int
    max_steps: int | None
    replan: int
    horizon: int
    repeats: int
    num_steps: int
    demo_seeds: int
    agents: tuple[str, ...]
    merge_trained: tuple[str, ...]
    seconds: float
    machine: dict
    split: str = "validation"
    first_seed: int = SPLITS["validation"]

    @classmethod
    def from_dict(cls, data: Any, source: str = "the results") -> ClosedLoopResults:
        _check_keys(cls, data, source, "an evaluate results file")
        rows = tuple(Row.from_dict(r, f"{source}, row {i}") for i, r in enumerate(data["rows"]))
        return cls(**{**data, "rows": rows, **{k: tuple(data[k]) for k in ("suites", "tasks", "agents", "merge_trained")}})


def _check_keys(cls, data: Any, source: str, what: str) -> None:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    required = [n for n, f in fields.items()
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if not isinstance(data, dict):
        raise ValueError(f"{source} is not {what}: it is a {type(data).__name__}, not an object")
    missing = [k for k in required if k not in data]
    unknown = sorted(set(data) - set(fields))
    if missing or unknown:
        raise ValueError(f"{source} is not {what}: it lacks {missing}" + (f" and has unknown {unknown}" if unknown
                                                                            else ""))


def combine(results: list[ClosedLoopResults]) -> ClosedLoopResults:
    """One results record from several evaluate runs of the same episodes (e.g. one run per resolution, each
    timing its baseline and methods side by side): rows concatenated, seconds summed."""
    first = results[0]
    for i, other in enumerate(results[1:], 1):
        differ = [k for k in SHARED_SETTINGS if getattr(other, k) != getattr(first, k)]
        if differ:
            raise ValueError(f"results 0 and {i} were evaluated with different settings: {differ}")
    keys = [(r.name, r.resolution) for result in results for r in result.rows]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ValueError(f"rows (name, px) found in more than one results file: {repeated}")
    return dataclasses.replace(first, rows=tuple(r for result in results for r in result.rows),
                               agents=tuple(a for result in results for a in result.agents),
                               merge_trained=tuple(a for result in results for a in result.merge_trained),
                               seconds=sum(result.seconds for result in results))


@dataclasses.dataclass(frozen=True)
class VideoRow:
    """One row of the video QA table: a schedule switched on at inference, its cost and its answers' accuracy."""

    name: str
    what: str  # what the row changes, in words
    schedule: dict  # `MergeSchedule.to_dict()`
    merge_unit: str  # "group" (2x2 groups) or "token"
    prune: tuple[int, int] | None  # FastV-style (decoder layer, visual tokens kept)
    visual_tokens: int  # what the answer decoder reads
    encoder_units: tuple[int, ...]  # units in each encoder layer, and after the last
    gflops: float  # XLA's count of the compiled batch-1 call
    accuracy: float
    ci: tuple[float, float]
    per_question: dict[str, float]
    difference: tuple[float, float, float]  # paired difference to the baseline and its 95% interval
    fidelity: dict[str, float]  # per encoder layer: mean cosine to the baseline's tokens
    ms: float
    speedup: float
    prefix: str = "merged"  # `AnswerModel.prefix`: what the decoder reads ("unmerged", "averaged": diagnoses)


@dataclasses.dataclass(frozen=True)
class VideoResults(_ResultsFile):
    """A video QA results file (`stmerge-video evaluate`): every row on the same held-out clips."""

    rows: tuple[VideoRow, ...]
    clips: int
    questions: tuple[str, ...]
    keep: float
    layers: tuple[int, ...]
    sigma: float | None  # None: no prior on that axis
    sigma_t: float | None
    repeats: int
    model: dict  # `VideoModel.meta()`
    majority: dict  # accuracy of always giving each question's commonest answer
    seconds: float
    machine: dict
    stride: tuple[int, int, int] = (2, 2, 2)  # ST-Merge's anchor stride (groups)
    settings: str = "set by hand"  # where keep, layers, sigma, sigma_t and stride came from
    split: str = "test"  # the clips answered: "test" (held out) or "validation"
    trained: str = "trained without merging"  # how the model was trained (`stmerge-video train`'s run beside it)

    @classmethod
    def from_dict(cls, data: Any, source: str = "the results") -> VideoResults:
        _check_keys(cls, data, source, "a video evaluation results file")
        rows = []
        for i, r in enumerate(data["rows"]):
            _check_keys(VideoRow, r, f"{source}, row {i}", "a video row")
            rows.append(VideoRow(**{**r, "prune": tuple(r["prune"]) if r["prune"] else None,
                                    "encoder_units": tuple(r["encoder_units"]), "ci": tuple(r["ci"]),
                                    "difference": tuple(r["difference"])}))
        return cls(**{**data, "rows": tuple(rows), "questions": tuple(data["questions"]),
                      "layers": tuple(data["layers"]), "stride": tuple(data.get("stride", (2, 2, 2)))})
