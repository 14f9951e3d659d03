"""The eval entry points run end to end at their smoke sizes (what CI runs of the long jobs)."""

import json

from eval import bench_merge, demo


def test_bench_merge_smoke(tmp_path):
    bench_merge.main(["--smoke", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_merge_smoke.json").read_text())
    assert [row["tokens"] for row in result["rows"]] == [64, 256]
    for row in result["rows"]:
        assert row["layer_ms"] > 0
        for name in ("st-merge window", "st-merge dense", "tome dense"):
            assert row[name]["ms"] > 0 and row[name]["r"] == row["tokens"] // 2
    table = (tmp_path / "bench_merge_smoke.md").read_text()
    assert table.count("\n| smoke-") == 2


def test_bench_merge_refreshes_the_readme_block(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{bench_merge.README_START}\nold\n{bench_merge.README_END}\nrest\n")
    bench_merge.update_readme(readme, "| new |\n")
    assert readme.read_text() == f"intro\n{bench_merge.README_START}\n| new |\n{bench_merge.README_END}\nrest\n"
    readme.write_text("no block\n")
    try:
        bench_merge.update_readme(readme, "x")
    except ValueError as err:
        assert "no <!-- bench_merge:start -->" in str(err)
    else:
        raise AssertionError("a README without the block must be refused")


def test_demo_writes_the_merge_maps(tmp_path, capsys):
    out = tmp_path / "maps.png"
    demo.main(["--out", str(out)])
    assert out.stat().st_size > 10_000
    lines = capsys.readouterr().out.splitlines()
    rows = {line[:30].strip(): line[30:].split() for line in lines if line.startswith(("ToMe", "ST-Merge"))}
    assert [int(v[0]) for v in rows.values()] == [128, 128, 64, 64]
    # ST-Merge keeps every merge local: its spread is below ToMe's at both budgets.
    assert float(rows["ST-Merge, keep 50%"][2]) < float(rows["ToMe, keep 50%"][2])
    assert float(rows["ST-Merge, keep 25% (1 step)"][2]) < float(rows["ToMe, keep 25% (2 steps)"][2])
