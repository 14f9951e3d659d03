"""stmerge_eval.policy.agent, stmerge_eval.policy.train, stmerge_eval.loops.closed_loop and the stmerge_eval.cli.vla commands, on the smoke model and tiny data."""

import dataclasses
import json
import pathlib
import re
import shutil

import jax
import numpy as np
import pytest

from stmerge_eval import presets
from stmerge_eval.cli import vla
from stmerge_eval.data import dataset
from stmerge_eval.loops import closed_loop, probe
from stmerge_eval.policy import agent as agent_lib
from stmerge_eval.policy import key_objective, train
from stmerge_eval.report import results, stats, tables
from stmerge_eval.report.files import markers
from stmerge_eval.sim import scenes
from stmerge_eval.sim.env import Env
from stmerge_eval.sim.render import Renderer

TASK = scenes.covered_tasks()[0]
RES = 32
ROOT = pathlib.Path(__file__).resolve().parents[2]


def _write_dataset(root, episodes=4, length=12, segments_patch=None):
    """Random frames; labels a fixed function of the state, so there is something to learn (the executed
    actions are noise: training must not read them); with `segments_patch`, random things per patch."""
    w = dataset.DatasetWriter(root, RES, ("agentview", "wrist"), 20, segments_patch)
    for seed in range(episodes):
        rng = np.random.default_rng(seed)
        state = rng.uniform(-0.5, 0.5, (length, 8)).astype(np.float32)
        labels = np.tanh(state[:, :7] * 2).astype(np.float32)
        w.add(TASK.suite, TASK.name, TASK.language, seed, {
            "agentview": rng.integers(0, 255, (length, RES, RES, 3), np.uint8),
            "wrist": rng.integers(0, 255, (length, RES, RES, 3), np.uint8), "state": state, "labels": labels,
            "actions": rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            "qpos": np.zeros((length, 3)), "mocap_pos": np.zeros((length, 1, 3)),
            "mocap_quat": np.zeros((length, 1, 4)), "success": np.asarray(True),
            **({k: rng.integers(-1, 3, (length, RES // segments_patch, RES // segments_patch)).astype(np.int16)
                for k in dataset.THINGS} if segments_patch else {})})
    return dataset.Dataset(root)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("data"))


def _fresh(data):
    return train.new_agent(presets.MODELS["smoke"], data, presets.PROMPT_TOKENS["smoke"], seed=0)


CONFIG = train.TrainConfig(steps=6, batch_size=4, peak_lr=1e-3, warmup_steps=1, checkpoint_every=2, log_every=1)


def _fixed_loss(agent, data):
    obs, actions, weight = train.AgentLoss(agent, CONFIG).inputs(next(data.batches(16, agent.horizon, seed=123)))
    per_step = agent.policy.compute_loss(agent.params, jax.random.key(7), obs, actions)
    return float(np.sum(per_step * weight) / np.sum(weight))


def test_every_budget_trains_each_batch_under_one_drawn_schedule(data, tmp_path, capsys):
    """--every-budget: each batch's loss is exactly one schedule's loss, the draw follows the step's key, and
    the run records the schedules and ends with an unmerged agent."""
    agent = _fresh(data)  # its SigLIP head starts at zero (openpi's init), so merging changes nothing until trained:
    leaves, tree = jax.tree.flatten(agent.params)  # weights moved off it
    keys = jax.random.split(jax.random.key(0), len(leaves))
    agent = dataclasses.replace(agent, params=tree.unflatten(
        [x + 0.05 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]))
    schedules = vla.every_budget(agent, [0.5], [0])
    names = [len(s.steps) and s.steps[0].config.bipartite for s in schedules]
    assert len(schedules) == 3 and names == [0, True, False]  # unmerged, ToMe, ST-Merge
    mixed = train.AgentLoss(agent, CONFIG, schedules)
    inputs = mixed.inputs(next(data.batches(4, agent.horizon, seed=5)))
    alone = [float(train.AgentLoss(agent.with_config(schedule=s), CONFIG)(agent.params, inputs, jax.random.key(3)))
             for s in schedules]
    assert len(set(alone)) == 3  # the schedules change the loss
    drawn = [float(mixed(agent.params, inputs, jax.random.key(k))) for k in (3, 3)]
    assert drawn[0] == drawn[1] and min(abs(drawn[0] - a) for a in alone) < 1e-6
    picked = {int(jax.random.randint(jax.random.fold_in(jax.random.key(k), 1), (), 0, 3)) for k in range(12)}
    assert picked == {0, 1, 2}  # twelve steps' keys draw every schedule
    assert float(train.AgentLoss(agent, CONFIG)(agent.params, inputs, jax.random.key(3))) == alone[0]
    with pytest.raises(ValueError, match="two or more MergeSchedules"):
        train.AgentLoss(agent, CONFIG, schedules[:1])
    run = tmp_path / "every"
    assert vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(run), "--every-budget", "0.5"]) == 0
    described = json.loads((run / "run.json").read_text())
    assert described["random_schedules"] == json.loads(json.dumps([s.to_dict() for s in schedules]))
    assert agent_lib.load_agent(run / "agent").policy.config.schedule.steps == ()
    with pytest.raises(SystemExit):
        vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(run), "--every-budget", "0.5",
                  "--method", "tome", "--keep", "0.5"])
    assert "--every-budget draws its own schedules: not with --method" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--every-budget-layers"):
        vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(tmp_path / "x"), "--every-budget", "0.5",
                  "--every-budget-layers", "1"])


def test_training_lowers_the_loss_and_writes_its_run(data, tmp_path):
    agent = _fresh(data)
    # the agent keeps the weights' average with openpi-like decay 0.999: after 40 steps it must follow the
    # weights (a fixed 0.999 would still hold 96% of the initial ones and not lower the loss)
    config = train.TrainConfig(steps=40, batch_size=8, peak_lr=2e-3, warmup_steps=2, ema_decay=0.999, noise_samples=2,
                               checkpoint_every=20, log_every=5)
    trained = train.train(agent, data, config, tmp_path / "run", progress=False)
    assert _fixed_loss(trained, data) < 0.7 * _fixed_loss(agent, data)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(5, 41, 5)) and all(r["samples_per_s"] > 0 for r in rows)
    assert (tmp_path / "run" / "loss.png").stat().st_size > 5000
    loaded = agent_lib.load_agent(tmp_path / "run" / "agent")
    assert loaded.tokenizer == agent.tokenizer and loaded.policy == agent.policy
    jax.tree.map(np.testing.assert_array_equal, loaded.params, jax.device_get(trained.params))


def test_the_average_warms_up():
    decays = [float(train.ema_decay(0.999, step)) for step in (1, 10, 100, 10_000)]
    np.testing.assert_allclose(decays, [2 / 11, 11 / 20, 101 / 110, 0.999], rtol=1e-6)


def test_a_killed_run_resumes_to_identical_parameters(data, tmp_path):
    straight = train.train(_fresh(data), data, CONFIG, tmp_path / "straight", progress=False)

    def crash(step):
        if step == 5:  # the last checkpoint is step 4; step 5 is lost
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train.train(_fresh(data), data, CONFIG, tmp_path / "resumed", on_step=crash, progress=False)
    assert not (tmp_path / "resumed" / "agent").exists()
    # how often a run saves is none of its settings: resumed with checkpoints every 3 steps, it ends the same
    resumed = train.train(_fresh(data), data, dataclasses.replace(CONFIG, checkpoint_every=3), tmp_path / "resumed",
                          progress=False)
    jax.tree.map(np.testing.assert_array_equal, resumed.params, straight.params)
    assert json.loads((tmp_path / "resumed" / "run.json").read_text())["train"]["checkpoint_every"] == 3
    rows = [json.loads(line)["step"] for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4, 5, 6]  # the lost step's log line was dropped and written again
    with pytest.raises(ValueError, match="holds a run with other settings \\(train.steps differ"):
        train.train(_fresh(data), data, dataclasses.replace(CONFIG, steps=7), tmp_path / "resumed")


def test_augmentation_shifts_the_agent_view_and_never_the_wrist():
    rng = np.random.default_rng(0)
    images = {k: jax.numpy.asarray(rng.integers(0, 256, (8, 16, 16, 3)), jax.numpy.uint8)
              for k in ("base_0_rgb", "left_wrist_0_rgb")}
    out = train.augment(jax.random.key(0), images, max_shift=2)
    np.testing.assert_array_equal(out["left_wrist_0_rgb"], images["left_wrist_0_rgb"])
    base, moved = np.asarray(images["base_0_rgb"]), np.asarray(out["base_0_rgb"])
    assert moved.shape == base.shape and (moved != base).any()
    for before, after in zip(base, moved):  # each image is its own shift of at most 2 pixels
        padded = np.pad(before, ((2, 2), (2, 2), (0, 0)), mode="edge")
        assert any((padded[dy:dy + 16, dx:dx + 16] == after).all() for dy in range(5) for dx in range(5))
    unshifted = train.augment(jax.random.key(0), images, max_shift=0)
    assert all(unshifted[k] is images[k] for k in images)


def test_train_config_refuses_bad_settings():
    with pytest.raises(ValueError, match="noise_samples must be an int >= 1, got 0"):
        train.TrainConfig(noise_samples=0)
    with pytest.raises(ValueError, match="warmup_steps must be an int in \\[0, steps=10\\), got 10"):
        train.TrainConfig(steps=10, warmup_steps=10)
    with pytest.raises(ValueError, match="need peak_lr > 0"):
        train.TrainConfig(peak_lr=0.0, decay_lr=0.0)


def test_agent_transforms_and_errors(data):
    agent = _fresh(data)
    frames = {"agentview": np.zeros((2, RES, RES, 3), np.uint8), "wrist": np.zeros((2, RES, RES, 3), np.uint8)}
    obs = agent.observation(frames, np.zeros((2, 8)), [TASK.language] * 2)
    assert set(obs.images) == {"base_0_rgb", "left_wrist_0_rgb"} and obs.tokenized_prompt.shape == (2, 32)
    actions, clipped = agent.actions(np.full((2, 10, 8), 5.0))
    assert actions.shape == (2, 10, 7) and actions.max() <= 1 and clipped.all()
    norm = agent.model_actions(np.zeros((3, 7)))
    assert norm.shape == (3, 8) and (norm[:, 7] == 0).all()
    np.testing.assert_allclose(agent.actions(norm[None])[0][0], 0.0, atol=1e-5)  # normalise, then back
    with pytest.raises(ValueError, match=r"frames\['wrist'\] must be uint8 \[2, 32, 32, 3\]"):
        agent.observation({**frames, "wrist": np.zeros((2, 64, 64, 3), np.uint8)}, np.zeros((2, 8)), ["x"] * 2)
    with pytest.raises(ValueError, match="robot_state must be finite"):
        agent.observation(frames, np.zeros((2, 7)), ["x"] * 2)
    obs = agent.observation(frames, np.zeros((2, 8)), ["open the microwave, then close it"] * 2)  # any words
    assert obs.tokenized_prompt_mask.sum() > 2 * 7
    with pytest.raises(ValueError, match="more than max_len=32"):
        agent.observation(frames, np.zeros((2, 8)), ["open the microwave " * 12] * 2)
    with pytest.raises(ValueError, match="do not match the tokenizer"):
        agent.with_config(max_token_len=40)
    with pytest.raises(ValueError, match="not an agent directory"):
        agent_lib.load_agent(data.root)


def test_evaluation_seed_ranges_are_disjoint_and_clear_of_the_demonstrations():
    validation, test = closed_loop.split_seeds("validation", 50), closed_loop.split_seeds("test", 50)
    assert validation[0] == 100_000 and test[0] == 200_000 and not set(validation) & set(test)
    assert min(validation + test) >= closed_loop.SPLIT_SIZE  # demonstrations use seeds 0, 1, 2, ...
    last = closed_loop.split_seeds("validation", closed_loop.SPLIT_SIZE)[-1]
    assert last < presets.SPLITS["test"]
    with pytest.raises(ValueError, match="unknown split 'train'"):
        closed_loop.split_seeds("train", 5)
    with pytest.raises(ValueError, match="episodes must be an int in \\[1, 100000\\]"):
        closed_loop.split_seeds("test", 0)


def test_quantiles_are_openpis_unless_a_dimension_is_sparse():
    rng = np.random.default_rng(0)
    x = np.stack([rng.uniform(-1, 1, 10000), np.zeros(10000), np.zeros(10000)], axis=1)
    x[:50, 2] = rng.uniform(-1, 1, 50)  # turns in 0.5% of the steps: q01 = q99 = 0
    q = agent_lib.Quantiles.of(x)
    assert (q.q01[0], q.q99[0]) == (np.quantile(x[:, 0], 0.01), np.quantile(x[:, 0], 0.99))
    assert q.q01[1] == q.q99[1] == 0  # constant: normalised to -1 as by openpi
    assert (q.q01[2], q.q99[2]) == (x[:, 2].min(), x[:, 2].max())  # openpi's would map a turn of 1 to ~2e6
    assert np.abs(q.normalize(x)[:, 2]).max() <= 1 + 1e-6
    np.testing.assert_allclose(q.unnormalize(q.normalize(x)), x, atol=1e-9)


def test_snapshots_make_a_learning_curve(data, tmp_path):
    run = tmp_path / "run"
    assert vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(run), "--snapshot-every", "6"]) == 0
    assert list(train.snapshots(run)) == [6, 12]
    final = agent_lib.load_agent(run / "agent")
    np.testing.assert_array_equal(jax.tree.leaves(agent_lib.load_agent(train.snapshots(run)[12]).params)[0],
                                  jax.tree.leaves(final.params)[0])  # the last snapshot is the finished agent
    args = ["curve", "--run", str(run), "--tasks", "1", "--episodes", "2", "--max-steps", "10",
            "--out", str(tmp_path / "res"), "--stem", "c"]
    assert vla.main(args) == 0
    result = json.loads((tmp_path / "res" / "c.json").read_text())
    assert [p["step"] for p in result["points"]] == [6, 12] and result["split"] == "validation"
    for p in result["points"]:
        assert p["episodes"] == 2 and 0 <= p["ci95"][0] <= p["rate"] <= p["ci95"][1] and p["loss"] > 0
        row = results.Row.from_dict(p["row"])  # each episode kept: a point pairs with other evaluations
        assert row.success.successes == p["successes"] and len(row.tasks) == 1
        assert results.paired(row, row)[0] == 0
    logged = [r["loss"] for r in train.read_metrics(run) if r["step"] <= 12]  # all within the window of step 12
    assert len(logged) > 1 and result["points"][1]["loss"] == pytest.approx(sum(logged) / len(logged))
    assert (tmp_path / "res" / "c.png").stat().st_size > 5000
    table = (tmp_path / "res" / "c.md").read_text().splitlines()
    suite = result["suites"][0]
    assert table[0] == f"| step | {suite} | average (95% CI) | training loss |" and len(table) == 2 + 2 + 2
    assert table[3].startswith(f"| 12 | {result['points'][1]['suites'][suite]['rate']:.1%} | ")
    cached = sorted(run.glob("curve/curve_*/*.json"))
    assert [c.name for c in cached] == ["0000006.json", "0000012.json"]  # finished: no progress file left
    stamps = [c.stat().st_mtime_ns for c in cached]
    assert vla.main(args) == 0 and [c.stat().st_mtime_ns for c in cached] == stamps  # kept, not evaluated again
    assert json.loads((tmp_path / "res" / "c.json").read_text())["points"] == result["points"]
    shutil.rmtree(train.snapshots(run)[6])  # a point outlives its snapshot's weights (a run carried without them)
    assert vla.main(args) == 0 and json.loads((tmp_path / "res" / "c.json").read_text())["points"] == result["points"]
    assert vla.main([*args, "--every", "12"]) == 0  # only the snapshots at multiples of 12, from their caches
    assert [p["step"] for p in json.loads((tmp_path / "res" / "c.json").read_text())["points"]] == [12]
    with pytest.raises(SystemExit, match="no snapshot of .* is at a multiple of it"):
        vla.main([*args, "--every", "5"])
    (cached[1]).unlink()  # as while a curve runs: step 12 not measured yet
    assert vla.main([*args, "--measured-only"]) == 0 and not cached[1].exists()  # nothing evaluated
    assert [p["step"] for p in json.loads((tmp_path / "res" / "c.json").read_text())["points"]] == [6]
    with pytest.raises(SystemExit, match="--measured-only: no snapshot of .* is measured"):
        vla.main([*args, "--every", "12", "--measured-only"])
    with pytest.raises(SystemExit, match="has no snapshots"):
        vla.main(["curve", "--run", str(tmp_path / "res")])
    with pytest.raises(SystemExit, match=r"stmerge-vla train: snapshot_every \(4\) must be a multiple of checkpoint_every"):
        vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(tmp_path / "x"), "--snapshot-every", "4"])


def test_commands_train_evaluate_and_tables(data, tmp_path, capsys):
    """The whole path: train, fine-tune with merging, evaluate closed-loop, tables from the results file."""
    run = tmp_path / "base"
    assert vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(run)]) == 0
    merged = tmp_path / "merged"
    assert vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(merged), "--init", str(run / "agent"),
                     "--method", "st-merge", "--keep", "0.25"]) == 0
    readme = tmp_path / "README.md"
    start, end = markers("vla_libero")
    readme.write_text(f"intro\n{start}\nold\n{end}\n")
    with pytest.raises(SystemExit, match=r"--layers: merging in 2 layers from 1 needs more than the agents' 2"):
        vla.main(["evaluate", "--smoke", "--agents", str(run / "agent"), "--layers", "0", "1"])
    with pytest.raises(SystemExit, match="keep=0.05 is out of reach for ToMe's split"):
        vla.main(["evaluate", "--smoke", "--agents", str(run / "agent"), "--keeps", "0.05", "--out", str(tmp_path)])
    assert vla.main(["evaluate", "--smoke", "--agents", str(run / "agent"), "--keeps", "0.25", "--ablation",
                     "--size-bias", "--merge-trained", str(merged / "agent"), "--out", str(tmp_path / "res"),
                     "--readme", str(readme)]) == 0
    result = json.loads((tmp_path / "res" / "vla_smoke.json").read_text())
    assert not (tmp_path / "res" / "vla_smoke.progress.json").exists()  # kept only while the evaluation runs
    names = [r["name"] for r in result["rows"]]
    assert names[:5] + names[6:] == ["baseline", "tome 25%", "tome 25% + LM size bias", "st-merge 25%",
                                     "st-merge 25% + LM size bias", "+queues 25%", "st-merge 25% (fine-tuned with it)"]
    own = result["rows"][5]  # ToMe's own schedule (r in every SigLIP layer) at ST-Merge's policy FLOPs
    assert re.fullmatch(r"tome own r=\d+", own["name"]) and len(own["schedule"]["steps"]) >= 2
    assert abs(own["gflops"] - result["rows"][3]["gflops"]) < 0.2 * result["rows"][3]["gflops"]
    for r in result["rows"]:
        s = r["suites"]["all"]
        assert s["episodes"] == 2 and 0 <= s["ci95"][0] <= s["rate"] <= s["ci95"][1] <= 1
        assert r["latency_ms"] > 0 and r["calls"] > 0 and r["invalid_actions"] == 0
        assert r["tasks"][TASK.name]["episodes"] == 2 and 0 <= r["clipped_share"] <= 1
    assert [r["tokens_per_camera"] for i, r in enumerate(result["rows"]) if i != 5] == [16, 4, 4, 4, 4, 4, 4]
    assert result["rows"][-1]["trained"] == "st-merge 25%"
    md = (tmp_path / "res" / "vla_smoke.md").read_text()
    record = results.ClosedLoopResults.from_dict(result)
    assert tables.tables(record) in md and tables.tables(record) in readme.read_text()
    assert results.ClosedLoopResults.read(tmp_path / "res" / "vla_smoke.json") == record  # the file is the record
    assert "| 32 | 4 | st-merge 25% | no merging |" in md and "+ queue partitioning" in md
    # the tables come from the results file: regenerated from it alone, they are the same
    assert vla.main(["tables", "--results", str(tmp_path / "res" / "vla_smoke.json"), "--stem", "again",
                     "--out", str(tmp_path / "res")]) == 0
    assert (tmp_path / "res" / "again.md").read_text() == md
    assert (tmp_path / "res" / "again.png").stat().st_size > 5000
    # a long evaluation split into runs (here: the baseline, then the rest) makes the same tables
    parts = [{**result, "rows": result["rows"][:1], "seconds": 1.0},
             {**result, "rows": result["rows"][1:], "seconds": result["seconds"] - 1.0}]
    for i, part in enumerate(parts):
        (tmp_path / f"part{i}.json").write_text(json.dumps(part))
    assert vla.main(["tables", "--results", str(tmp_path / "part0.json"), str(tmp_path / "part1.json"), "--stem",
                     "parts", "--out", str(tmp_path / "res")]) == 0
    assert (tmp_path / "res" / "parts.md").read_text() == md
    parts_of = results.ClosedLoopResults.from_dict
    with pytest.raises(ValueError, match="different settings: \\['episodes'\\]"):
        results.combine([parts_of(parts[0]), parts_of({**parts[1], "episodes": 3})])
    assert result["split"] == "validation" and result["first_seed"] == presets.SPLITS["validation"]
    with pytest.raises(ValueError, match="different settings: \\['split'\\]"):
        results.combine([parts_of(parts[0]), parts_of({**parts[1], "split": "test"})])
    (tmp_path / "other.json").write_text(json.dumps({**parts[1], "episodes": 3}))
    with pytest.raises(SystemExit, match="--results: results 0 and 1 were evaluated with different settings"):
        vla.main(["tables", "--results", str(tmp_path / "part0.json"), str(tmp_path / "other.json")])
    with pytest.raises(ValueError, match="more than one results file: \\[\\('baseline', 32\\)\\]"):
        results.combine([parts_of(parts[0]), record])
    (tmp_path / "notes.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit, match="notes.json is not an evaluate results file: it lacks \\['suites'"):
        vla.main(["tables", "--results", str(tmp_path / "part0.json"), str(tmp_path / "notes.json")])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(SystemExit, match="broken.json is not JSON"):
        vla.main(["tables", "--results", str(tmp_path / "broken.json")])


def test_compare_pairs_recipes_on_the_same_episodes(data, tmp_path, capsys):
    """`compare`: agents unmerged on the same episodes, each paired with the first (itself again: exactly 0)."""
    paths = []
    for seed in (0, 1):
        agent = train.new_agent(presets.MODELS["smoke"], data, presets.PROMPT_TOKENS["smoke"], seed=seed)
        paths.append(str(tmp_path / f"agent{seed}"))
        agent.save(paths[-1])
    args = ["compare", "--suites", TASK.suite, "--tasks", "1", "--episodes", "2", "--max-steps", "10", "--repeats", "1",
            "--out", str(tmp_path / "res"), "--stem", "recipes"]
    with pytest.raises(SystemExit, match="one distinct name per agent"):
        vla.main(args + ["--agents", *paths, "--names", "a"])
    with pytest.raises(SystemExit, match="--agents: .*nowhere is not an agent directory"):
        vla.main(args + ["--agents", paths[0], str(tmp_path / "nowhere")])
    assert vla.main(args + ["--agents", paths[0], *paths, "--names", "first", "again", "other"]) == 0
    record = results.ClosedLoopResults.read(tmp_path / "res" / "recipes.json")
    assert [(r.name, r.trained) for r in record.rows] == [("first", paths[0]), ("again", paths[0]),
                                                         ("other", paths[1])]
    assert record.agents == (paths[0], *paths) and all(r.tasks[TASK.name].episodes == 2 for r in record.rows)
    md = (tmp_path / "res" / "recipes.md").read_text()
    assert tables.recipe_table(record) in md and "vs first, paired (95% CI)" in md
    assert "| again | " in md and "+0.0 (+0.0 to +0.0) |" in md.split("| again | ")[1].split("\n")[0]
    assert not (tmp_path / "res" / "recipes.progress.json").exists()


def test_tuner_table_gives_each_schedule_its_speed_up_over_the_baseline():
    def row(name, steps, tokens, ms, successes):
        base = results.Row(name=name, trained="no merging", resolution=128, tokens_per_camera=tokens, schedule={},
                           gflops=1.0, latency_ms=ms, loop_ms_per_call=ms, calls=1, seconds=1.0, clipped_share=0.0,
                           invalid_actions=0, tasks={}, suites={"all": results.Summary.of(successes, 10)})
        return results.TunerRow.extend(base, steps=steps, encoder_flops=1 - 0.1 * len(steps),
                                       fidelity=1 - 0.01 * len(steps), action_error=0.1 * len(steps))

    rows = [row("baseline", (), 256, 40.0, 5), row("tuned", ((0, 100), (2, 20)), 136, 20.0, 2)]
    assert rows[1].success.ci95 == stats.wilson(2, 10)
    lines = tables.tuner_table(rows).splitlines()
    assert len(lines) == 4 and lines[2].startswith("| baseline | - | 256 | 1.00 | 1.000 | 0.000 | 5/10, 50.0% (")
    assert lines[3] == "| tuned | 0: 100, 2: 20 | 136 | 0.80 | 0.980 | 0.200 | 2/10, 20.0% (6%-51%) | 20.0 | 2.00x |"
    with pytest.raises(ValueError, match="need a 'baseline' row"):
        tables.tuner_table(rows[1:])


def test_a_killed_evaluation_resumes_from_its_progress_file(data, tmp_path, monkeypatch):
    agent, progress = _fresh(data), tmp_path / "vla.progress.json"
    entries = [closed_loop.Entry("x", agent, "no merging")]
    rows = closed_loop.evaluate(entries, [TASK], 2, 5, 1, max_steps=12, progress=False, resume=progress)
    assert list(json.loads(progress.read_text())["done"]) == [f"x@{RES}|{TASK.name}"]
    done = rows[0].tasks[TASK.name]
    assert len(done.outcomes) == 2 and sum(done.outcomes) == done.successes  # each episode's, in seed order
    assert len(done.ends) == 2 and set(done.ends) <= set(results.ENDS)  # and how it ended ('success' where it did)

    def no_episodes(*args, **kwargs):
        raise AssertionError("a run the progress file holds was run again")

    monkeypatch.setattr(closed_loop, "run_episodes", no_episodes)
    again = closed_loop.evaluate(entries, [TASK], 2, 5, 1, max_steps=12, progress=False, resume=progress)
    untimed = [dataclasses.replace(r, latency_ms=0.0) for r in rows]  # only the latency is timed anew
    assert [dataclasses.replace(r, latency_ms=0.0) for r in again] == untimed
    with pytest.raises(ValueError, match=r"progress of another job \(it differs in \['episodes'\]\)"):
        closed_loop.evaluate(entries, [TASK], 1, 5, 1, max_steps=12, progress=False, resume=progress)
    other = dataclasses.replace(agent, params=jax.tree.map(lambda x: x + 1, agent.params))  # other weights
    with pytest.raises(ValueError, match=r"it differs in \['entries'\]"):
        closed_loop.evaluate([closed_loop.Entry("x", other, "no merging")], [TASK], 2, 5, 1, max_steps=12,
                             progress=False, resume=progress)


def test_evaluation_is_independent_of_batch_companions(data, tmp_path):
    agent = _fresh(data)
    env = Env(TASK)
    with Renderer(env.mj_model, RES) as renderer:
        seeds = closed_loop.split_seeds("validation", 2)
        both = closed_loop.run_episodes(agent, env, renderer, seeds, replan=5, max_steps=23)
        alone = closed_loop.run_episodes(agent, env, renderer, seeds[1:], replan=5, max_steps=23)
        with pytest.raises(ValueError, match="replan must be in \\[1, 10\\]"):
            closed_loop.run_episodes(agent, env, renderer, seeds, replan=11)
        with pytest.raises(ValueError, match="max_steps must be in \\[1, 220\\]"):
            closed_loop.run_episodes(agent, env, renderer, seeds, replan=5, max_steps=221)
    old = agent_lib.load_agent(ROOT / "agents" / "base32")  # word-level: made before the SentencePiece tokenizer
    unread = next(t for t in scenes.covered_tasks() if old.tokenizer.unknown_words(t.language))
    with pytest.raises(ValueError, match=f"vocabulary lacks words of 1 of the 2 tasks' instructions: .*{unread.name}"):
        closed_loop.evaluate([closed_loop.Entry("x", old, "no merging")], [TASK, unread], 1, 5, 1)
    assert both["calls"] == 5 and (both["length"] == 23).all()  # cut at 23 steps: the last call executes 3
    assert both["length"][1] == alone["length"][0] and both["success"][1] == alone["success"][0]
    # the same episode sees the same frames and noise whatever its companions: it ends in the same state
    np.testing.assert_allclose(both["robot_state"][1], alone["robot_state"][0], atol=1e-5)


def test_probe_scores_each_schedule_and_its_two_sides(tmp_path, capsys):
    vla.main(["probe", "--agent", str(ROOT / "agents" / "base32"), "--tasks", "1", "--episodes", "2",
              "--methods", "st-merge", "--keeps", "0.5", "--out", str(tmp_path), "--stem", "p"])
    result = json.loads((tmp_path / "p.json").read_text())
    (row,) = result["rows"]
    assert row["name"] == "st-merge 50%" and row["tokens_per_camera"] == 8 and result["examples"] == 2
    assert set(row["rms"]) == {"merged", "unmerged", "averaged", "pooled", "size_bias", "anchor_positions",
                               "centroid_positions", "sorted_positions"} and result["baseline_rms"] > 0.1
    assert all(0 < v < 2 for v in row["rms"].values())
    assert row["gflops"]["merged"] < result["baseline_gflops"] < row["gflops"]["pooled"]
    assert "| st-merge 50% | 8 |" in (tmp_path / "p.md").read_text()
    # the layer grid: the same schedule in deeper layers, one row per first layer
    vla.main(["probe", "--agent", str(ROOT / "agents" / "base32"), "--tasks", "1", "--episodes", "2",
              "--methods", "st-merge", "--keeps", "0.5", "--layers", "0", "2", "--variants", "merged",
              "--out", str(tmp_path), "--stem", "g"])
    rows = json.loads((tmp_path / "g.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["st-merge 50% @0-1", "st-merge 50% @2-3"]
    assert set(rows[0]["rms"]) == {"merged"} and rows[0]["method_gflops"] == row["gflops"]["merged"]
    assert rows[0]["rms"]["merged"] == pytest.approx(row["rms"]["merged"], rel=1e-5)
    assert rows[1]["method_gflops"] > rows[0]["method_gflops"]  # merging later saves less
    with pytest.raises(SystemExit, match="--layers: merging in 2 layers from 3 needs more than the agent's 4"):
        vla.main(["probe", "--agent", str(ROOT / "agents" / "base32"), "--layers", "3"])
    with pytest.raises(SystemExit, match="--keeps / --layers: keep=0.1 is out of reach for ToMe's split"):
        vla.main(["probe", "--agent", str(ROOT / "agents" / "base32"), "--methods", "tome", "--keeps", "0.1",
                  "--layers", "2"])


def test_bad_command_lines_exit_with_a_message(data, tmp_path, capsys):
    for argv, message in [
        (["train", "--data", str(tmp_path), "--out", str(tmp_path / "r")], "--data: "),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--method", "tome"], "go together"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--init", str(tmp_path)], "not an agent"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--init", str(tmp_path), "--model", "cpu"],
         "with --init they are the initial agent's"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--init", str(tmp_path), "--state-tokens"],
         "with --init they are the initial agent's"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--shift", "0.5"],
         "--shift must be in \\[0, 0.5\\), got 0.5"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--noise-samples", "0"],
         "argument --noise-samples: must be an integer >= 1, got '0'"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--devices", "3"],
         "--devices 3: there are 1 device\\(s\\) \\(1 process\\(es\\)\\)"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--processes", "2"],
         "--coordinator, --processes and --process-id go together"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--coordinator", "nohost",
          "--processes", "2", "--process-id", "0"], "coordinator must be 'host:port', got 'nohost'"),
        (["train", "--data", str(data.root), "--out", str(tmp_path / "r"), "--coordinator", "h:1",
          "--processes", "2", "--process-id", "2"], "process_id in \\[0, processes\\); got 2, 2"),
        (["evaluate", "--agents", str(tmp_path)], "--agents .* is not an agent directory"),
        (["evaluate", "--agents", str(ROOT / "agents" / "base32"), "--episodes", "3", "--devices", "2"],
         "--devices 2: there are 1 device"),
        (["client", "--agent", str(tmp_path)], "--agent .* is not an agent directory"),
        (["probe", "--agent", str(tmp_path)], "--agent .* is not an agent directory"),
        (["keys", "--agents", str(ROOT / "agents" / "base32"), str(tmp_path)], "--agents .* is not an agent directory"),
        (["keys", "--agents", str(ROOT / "agents" / "base32"), "--episodes", "0"],
         "argument --episodes: must be an integer >= 1, got '0'"),
        (["probe", "--agent", str(tmp_path), "--keeps", "0"], "argument --keeps: must be a share of tokens kept"),
        (["probe", "--agent", str(tmp_path), "--variants", "centre"], "argument --variants: invalid choice: 'centre'"),
        (["client", "--agent", str(tmp_path), "--keep", "0.5"], "go together"),
        (["tables", "--results", str(tmp_path / "none.json")], "does not exist"),
    ]:
        with pytest.raises(SystemExit) as e:
            vla.main(argv)
        said = capsys.readouterr().err + (e.value.code if isinstance(e.value.code, str) else "")
        assert e.value.code != 0 and re.search(message, said), (argv, said)


def test_served_agent_through_openpi_client(data, tmp_path):
    pytest.importorskip("openpi_client")
    run = tmp_path / "base"
    train.train(_fresh(data), data, train.TrainConfig(steps=2, batch_size=2, warmup_steps=1), run, progress=False)
    assert vla.main(["client", "--agent", str(run / "agent"), "--episodes", "1", "--repeats", "2", "--max-steps",
                     "23", "--out", str(tmp_path / "res")]) == 0
    result = json.loads((tmp_path / "res" / "vla_client.json").read_text())
    (episode,) = result["episodes"]
    assert episode["length"] == 23 and len(episode["round_trip_ms"]) == 5  # 5 actions per call
    assert result["round_trip_ms"] >= result["server_infer_ms"] > 0 and result["in_process_ms"] > 0


def test_agent_policy_answers_openpi_requests_and_rejects_bad_ones(data):
    policy = agent_lib.AgentPolicy(_fresh(data))
    answer = policy.infer({**policy.example(), "prompt": TASK.language})
    assert answer["actions"].shape == (10, 7) and np.abs(answer["actions"]).max() <= 1
    with pytest.raises(ValueError, match="exactly the keys"):
        policy.infer({"observation/image": np.zeros((32, 32, 3), np.uint8)})
    with pytest.raises(ValueError, match="must be uint8 \\[1, 32, 32, 3\\]"):
        policy.infer({**policy.example(), "observation/image": np.zeros((224, 224, 3), np.uint8)})
    with pytest.raises(ValueError, match="'prompt' must be a str"):
        policy.infer({**policy.example(), "prompt": 3})


def test_fit_compiles_its_step_once_for_restored_params(tmp_path):
    # checkpoints.restore_params places leaves on a one-device mesh; the optimiser's counters are plain arrays
    config = train.TrainConfig(steps=3, batch_size=2, warmup_steps=1, checkpoint_every=3, log_every=1)
    mesh = jax.sharding.Mesh(jax.devices()[:1], ("x",))
    params = jax.device_put({"w": np.zeros(3, np.float32)}, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    trainer = train.Trainer(lambda p, x, rng: ((x @ p["w"] - 1.0) ** 2).mean(), config)
    batches = lambda start: iter([np.ones((2, 3), np.float32)] * (config.steps - start))
    train.fit(tmp_path, trainer, params, config, batches, progress=False)
    assert trainer.step._cache_size() == 1


def _row(name, outcomes, trained="no merging"):
    tasks = {f"task{i}": results.TaskResult("libero_spatial", sum(o), len(o), tuple(o)) for i, o in enumerate(outcomes)}
    return results.Row(name=name, trained=trained, resolution=64, tokens_per_camera=16, schedule={}, gflops=1.0,
                       latency_ms=10.0, loop_ms_per_call=10.0, calls=1, seconds=1.0, clipped_share=0.0,
                       invalid_actions=0, tasks=tasks, suites=results.summarise(tasks))


def test_paired_differences_are_episode_by_episode():
    base = _row("baseline", [(1, 1, 0, 1), (1, 0, 1, 1)])
    st = _row("st-merge 30%", [(1, 0, 0, 1), (1, 0, 1, 1)])  # one episode lost: -1 of 8
    tome = _row("tome 30%", [(0, 0, 0, 1), (0, 0, 1, 0)])
    mean, lo, hi = results.paired(st, base)
    assert mean == pytest.approx(-1 / 8) and lo < mean < hi
    d = np.array([1, 0, 0, 0, 1, 0, 0, 1])  # st - tome per episode
    assert results.paired(st, tome) == pytest.approx(stats.paired_difference(d, np.zeros(8)))
    older = dataclasses.replace(st, tasks={k: dataclasses.replace(v, outcomes=()) for k, v in st.tasks.items()})
    assert results.paired(older, base) is None  # a file from before the outcomes were kept
    assert results.paired(_row("x", [(1, 1, 0, 1)]), base) is None  # other tasks
    with pytest.raises(ValueError, match="outcomes must be 4 zeros and ones summing to 2"):
        results.TaskResult("libero_spatial", 2, 4, (1, 1, 1, 0))
    record = results.ClosedLoopResults(rows=(base, st, tome), suites=("libero_spatial",), tasks=("task0", "task1"),
                                       task_counts={"libero_spatial": 2}, episodes=4, max_steps=None, replan=5,
                                       horizon=10, repeats=3, num_steps=10, demo_seeds=50, agents=("a",),
                                       merge_trained=(), seconds=60.0,
                                       machine={"jax": "0", "backend": "cpu", "cpu": "x86_64", "date": "2026-12-21"})
    text = tables.tables(record)
    assert "| 64 | 16 | st-merge 30% | no merging | 62.5% | 62.5% (31%-86%) | -12.5 (-37.0 to +12.0) |" in text
    assert "| 64 | 30% | no merging | 62.5% (31%-86%) | 25.0% (7%-59%) | +37.5 (" in text
    assert results.ClosedLoopResults.from_dict(json.loads(json.dumps(record.to_dict()))) == record


def test_an_episode_ends_as_success_or_where_its_failure_stopped():
    success, lifted = np.array([1, 0, 0, 0, 0]), np.array([1, 1, 0, 0, 0])
    target, other = np.array([1, 1, 1, 0, 0]), np.array([0, 0, 0, 1, 0])
    assert closed_loop.episode_ends(success, lifted, target, other) == \
        ["success", "target lifted, not placed", "target moved, not lifted", "other object moved", "nothing moved"]
    assert closed_loop.episode_ends(success, None, None, other) == ["success"] + ["fixture not done"] * 4
    with pytest.raises(ValueError, match="ends must be one of"):  # a failed episode cannot end in success
        results.TaskResult("libero_spatial", 1, 2, (1, 0), ("success", "success"))
    row = _row("baseline", [(1, 0), (0, 0)])
    ends = {"task0": ("success", "nothing moved"), "task1": ("target lifted, not placed", "nothing moved")}
    row = dataclasses.replace(row, tasks={k: dataclasses.replace(v, ends=ends[k]) for k, v in row.tasks.items()})
    record = results.ClosedLoopResults(rows=(row,), suites=("libero_spatial",), tasks=("task0", "task1"),
                                       task_counts={"libero_spatial": 2}, episodes=2, max_steps=None, replan=5,
                                       horizon=10, repeats=3, num_steps=10, demo_seeds=50, agents=("a",),
                                       merge_trained=(), seconds=60.0,
                                       machine={"jax": "0", "backend": "cpu", "cpu": "x86_64", "date": "2026-12-25"})
    assert "| baseline | 64 | 25.0% | 25.0% | 0.0% | 0.0% | 50.0% | 0.0% |" in tables.ends_table(record)
    assert results.ClosedLoopResults.from_dict(json.loads(json.dumps(record.to_dict()))) == record
    older = dataclasses.replace(record, rows=(_row("baseline", [(1, 0), (0, 0)]),))  # kept no ends
    assert tables.ends_table(older) == ""


def test_evaluate_entries_cover_every_keep_layer_and_variant(data):
    agent = train.new_agent(presets.MODELS["cpu"], data, presets.PROMPT_TOKENS["cpu"], seed=0)  # 4 SigLIP layers
    todo = vla.entries([agent], [[0.5, 0.3]], ["tome", "st-merge"], True, [], starts=[0, 1], raster_output=True)
    names = [e.name for e in todo]
    assert names[0] == "baseline" and len(names) == 21
    for keep, at in (("50%", names[1:11]), ("30%", names[11:21])):
        assert at[:8] == [f"{m} {keep}{w}{v}" for w in ("", " @1-2") for m in ("tome", "st-merge")
                          for v in ("", " in raster order")]
        assert re.fullmatch(r"tome own r=\d+", at[8]) and at[9] == f"+queues {keep}"
    later = next(e for e in todo if e.name == "st-merge 30% @1-2").agent.policy.config.schedule
    assert [s.layer for s in later.steps] == [1, 2]
    ordered = next(e for e in todo if e.name == "st-merge 30% in raster order").agent.policy.config.schedule
    assert ordered.raster_output and ordered.steps == next(e for e in todo if e.name == "st-merge 30%").agent.policy.config.schedule.steps


def test_rows_say_how_the_weights_were_trained(tmp_path, data):
    run = tmp_path / "run"
    (run / "agent").mkdir(parents=True)
    (run / "snapshots" / "0001000").mkdir(parents=True)
    assert train.weights_label(run / "agent") == "no merging"  # no run recorded
    (run / "run.json").write_text(json.dumps({"train": {}, "random_schedules": [{"steps": []}]}))
    assert train.weights_label(run / "agent") == train.weights_label(run / "snapshots" / "0001000") == "every budget"
    shipped = ROOT / "agents"
    assert train.weights_label(shipped / "every32") == "every budget"
    assert train.weights_label(shipped / "base30_state") == "no merging"
    agent = _fresh(data)
    todo = vla.entries([agent], [[0.5]], ["tome", "st-merge"], False, [], weights=["every budget"])
    assert len(todo) == 4 and {e.trained for e in todo} == {"every budget"}


def test_spearman_and_the_probe_against_the_closed_loop(tmp_path):
    assert stats.ranks(np.array([3.0, 1.0, 3.0, 2.0])).tolist() == [3.5, 1.0, 3.5, 2.0]
    rho, p = stats.spearman([1, 2, 3, 4], [10, 20, 30, 40])
    assert rho == pytest.approx(1.0) and p == pytest.approx(1 / 24)  # only the identity ordering does as well
    assert stats.spearman([1, 2, 3, 4], [40, 30, 20, 10])[0] == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="same length >= 3"):
        stats.spearman([1, 2], [1, 2])
    offline = {"rows": [{"name": f"{m} @0-1", "rms": {"merged": v}} for m, v in
                        (("tome 30%", 0.3), ("st-merge 30%", 0.1), ("st-merge 10%", 0.2), ("tome 10%", 0.5))]}
    rows = [_row("baseline", [(1, 1, 1, 1)]), _row("st-merge 30%", [(1, 1, 1, 0)]), _row("tome 30%", [(1, 0, 0, 0)]),
            _row("st-merge 10%", [(1, 1, 0, 0)]), _row("tome 10%", [(0, 0, 0, 0)]), _row("tome own r=3", [(0, 0, 0, 0)])]
    result = probe.agreement(offline, rows)
    assert [r["name"] for r in result["rows"]] == ["st-merge 30%", "tome 30%", "st-merge 10%", "tome 10%"]
    assert result["spearman"] == pytest.approx(1.0)  # the smaller the change, the more successes
    assert "| st-merge 30% | 0.100 | 3/4 (75.0%) |" in probe.agreement_table(result)
    with pytest.raises(ValueError, match=r"need at least 3 schedules .* matched \['st-merge 30%', 'tome 30%'\]"):
        probe.agreement(offline, rows[:3])
    probe_file = tmp_path / "probe.json"
    probe_file.write_text(json.dumps({"rows": "x"}))
    with pytest.raises(SystemExit, match="is not a probe results file"):
        vla.main(["rank", "--probe", str(probe_file), "--results", str(ROOT / "docs/results/vla128.json")])
    both = ["rank", "--probe", str(ROOT / "docs/results/probe128.json"), "--results",
            str(ROOT / "docs/results/vla64.json"), str(ROOT / "docs/results/vla128.json"), "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match=r"--resolution: the results hold rows at \[64, 128\] px; say which"):
        vla.main(both)
    with pytest.raises(SystemExit, match=r"--resolution 32: the results have rows at \[64, 128\] px only"):
        vla.main([*both, "--resolution", "32"])
    with pytest.raises(SystemExit, match=r"rank: need at least 3 schedules"):  # ft128's files share two
        vla.main([*both, "--resolution", "128"])


def test_the_key_objective_adds_its_weighted_loss_and_is_refused_without_segments(data, tmp_path):
    segmented = _write_dataset(tmp_path / "seg", segments_patch=8)
    agent = _fresh(segmented)
    batch = next(segmented.batches(4, agent.horizon, seed=1))
    plain, with_keys = train.AgentLoss(agent, CONFIG), train.AgentLoss(agent, CONFIG, key_objective=0.5)
    inputs = with_keys.inputs(batch)
    assert inputs[3].shape == (4, 2, (RES // 8) ** 2)  # both cameras' patches
    rng = jax.random.key(3)
    keys = agent.policy.image_keys(agent.params, inputs[0])
    views = inputs[3].reshape((-1,) + inputs[3].shape[2:])
    grouping = np.mean([key_objective.grouping_loss(keys[i].reshape((-1,) + keys[i].shape[2:]), views)
                        for i in presets.MERGE_LAYERS])
    assert float(with_keys(agent.params, inputs, rng)) == pytest.approx(
        float(plain(agent.params, inputs[:3], rng)) + 0.5 * grouping, rel=1e-5)
    config = dataclasses.replace(CONFIG, steps=2)
    train.train(agent, segmented, config, tmp_path / "run", progress=False, key_objective=0.5)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["key_objective"] == 0.5
    assert "key_objective" not in train.describe(agent, config, segmented, None)  # older runs resume unchanged
    with pytest.raises(ValueError, match="has no segments"):
        train.train(_fresh(data), data, config, tmp_path / "x", progress=False, key_objective=0.5)
    with pytest.raises(SystemExit, match=r"stmerge-vla train: the key objective needs what each 8-px patch shows"):
        vla.main(["train", "--smoke", "--data", str(data.root), "--out", str(tmp_path / "y"), "--key-objective", "0.1"])
    with pytest.raises(ValueError, match="key_objective must be a weight >= 0"):
        train.AgentLoss(agent, CONFIG, key_objective=-1.0)
