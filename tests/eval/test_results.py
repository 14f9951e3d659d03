"""stmerge_eval.report.results: the shipped results files read back into records that rebuild the docs' tables
exactly; malformed files are refused naming the file and the fields."""

import json
import pathlib

import pytest

from stmerge_eval.report import results, tables
from stmerge_eval.report.files import markers
from stmerge_eval.report.timing import describe_machine, huge_pages, machine_info

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def block(page: str, name: str) -> str:
    start, end = markers(name)
    return (ROOT / "docs" / page).read_text().split(start)[1].split(end)[0].strip()


def test_closed_loop_files_rebuild_the_docs_table():
    record = results.combine([results.ClosedLoopResults.read(RESULTS / f"{n}.json") for n in ("vla32", "vla64", "vla128")])
    assert tables.tables(record).strip() == block("closed_loop.md", "vla_libero")
    assert record.split == "validation" and record.first_seed == 100_000  # files from before the splits
    assert [r.success.successes for r in record.rows if r.name == "baseline"] == [33, 23, 16]


def test_video_file_rebuilds_the_docs_table():
    record = results.VideoResults.read(RESULTS / "video_ablation.json")
    assert tables.video_table(record).strip() == block("video.md", "video_ablation")


def test_a_round_trip_is_exact(tmp_path):
    record = results.ClosedLoopResults.read(RESULTS / "vla128.json")
    record.write(tmp_path / "again.json")
    assert results.ClosedLoopResults.read(tmp_path / "again.json") == record
    video = results.VideoResults.read(RESULTS / "video_ablation.json")
    video.write(tmp_path / "video.json")
    assert results.VideoResults.read(tmp_path / "video.json") == video


def test_malformed_files_are_refused_by_name(tmp_path):
    data = json.loads((RESULTS / "vla32.json").read_text())
    (tmp_path / "extra.json").write_text(json.dumps({**data, "colour": "red"}))
    with pytest.raises(ValueError, match="extra.json is not an evaluate results file: it lacks \\[\\] and has "
                                         "unknown \\['colour'\\]"):
        results.ClosedLoopResults.read(tmp_path / "extra.json")
    row = {k: v for k, v in data["rows"][0].items() if k != "latency_ms"}
    (tmp_path / "row.json").write_text(json.dumps({**data, "rows": [row]}))
    with pytest.raises(ValueError, match="row.json, row 0 is not a closed-loop row: it lacks \\['latency_ms'\\]"):
        results.ClosedLoopResults.read(tmp_path / "row.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(ValueError, match="list.json is not a video evaluation results file: it is a list"):
        results.VideoResults.read(tmp_path / "list.json")
    with pytest.raises(ValueError, match="need 0 <= successes <= episodes"):
        results.Summary.of(3, 2)


def test_results_name_the_machine_they_ran_on():
    info = machine_info()
    assert info["cores"] >= 1 and describe_machine(info).startswith(info["cpu"])
    assert describe_machine({"cpu": "x86_64"}) == "x86_64"  # a file from before the model and cores were kept
    assert describe_machine({"cpu": "x86_64", "cpu_model": "AMD EPYC", "cores": 2}) == "x86_64, AMD EPYC, 2 cores"
    assert describe_machine({"cpu": "x86_64", "cores": 2, "huge_pages": "madvise"}) == "x86_64, 2 cores, huge pages madvise"


def test_huge_pages_reads_the_kernel_mode_and_the_malloc_tunable(tmp_path, monkeypatch):
    mode = tmp_path / "enabled"
    mode.write_text("always [madvise] never\n")
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    assert huge_pages(str(mode)) == "madvise"
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1")
    assert huge_pages(str(mode)) == "madvise, glibc.malloc.hugetlb=1"
    assert huge_pages(str(tmp_path / "missing")) is None
