"""Markdown tables: closed-loop results (LIBERO-style success with latency, the ablation, per task, the tuner's,
through openpi's client) and the video QA ablation."""

from __future__ import annotations

import re

from stmerge_eval.presets import MERGE_LAYERS
from stmerge_eval.report.results import ENDS, MOVED_M, ClosedLoopResults, Summary, TunerRow, VideoResults, paired
from stmerge_eval.report.timing import describe_machine
from stmerge_jax.models import pi05


def describe_schedule(config: pi05.Pi05Config) -> str:
    """"st-merge 10%"-style name of a config's schedule: ST-Merge has a prior, ToMe splits the sequence, its
    lattice form alternates along rows only, the ablation's "+queues" partitions without a prior; the share is
    of each camera's tokens."""
    steps = config.schedule.steps
    if not steps:
        return "no merging"
    first = steps[0].config
    method = ("st-merge" if first.sigma is not None else "tome" if first.bipartite else
              "tome-lattice" if first.stride[1] == 1 else "+queues")
    return f"{method} {config.tokens_per_camera / (config.grid[1] * config.grid[2]):.0%}"


STAGES = (("baseline", "baseline"), ("tome", "ToMe only"), ("+queues", "+ queue partitioning"),
          ("st-merge", "+ spatio-temporal prior"))


def _pct(summary: Summary) -> str:
    lo, hi = summary.ci95
    return f"{summary.rate:.1%} ({lo:.0%}-{hi:.0%})"


def _points(difference: tuple[float, float, float] | None) -> str:
    """A paired difference of success rates in points, or "-" where the episodes' outcomes are not known."""
    if difference is None:
        return "-"
    mean, lo, hi = (100 * v for v in difference)
    return f"{mean:+.1f} ({lo:+.1f} to {hi:+.1f})"


def tables(result: ClosedLoopResults) -> str:
    """The markdown tables of a results record: LIBERO-style success and latency, the ablation."""
    rows, suites = result.rows, result.suites
    base = {r.resolution: r for r in rows if r.name == "baseline"}
    lines = ["| px | tokens/camera | method | weights | " + " | ".join(suites) + " | average (95% CI) | vs baseline, "
             "paired (95% CI) | ms/call | speed-up | FLOPs |", "|---|---|---|---|" + "---|" * len(suites) + "---|---|---|---|---|"]
    for r in rows:
        b = base.get(r.resolution, r)
        cells = [f"{r.suites[s].rate:.1%}" if s in r.suites else "-" for s in suites]
        lines.append(f"| {r.resolution} | {r.tokens_per_camera} | {r.name} | {r.trained} | " + " | ".join(cells)
                     + f" | {_pct(r.success)} | {'-' if r is b else _points(paired(r, b))} | {r.latency_ms:.1f} | "
                     f"{b.latency_ms / r.latency_ms:.2f}x | {r.gflops / b.gflops:.2f} |")
    pairs = [(r, o) for r in rows for o in rows if r.resolution == o.resolution and r.trained == o.trained
             and re.fullmatch(r"st-merge \d+%", r.name) and o.name == "tome " + r.name.split(" ")[1]]
    if pairs:
        lines += ["", "ST-Merge against ToMe as published at the same tokens, episode by episode:", "",
                  "| px | keep | weights | ST-Merge | ToMe | ST-Merge - ToMe, paired (95% CI) |", "|---|---|---|---|---|---|"]
        for r, o in pairs:
            lines.append(f"| {r.resolution} | {r.name.split(' ')[1]} | {r.trained} | {_pct(r.success)} | "
                         f"{_pct(o.success)} | {_points(paired(r, o))} |")
    top = max(base) if base else None
    keeps = [r.name.split(" ")[1] for r in rows if r.resolution == top and re.fullmatch(r"\+queues \d+%", r.name)]
    named = {r.name: r for r in rows if r.resolution == top}
    for keep in keeps:  # the stages' rows are "<method> <keep>%" (not ToMe's own schedule or other variants)
        stages = [(named[name], label) for key, label in STAGES
                  if (name := "baseline" if key == "baseline" else f"{key} {keep}") in named]
        b = base[top]
        lines += ["", f"Ablation at {top} px, keeping {keep} (weights trained without merging):", "",
                  "| stage | tokens/camera | average success (95% CI) | vs the stage before, paired (95% CI) | ms/call "
                  "| speed-up |", "|---|---|---|---|---|---|"]
        for i, (r, label) in enumerate(stages):
            before = "-" if i == 0 else _points(paired(r, stages[i - 1][0]))
            lines.append(f"| {label} | {r.tokens_per_camera} | {_pct(r.success)} | {before} | {r.latency_ms:.1f} | "
                         f"{b.latency_ms / r.latency_ms:.2f}x |")
        lines.append("| + positional correction | - | same as above: SigLIP has learned absolute position embeddings, "
                     "no RoPE to correct | | | |")
    m = result.machine
    limit = f"at most {result.max_steps} steps each" if result.max_steps else "LIBERO's step limits"
    lines += ["", f"{result.episodes} episodes per task ({limit}; {len(result.tasks)} tasks: "
              f"{', '.join(f'{n} {s}' for s, n in result.task_counts.items())}), {result.split} "
              f"seeds from {result.first_seed} (the demonstrations use 0-{result.demo_seeds - 1}); {result.replan} of "
              f"{result.horizon} predicted actions executed per call; ms/call: median of {result.repeats} "
              f"batch-1 calls ({result.num_steps} flow steps) after compiling, the policies called in turn; paired: "
              "the mean of the episodes' success differences, same seeds and policy noise (\"-\": a file without "
              "the episodes' outcomes); "
              "FLOPs: the analytic model, relative to the baseline at the same resolution; merges in SigLIP layers "
              f"{list(MERGE_LAYERS)}. "
              f"Evaluation took {result.seconds / 60:.0f} min; jax {m['jax']} on {m['backend']} ({describe_machine(m)}), "
              f"{m['date']}."]
    return "\n".join(lines) + "\n"


def curve_table(result: dict) -> str:
    """A learning curve's markdown table (`stmerge-vla curve`'s result): per snapshot the success of each suite and
    over all of them (95% CI), as LIBERO papers report a policy, and the training loss: the mean of the logged losses
    of the `loss_window` steps up to it (files from before the window: the last logged loss)."""
    suites = [s for s in result["suites"] if any(s in p["suites"] for p in result["points"])]  # those with tasks
    lines = ["| step | " + " | ".join(suites) + " | average (95% CI) | training loss |",
             "|---|" + "---|" * len(suites) + "---|---|"]
    for p in result["points"]:
        cells = [f"{p['suites'][s]['rate']:.1%}" if s in p["suites"] else "-" for s in suites]
        lo, hi = p["ci95"]
        loss = "-" if p["loss"] is None else f"{p['loss']:.4f}"
        lines.append(f"| {p['step']} | " + " | ".join(cells) + f" | {p['rate']:.1%} ({lo:.0%}-{hi:.0%}) | {loss} |")
    window = {p.get("loss_window") for p in result["points"]} - {None}
    loss_note = (f"; training loss: the mean of those logged over the {' / '.join(map(str, sorted(window)))} steps "
                 "up to the snapshot" if window else "; training loss: the one logged last before the snapshot")
    return "\n".join(lines) + (f"\n\nUnmerged, {result['episodes']} episodes per task ({len(result['tasks'])} tasks), "
                               f"{result['split']} seeds from {result['first_seed']}; average: over all episodes"
                               f"{loss_note}.\n")


def recipe_table(result: ClosedLoopResults) -> str:
    """Training recipes side by side (`stmerge-vla compare`): each agent's success per suite and over all of them
    (95% CI), and its paired difference to the first agent on the same episodes."""
    rows, suites = result.rows, result.suites
    first = rows[0]
    lines = ["| agent | weights | px | " + " | ".join(suites) + f" | average (95% CI) | vs {first.name}, paired "
             "(95% CI) |", "|---|---|---|" + "---|" * len(suites) + "---|---|"]
    for r in rows:
        cells = [f"{r.suites[s].rate:.1%}" if s in r.suites else "-" for s in suites]
        lines.append(f"| {r.name} | `{r.trained}` | {r.resolution} | " + " | ".join(cells) + f" | {_pct(r.success)} | "
                     + ("-" if r is first else _points(paired(r, first))) + " |")
    return "\n".join(lines) + (f"\n\nUnmerged, {result.episodes} episodes per task ({len(result.tasks)} tasks: "
                               f"{', '.join(f'{n} {s}' for s, n in result.task_counts.items())}), {result.split} "
                               f"seeds from {result.first_seed}, the same seeds and policy noise for every agent; "
                               f"{result.replan} of {result.horizon} predicted actions executed per call; paired: the "
                               "mean of the episodes' success differences. "
                               f"Took {result.seconds / 60:.0f} min on {describe_machine(result.machine)}.\n")


def tuner_table(rows: list[TunerRow]) -> str:
    """The tuner's closed-loop comparison (notebook 3's results file): each schedule's merges, cost, calibration
    scores, success and latency, the speed-up over its "baseline" row."""
    base = next((r for r in rows if r.name == "baseline"), None)
    if base is None:
        raise ValueError(f"the rows need a 'baseline' row to give speed-ups, got {[r.name for r in rows]}")
    lines = ["| schedule | merges (layer: tokens removed) | tokens/camera | encoder FLOPs | fidelity | action change "
             "| success (95% CI) | ms/call | speed-up |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r.success
        merges = ", ".join(f"{layer}: {removed}" for layer, removed in r.steps) or "-"
        lines.append(f"| {r.name} | {merges} | {r.tokens_per_camera} | {r.encoder_flops:.2f} | "
                     f"{r.fidelity:.3f} | {r.action_error:.3f} | {s.successes}/{s.episodes}, {_pct(s)} | "
                     f"{r.latency_ms:.1f} | {base.latency_ms / r.latency_ms:.2f}x |")
    return "\n".join(lines) + "\n"


def ends_table(result: ClosedLoopResults) -> str:
    """How each evaluated policy's episodes ended (`results.ENDS`: where the failures stopped), as shares of all its
    episodes; "" where no row kept them (files from before they were)."""
    kept = [r for r in result.rows if all(t.ends for t in r.tasks.values()) and r.tasks]
    if not kept:
        return ""
    lines = ["| policy | px | " + " | ".join(ENDS) + " |", "|---|---|" + "---|" * len(ENDS)]
    for r in kept:
        ends = [e for t in r.tasks.values() for e in t.ends]
        lines.append(f"| {r.name} | {r.resolution} | " + " | ".join(f"{ends.count(k) / len(ends):.1%}" for k in ENDS)
                     + " |")
    return "\n".join(lines) + (f"\n\nLifted / moved: {MOVED_M * 100:.0f} cm above / away from its starting place at "
                               "some step; target: an object the goal's On / In predicates place; fixture not done: a "
                               "goal of moving a fixture's part only (a drawer, a knob), not reached.\n")


def task_table(result: ClosedLoopResults) -> str:
    """Success per task and evaluated policy."""
    rows = result.rows
    lines = ["| task | " + " | ".join(f"{r.name} @{r.resolution}" for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for name in result.tasks:
        lines.append(f"| {name} | " + " | ".join(f"{r.tasks[name].successes}/{r.tasks[name].episodes}" for r in rows)
                     + " |")
    return "\n".join(lines) + "\n"


def client_table(result: dict) -> str:
    """The served agent's success and latencies through openpi's client (`stmerge-vla client`)."""
    cut = f"episodes cut at {result['max_steps']} steps, " if result["max_steps"] else ""
    return ("| policy | px | episodes | success | in-process ms/call | server infer ms | client round trip ms |\n"
            "|---|---|---|---|---|---|---|\n"
            f"| {result['schedule']} | {result['resolution']} | {result['count']} | "
            f"{result['successes']}/{result['count']} | {result['in_process_ms']:.1f} | {result['server_infer_ms']:.1f} | "
            f"{result['round_trip_ms']:.1f} |\n\n"
            f"openpi-client's `WebsocketClientPolicy` against `openpi_patch.serve` on localhost, batch 1, {cut}"
            f"{result['replan']} actions executed per call; medians over {result['calls']} calls (each connection's "
            f"first left out); in-process: median of {result['repeats']} calls of the same agent. Took "
            f"{result['seconds']:.0f} s.\n")


def video_table(result: VideoResults) -> str:
    """The ablation and comparison table (markdown), shaped like the paper's."""
    keys = result.questions
    head = ("| method | visual tokens | GFLOPs | ms/clip | speed-up | accuracy (95% CI) | vs baseline (95% CI) | "
            "fidelity | " + " | ".join(keys) + " |")
    lines = [head, "|" + "---|" * (8 + len(keys))]
    depth = result.model["encoder"]["depth"]
    for r in result.rows:
        d, lo, hi = r.difference
        diff = "-" if r.name == "baseline" else f"{100 * d:+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f})"
        fidelity = r.fidelity[f"block{depth - 1:02d}"]
        lines.append(f"| {r.name} | {r.visual_tokens} | {r.gflops:.2f} | {r.ms:.1f} | {r.speedup:.2f}x | "
                     f"{100 * r.accuracy:.1f}% ({100 * r.ci[0]:.0f}-{100 * r.ci[1]:.0f}%) | {diff} | "
                     f"{fidelity:.3f} | " + " | ".join(f"{100 * r.per_question[k]:.0f}%" for k in keys) + " |")
    m = result.majority
    lines.append(f"| always the commonest answer | - | - | - | - | {100 * m['accuracy']:.1f}% | - | - | "
                 + " | ".join(f"{100 * m['per_question'][k]:.0f}%" for k in keys) + " |")
    model, machine = result.model, result.machine
    clips = ("held-out clips" if result.split == "test" else
             f"{result.split} clips (demonstration seeds neither trained on nor tested)")
    note = (f"\n{result.clips} {clips} x {len(keys)} questions ({model['frames']} frames at "
            f"{model['resolution']} px; demonstration seeds never trained on); merging in encoder layer(s) "
            f"{list(result.layers)} keeps {round(100 * result.keep)}% of the visual tokens, switched on at "
            f"evaluation of a model {result.trained}; ST-Merge's settings (sigma {result.sigma}, sigma_t "
            f"{result.sigma_t}, stride {tuple(result.stride)}, layers, keep): {result.settings}; GFLOPs: XLA's count of the compiled batch-1 call (encoder "
            "and answer decoder); ms/clip: median of "
            f"{result.repeats} batch-1 calls, the rows called in turn; vs baseline: paired difference on the same "
            "questions; fidelity: mean cosine similarity of the encoder's last layer to the baseline's (unmerged "
            "onto the grid); what each row does: its `what` in the results file. Evaluation took "
            f"{result.seconds / 60:.0f} min; jax {machine['jax']} on "
            f"{machine['backend']} ({describe_machine(machine)}), {machine['date']}.\n")
    return "\n".join(lines) + "\n" + note
