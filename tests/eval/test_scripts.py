"""The eval entry points run end to end at their smoke sizes (what CI runs of the long jobs)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from stmerge_eval.bench import devices as bench_devices
from stmerge_eval.bench import experts as expert_success
from stmerge_eval.bench import merge as bench_merge
from stmerge_eval.bench import pi05 as bench_pi05
from stmerge_eval.bench import scenes as bench_env
from stmerge_eval.bench import serve as bench_serve
from stmerge_eval.bench import siglip as bench_siglip
from stmerge_eval.cli import demo, demos
from stmerge_eval.data import dataset
from stmerge_eval.report import files as report
from stmerge_eval.report import stats
from stmerge_eval.sim import render, scenes, segments


def test_bench_serve_smoke(tmp_path):
    pytest.importorskip("openpi_client")
    bench_serve.main(["--smoke", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_serve_smoke.json").read_text())
    assert [(r["max_batch"], r["clients"]) for r in result["rows"]] == [(1, 1), (1, 2), (2, 1), (2, 2)]
    for r in result["rows"]:
        assert r["matching"] == r["requests"] == 3 * r["clients"] and r["requests_per_s"] > 0
        assert r["policy_calls"] >= r["requests"] / r["max_batch"]
    assert "| on (max 2) | 2 |" in (tmp_path / "bench_serve_smoke.md").read_text()


def test_bench_serve_rejects_bad_arguments(capsys):
    for argv, message in ((["--max-batch", "1"], "--max-batch must be >= 2 for a batching mode, got 1"),
                          (["--agent", "docs"], "--agent: docs has no policy/ folder"),
                          (["--clients", "0"], "argument --clients: must be an integer >= 1, got '0'")):
        with pytest.raises(SystemExit):
            bench_serve.main(argv)
        assert message in capsys.readouterr().err


def test_bench_devices_smoke(tmp_path):
    bench_devices.main(["--smoke", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_devices_smoke.json").read_text())
    assert [r["devices"] for r in result["measured"]] == [1, 2]
    assert result["measured"][0]["train_samples_speedup"] == 1.0
    assert all(r["train_samples_per_s"] > 0 and r["policy_actions_per_s"] > 0 for r in result["measured"])
    paper = next(m for m in result["modelled"] if m["model"] == "paper")
    assert 3.0e9 < paper["parameters"] < 3.6e9  # openpi's pi0.5: gemma_2b + gemma_300m + So400m/14
    one, eight = paper["rows"]
    assert one["speedup"] == 1.0 and 1.0 < eight["speedup"] < 8.0 and eight["all_reduce_ms"] > 0
    assert "Modelled, not measured" in (tmp_path / "bench_devices_smoke.md").read_text()


def test_bench_devices_rejects_bad_arguments(capsys):
    for argv, message in ((["--batch", "3", "--devices", "1", "2"], "--batch 3 must be a multiple of every --devices"),
                          (["--resolution", "30"], "--resolution 30 must be a multiple of the patch size 8"),
                          (["--model-batch", "12", "--model-devices", "8"],
                           "--model-batch 12 must be a multiple of every --model-devices count, not of [8]"),
                          (["--link-gbs", "0"], "argument --link-gbs: must be a number > 0, got '0'")):
        with pytest.raises(SystemExit):
            bench_devices.main(argv)
        assert message in capsys.readouterr().err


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


def test_readme_blocks_are_replaced(tmp_path):
    readme = tmp_path / "README.md"
    start, end = report.markers("bench_merge")
    readme.write_text(f"intro\n{start}\nold\n{end}\nrest\n")
    report.replace_block(readme, "bench_merge", "| new |\n")
    assert readme.read_text() == f"intro\n{start}\n| new |\n{end}\nrest\n"
    readme.write_text("no block\n")
    with pytest.raises(ValueError, match="no <!-- bench_merge:start -->"):
        report.replace_block(readme, "bench_merge", "x")


def test_demo_writes_the_merge_maps(tmp_path, capsys):
    out = tmp_path / "maps.png"
    demo.main(["--out", str(out), "--results", str(tmp_path)])
    assert len(json.loads((tmp_path / "demo.json").read_text())["rows"]) == 5
    assert out.stat().st_size > 10_000
    lines = capsys.readouterr().out.splitlines()
    rows = {line[:30].strip(): line[30:].split() for line in lines if line.startswith(("ToMe", "ST-Merge"))}
    assert [int(v[0]) for v in rows.values()] == [128, 128, 64, 64, 64]
    # ST-Merge keeps every merge local: its spread is below ToMe's at both budgets.
    assert float(rows["ST-Merge, keep 50%"][2]) < float(rows["ToMe, keep 50%"][2])
    assert float(rows["ST-Merge, keep 25% (1 step)"][2]) < float(rows["ToMe, keep 25% (2 steps)"][2])
    # ... and at keep 25% its prior is what costs colour fidelity: the same queues without it beat ToMe's PSNR.
    psnr = {name: float(v[1]) for name, v in rows.items()}
    assert psnr["ST-Merge, keep 25% (1 step)"] < psnr["ToMe, keep 25% (2 steps)"] < psnr["ST-Merge, no prior, keep 25%"]


def test_bench_siglip_smoke(tmp_path):
    bench_siglip.main(["--smoke", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_siglip_smoke.json").read_text())
    rows = {(r["resolution"], r["method"]): r for r in result["rows"]}
    assert len(rows) == 2 * 7
    for res, per_view in ((112, 64), (224, 256)):
        assert rows[(res, "baseline")]["tokens_per_view"] == per_view and rows[(res, "baseline")]["cosine"] > 0.999
        for keep in ("75%", "50%"):  # ToMe's own schedule: r in every layer (cut to half), at ST-Merge's FLOPs
            own = next(r for (res_, name), r in rows.items() if res_ == res and name.endswith(f"st-merge {keep})"))
            assert own["method"].startswith("tome, own schedule r=")
            assert own["gflops"] == pytest.approx(rows[(res, f"st-merge {keep}")]["gflops"], rel=0.05)
        for method in ("tome", "st-merge"):
            assert rows[(res, f"{method} 75%")]["tokens_per_view"] == round(0.75 * per_view)
            assert rows[(res, f"{method} 50%")]["predicted_speedup"] > 1.0
            assert 0.0 < rows[(res, f"{method} 50%")]["cosine"] <= 1.0 + 1e-6
    assert result["interleaved"] and "rounds that call every row" in (tmp_path / "bench_siglip_smoke.md").read_text()
    for r in result["rows"]:  # one round (the smoke size): the interval is that round's own speed-up
        low, high = r["speedup_interval"]
        assert low <= r["speedup"] <= high and r["interval_coverage"] == 0.0
        assert r["measured_over_predicted_interval"][0] == pytest.approx(low / r["predicted_speedup"])
    assert rows[(112, "baseline")]["speedup_interval"] == [1.0, 1.0]


def test_median_interval_covers_as_the_binomial_says():
    """The median's order-statistic interval: the narrowest of [x(j), x(n+1-j)] whose binomial coverage is >= 95%
    (n = 15: the 4th to the 12th smallest, 96.5%); checked against a simulated coverage, and the small-n rule."""
    x = np.arange(15.0)[::-1]  # unsorted input
    median, low, high, coverage = stats.median_interval(x)
    assert (median, low, high) == (7.0, 3.0, 11.0) and coverage == pytest.approx(1 - 2 * 576 / 2 ** 15)
    rng = np.random.default_rng(0)
    samples = rng.exponential(size=(4000, 15))  # skewed, median log 2
    hits = [lo <= np.log(2) <= hi for lo, hi in (stats.median_interval(s)[1:3] for s in samples)]
    assert abs(np.mean(hits) - coverage) < 0.015
    assert stats.median_interval([2.0, 1.0, 3.0, 5.0, 4.0])[1:] == (1.0, 5.0, 1 - 2 / 2 ** 5)  # too few for 95%
    assert stats.median_interval([3.0]) == (3.0, 3.0, 3.0, 0.0)
    with pytest.raises(ValueError, match="non-empty sample"):
        stats.median_interval([])


def test_bench_siglip_times_and_profiles_both_parameter_layouts(tmp_path):
    bench_siglip.main(["--smoke", "--out", str(tmp_path), "--layouts", "stacked", "per-layer", "--profile"])  # 112, 224
    result = json.loads((tmp_path / "bench_siglip_smoke.json").read_text())
    rows = {(r["resolution"], r["layout"], r["method"]): r for r in result["rows"]}
    assert len(rows) == len(result["rows"]) == 2 * 2 * 7 and result["layouts"] == ["stacked", "per-layer"]
    for (res, layout, method), r in rows.items():
        assert (r["over_stacked"] is None) == (layout == "stacked")
        if layout == "per-layer":
            assert r["over_stacked"] == pytest.approx(rows[res, "stacked", method]["ms"] / r["ms"])
        assert r["profile"]["categories"]["matmul"]["ms"] > 0  # XLA's per-op times of every row
    text = (tmp_path / "bench_siglip_smoke.md").read_text()
    assert "per-layer (" in text and "| op ms | matmul | data movement | merge bookkeeping | other |" in text


def test_bench_siglip_rejects_bad_arguments(capsys):
    with pytest.raises(ValueError, match="unknown variant"):
        bench_siglip.main(["--variant", "Q/14"])
    with pytest.raises(SystemExit):
        bench_siglip.main(["--keeps", "1.5"])
    assert "argument --keeps: must be a share of tokens kept in (0, 1], got '1.5'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--fidelity-agent: .* is not an agent directory"):
        bench_siglip.main(["--smoke", "--fidelity-agent", "docs"])
    with pytest.raises(SystemExit, match="--layers: the fidelity agent's SigLIP .* has 4 layers"):
        bench_siglip.main(["--layers", "0", "5"])
    with pytest.raises(SystemExit):
        bench_siglip.main(["--layouts", "scan"])
    assert "argument --layouts: invalid choice: 'scan'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="layouts must be some of"):
        bench_siglip.run("mu/14", [112], [], [0], 1, 1, None, "", layouts=())


def test_bench_pi05_smoke(tmp_path):
    bench_pi05.main(["--smoke", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_pi05_smoke.json").read_text())
    rows = {(r["resolution"], r["method"]): r for r in result["rows"]}
    assert len(rows) == 4  # baseline, ToMe, ST-Merge, ToMe's own schedule
    for res, per_camera in ((112, 64),):
        base = rows[(res, "baseline")]
        assert base["tokens_per_camera"] == per_camera and base["prefix_tokens"] == 3 * per_camera + 8
        assert base["speedup"] == 1.0 and base["ms"] > 0 and base["peak_rss_gb"] > 0.05
        for method in ("tome", "st-merge"):
            row = rows[(res, f"{method} 30%")]
            assert row["tokens_per_camera"] == round(0.3 * per_camera)
            assert row["predicted_speedup"] > 1.0 and row["full_predicted_speedup"] > 1.0
        for row in rows.values():
            assert sum(row["measured_shares"].values()) == pytest.approx(1.0)
            # stages are timed apart from the whole call: on a loaded machine their shares need not lie in
            # [0, 1] (timings are never asserted here), only be measured
            assert all(np.isfinite(v) for v in row["measured_shares"].values())
        shares = result["shares"][str(res)]
        for kind in ("flops", "full_flops"):
            assert sum(shares[kind].values()) == pytest.approx(1.0)
    table = (tmp_path / "bench_pi05_smoke.md").read_text()
    assert "full pi0.5 predicted" in table and "paper (measured)" in table and "SigLIP alone" in table
    assert result["interleaved"] and "rounds, each calling every row" in table


def test_bench_pi05_encoder_speedup_is_siglips_own_against_its_variants_baseline():
    def row(res, ms, vision, gflops, flops_vision, layout="stacked"):
        return {"resolution": res, "layout": layout, "ms": ms, "measured_shares": {"vision": vision},
                "gflops": gflops, "flops_shares": {"vision": flops_vision}}

    result = {"rows": [row(224, 100, 0.2, 10, 0.5), row(224, 50, 0.1, 4, 0.25),  # SigLIP 20 -> 5 ms, 5 -> 1 GFLOPs
                       row(224, 80, 0.25, 10, 0.5, "per-layer"), row(512, 10, 0.5, 2, 0.5)]}  # each its own base
    assert bench_pi05.encoder_speedups(result) == [(1.0, 1.0), (4.0, 5.0), (1.0, 1.0), (1.0, 1.0)]


def test_bench_pi05_two_cameras():
    """LIBERO's case: the masked camera left out of the prefix, in the tokens and the FLOPs."""
    result = bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, warmup=0, drop_masked=True)
    assert result["cameras"] == ["base_0_rgb", "left_wrist_0_rgb"]
    (base,) = result["rows"]
    assert base["method"] == "baseline" and base["prefix_tokens"] == 2 * 64 + 8 and base["ms"] > 0
    blocked = bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, warmup=0, vision_query_chunk=16)
    assert blocked["vision_query_chunk"] == 16 and "SigLIP's queries in blocks of 16" in bench_pi05.markdown(blocked)
    assert "blocks of" not in bench_pi05.markdown(result)


def test_bench_pi05_can_leave_out_tomes_own_schedule():
    """`--no-own-schedule` (memory at full size, 3 cameras, 1024 px): the baseline and both methods at every keep
    stay, only ToMe's own-schedule rows go; the results file says which."""
    size = bench_pi05.STACKS["smoke"].vision_size
    grid = (1, 8, 8)
    every = bench_siglip.methods(size, grid, [0.5, 0.3], [0, 1])
    without = bench_siglip.methods(size, grid, [0.5, 0.3], [0, 1], own_schedule=False)
    assert list(without) == ["baseline", "tome 50%", "st-merge 50%", "tome 30%", "st-merge 30%"]
    assert [k for k in every if k not in without] == [k for k in every if k.startswith("tome, own schedule")] != []
    result = bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, warmup=0, own_schedule=False)
    assert result["own_schedule"] is False


def test_bench_pi05_times_each_dtype_and_layout_with_its_parameters():
    """bfloat16 rows run bfloat16 parameters (as openpi serves them), per-layer rows per-layer ones; each row is set
    against the first variant's (float32, stacked)."""
    result = bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, warmup=0,  # the baseline row alone
                            dtypes=["float32", "bfloat16"], layouts=["stacked", "per-layer"])
    rows = {(r["dtype"], r["layout"], r["method"]): r for r in result["rows"]}
    assert result["dtypes"] == ["float32", "bfloat16"] and result["layouts"] == ["stacked", "per-layer"]
    assert len(rows) == len(result["rows"]) == 4
    for (dtype, layout, method), r in rows.items():
        assert (r["over_first"] is None) == ((dtype, layout) == ("float32", "stacked"))
        if r["over_first"] is not None:
            assert r["over_first"] == pytest.approx(rows["float32", "stacked", method]["ms"] / r["ms"])
    assert "baseline, bfloat16 per-layer (" in bench_pi05.markdown(result)
    config = dataclasses.replace(bench_pi05.STACKS["smoke"], dtype="bfloat16", layout="per-layer")
    params = bench_pi05.parameters(config)
    assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype("bfloat16")}
    shapes = jax.eval_shape(bench_pi05.pi05.Pi05(config).init, jax.random.key(0))  # openpi's tree, leaf for leaf
    assert jax.tree.map(lambda p: p.shape, params) == jax.tree.map(lambda s: s.shape, shapes)
    assert "layers_0" in params["PaliGemma"]["llm"]


def test_bench_pi05_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit, match="--layers must be SigLIP layers"):
        bench_pi05.main(["--layers", "40"])
    with pytest.raises(SystemExit):
        bench_pi05.main(["--keeps", "0"])
    assert "argument --keeps: must be a share of tokens kept in (0, 1], got '0'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_pi05.main(["--num-steps", "ten"])
    with pytest.raises(SystemExit):
        bench_pi05.main(["--dtypes", "float16"])
    with pytest.raises(SystemExit):
        bench_pi05.main(["--layouts", "scan"])
    with pytest.raises(ValueError, match="layouts must be some of"):  # the function, before any compute
        bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, layouts=["scan"])
    with pytest.raises(ValueError, match="dtypes must be some of"):
        bench_pi05.run("smoke", [112], [], [0], repeats=1, num_steps=1, dtypes=["float16"])
    with pytest.raises(SystemExit):
        bench_pi05.main(["--warmup", "-1"])
    assert "argument --num-steps: must be an integer >= 1, got 'ten'" in capsys.readouterr().err


def test_demos_smoke_writes_a_loadable_dataset(tmp_path, capsys):
    out = tmp_path / "demos"
    demos.main(["--smoke", "--out", str(out)])
    ds = dataset.Dataset(out)
    assert len(ds) == 2 and ds.resolution == 64
    ep = ds.episode(0)
    n = len(ep["actions"])
    assert ep["agentview"].shape == (n, 64, 64, 3) and ep["state"].shape == (n, 8) and bool(ep["success"])
    assert ep["prompt"].startswith("Pick the akita black bowl")
    assert "2/2 successful" in capsys.readouterr().out
    demos.main(["--smoke", "--out", str(out)])  # again: nothing missing, nothing added
    assert len(dataset.Dataset(out)) == 2
    with pytest.raises(SystemExit):
        demos.main(["--suite", "libero_10", "--tasks", "STUDY_SCENE1_read_the_book", "--out", str(out)])  # no such task
    assert "no covered task 'STUDY_SCENE1_read_the_book'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        demos.main(["--resolution", "4096", "--out", str(out)])
    # the same episodes drawn again at 32 px from their positions: frames as a direct render, the rest kept
    demos.main(["--rerender", str(out), "--resolution", "32", "--out", str(tmp_path / "demos32")])
    small = dataset.Dataset(tmp_path / "demos32").episode(0)
    assert small["agentview"].shape == (n, 32, 32, 3) and small["prompt"] == ep["prompt"]
    for k in ("state", "actions", "labels", "qpos"):
        np.testing.assert_array_equal(small[k], ep[k])
    scene = scenes.build_scene(scenes.get_task("libero_spatial", "0"))
    with render.Renderer(scene.mj_model, 32) as renderer:
        direct = renderer.render(ep["qpos"][-1:], ep["mocap_pos"][-1:], ep["mocap_quat"][-1:])
    np.testing.assert_array_equal(small["wrist"][-1:], direct["wrist"])
    # with what each 8 x 8 patch shows, as the segmentation of the same frames gives it
    demos.main(["--rerender", str(out), "--resolution", "32", "--segments-patch", "8", "--out", str(tmp_path / "seg")])
    seg = dataset.Dataset(tmp_path / "seg")
    things = seg.episode(0)["agentview_things"]
    assert seg.segments_patch == 8 and things.shape == (n, 4, 4) and things.dtype == np.int16
    with render.Renderer(scene.mj_model, 32) as renderer:
        bodies = renderer.bodies(ep["qpos"][-1:], ep["mocap_pos"][-1:], ep["mocap_quat"][-1:])
    expected = segments.patch_labels(bodies["agentview"], 8, segments.robot_bodies(scene.mj_model))
    np.testing.assert_array_equal(things[-1].ravel(), expected[0])
    assert len(np.unique(things)) > 2  # the background and more than one thing
    batch = next(seg.batches(3, 10))
    assert batch["wrist_things"].shape == (3, 4, 4) and "agentview_things" not in next(ds.batches(3, 10))
    with pytest.raises(SystemExit, match="holds a dataset with"):  # one dataset: all episodes with segments, or none
        demos.main(["--rerender", str(out), "--resolution", "32", "--out", str(tmp_path / "seg")])
    for bad in (["--segments-patch", "8", "--out", str(tmp_path / "y")],
                ["--rerender", str(out), "--resolution", "32", "--segments-patch", "5", "--out", str(tmp_path / "y")]):
        with pytest.raises(SystemExit):
            demos.main(bad)
    err = capsys.readouterr().err
    assert "it needs --rerender" in err and "--segments-patch 5 must divide --resolution 32" in err
    # a part of a set: seeds and tasks picked, the others left out
    demos.main(["--rerender", str(out), "--episodes", "1", "--first-seed", "1", "--resolution", "32",
                "--out", str(tmp_path / "seed1")])
    assert [e["seed"] for e in dataset.Dataset(tmp_path / "seed1").episodes] == [1]
    with pytest.raises(SystemExit, match="holds none of the tasks asked for"):
        demos.main(["--rerender", str(out), "--suite", "libero_object", "--resolution", "32",
                    "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit):
        demos.main(["--rerender", str(out), "--first-seed", "1", "--resolution", "32", "--out", str(tmp_path / "x")])
    assert "--first-seed 1 with --rerender picks seeds only with --episodes" in capsys.readouterr().err


def test_expert_success_smoke(tmp_path):
    expert_success.main(["--smoke", "--out", str(tmp_path)])  # a console script: it returns nothing (exit 0)
    (row,) = json.loads((tmp_path / "expert_success_smoke.json").read_text())["rows"]
    assert row["episodes"] == 2 and row["successes"] == 2 and row["ci95"][0] > 0.1
    assert row["most_contacts"] >= 5 and row["crowded_steps"] == 0  # its five objects each rest on something
    assert "| **spatial** | all 1 tasks | **2/2 (100.0%)** |" in (tmp_path / "expert_success_smoke.md").read_text()
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(10, 10)[1] == 1.0
    assert stats.wilson(0, 270)[0] == 0.0 and stats.wilson(270, 270)[1] == 1.0  # exact, not rounded off
    assert "(seeds 0 to 1)" in (tmp_path / "expert_success_smoke.md").read_text()
    with pytest.raises(SystemExit):
        expert_success.main(["--first-seed", "-1", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):  # one suite's run would replace the docs' table of all four
        expert_success.main(["--suites", "libero_goal", "--readme", str(tmp_path / "scenes.md"), "--out", str(tmp_path)])
    assert not (tmp_path / "scenes.md").exists()


def test_expert_success_resumes_after_its_last_finished_task(tmp_path, monkeypatch, capsys):
    """Killed after its task (here: before writing the table), the run leaves a progress file; started again with
    the same arguments it takes the task from it without simulating anything; with other arguments it refuses."""
    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(expert_success, "write_results", killed)
    with pytest.raises(KeyboardInterrupt):
        expert_success.main(["--smoke", "--out", str(tmp_path)])
    progress = tmp_path / "expert_success_smoke.progress.json"
    (done,) = json.loads(progress.read_text())["done"].values()
    with pytest.raises(SystemExit):
        expert_success.main(["--smoke", "--noise", "0.2", "--out", str(tmp_path)])
    assert "progress of another job (it differs in ['noise'])" in capsys.readouterr().err
    monkeypatch.undo()
    monkeypatch.setattr(expert_success.experts, "run_episodes", killed)  # nothing is simulated again
    expert_success.main(["--smoke", "--out", str(tmp_path)])
    (row,) = json.loads((tmp_path / "expert_success_smoke.json").read_text())["rows"]
    assert row == done and not progress.exists()


def test_bench_env_smoke(tmp_path):
    bench_env.main(["--smoke", "--out", str(tmp_path)])
    (row,) = json.loads((tmp_path / "bench_env_smoke.json").read_text())["rows"]
    assert set(row["steps_per_s"]) == {"2"} and row["steps_per_s"]["2"] > 0 and row["frames_per_s"]["64"]["2"] > 0
    assert (tmp_path / "bench_env_smoke.md").read_text().count(f"| libero_spatial | {row['contact_pairs']} | 2 |") == 1


def test_bench_env_compares_two_runs(tmp_path, capsys):
    def run(name, pairs, rates):
        rows = [{"suite": "libero_spatial", "task": "pick_up", "contact_pairs": pairs, "steps_per_s": rates}]
        (tmp_path / name).write_text(json.dumps({"rows": rows, "machine": {"jax": "0.9.2"}}))
        return str(tmp_path / name)

    old, new = run("old.json", 18, {"1": 80.0, "64": 260.0}), run("new.json", 145, {"1": 20.0, "8": 50.0, "64": 65.0})
    bench_env.main(["--compare", old, new, "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "bench_env_compare.json").read_text())["rows"]
    assert [(r["batch"], r["ratio"]) for r in rows] == [(1, 0.25), (64, 0.25)]  # batch 8 only in the new run
    assert "| libero_spatial | 18 -> 145 | 64 | 260 | 65 | 0.25 |" in (tmp_path / "bench_env_compare.md").read_text()
    (tmp_path / "other.json").write_text(json.dumps({"rows": [{"suite": "libero_goal"}]}))
    with pytest.raises(ValueError, match="other.json is not a stmerge-bench-scenes results file"):
        bench_env.main(["--compare", old, str(tmp_path / "other.json"), "--out", str(tmp_path)])
    with pytest.raises(FileNotFoundError, match="missing.json: no such results file"):
        bench_env.main(["--compare", old, str(tmp_path / "missing.json"), "--out", str(tmp_path)])
    elsewhere = run("elsewhere.json", 10, {"2": 1.0})
    with pytest.raises(ValueError, match="share no scene and batch size"):
        bench_env.main(["--compare", old, elsewhere, "--out", str(tmp_path)])
    (tmp_path / "text.json").write_text("rows")
    with pytest.raises(ValueError, match="text.json is not JSON"):
        bench_env.main(["--compare", old, str(tmp_path / "text.json"), "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="zero.json is not a stmerge-bench-scenes results file"):
        bench_env.main(["--compare", run("zero.json", 18, {"1": 0.0}), new, "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        bench_env.main(["--compare", old, new, "--smoke", "--out", str(tmp_path)])
    assert "--compare measures nothing: --smoke would be ignored" in capsys.readouterr().err
