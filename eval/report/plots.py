"""Pictures: merge maps (which patches ended up in which token), training curves, success against latency.

Each plotting function returns its matplotlib Figure (a notebook shows it) and, given a `path`,
also writes it there and closes it (scripts and the README's pictures).
"""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure

from stmerge_eval.report.results import Row


def _finish(fig: Figure, path, title: str | None, ax=None) -> Figure:
    """The title (over `ax`, or over the whole figure), a tight layout, and the file if a path is given
    (then the figure is closed)."""
    if title and ax is not None:
        ax.set_title(title, fontsize=10)
    elif title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93) if title and ax is None else None)
    if path is not None:
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def group_borders(groups: np.ndarray) -> np.ndarray:
    """bool (H, W): pixels whose right or lower neighbour belongs to another group."""
    border = np.zeros(groups.shape, bool)
    border[:, :-1] |= groups[:, :-1] != groups[:, 1:]
    border[:-1, :] |= groups[:-1, :] != groups[1:, :]
    return border


def merge_map(image: np.ndarray, groups: np.ndarray, patch: int) -> np.ndarray:
    """The image as the merged tokens see it: each group filled with its mean colour, borders dark.

    Args:
      image: float (H*patch, W*patch, 3) in [0, 1].
      groups: int (H, W) token index of every patch (one frame of a source map).
      patch: patch size in pixels.
    Returns:
      float (H*patch, W*patch, 3).
    """
    rows, cols = groups.shape
    if image.shape[:2] != (rows * patch, cols * patch):
        raise ValueError(f"image {image.shape[:2]} does not match {rows}x{cols} patches of {patch} px")
    pixels = np.kron(groups, np.ones((patch, patch), groups.dtype))
    flat = pixels.ravel()
    sums = np.zeros((flat.max() + 1, 3))
    np.add.at(sums, flat, image.reshape(-1, 3))
    out = (sums / np.maximum(np.bincount(flat, minlength=len(sums)), 1)[:, None])[pixels]
    out[group_borders(pixels)] = 0.1
    return out


def panels(items: list[tuple[str, np.ndarray]], path=None, title: str | None = None, columns: int | None = None,
           size: float = 3.2) -> Figure:
    """Images in a grid (one row unless `columns` is given), each with its caption; float images
    in [0, 1] or uint8."""
    if not items:
        raise ValueError("panels needs at least one (caption, image)")
    columns = columns or len(items)
    rows = -(-len(items) // columns)
    aspect = items[0][1].shape[0] / items[0][1].shape[1]
    fig, axes = plt.subplots(rows, columns, figsize=(size * columns, (size * aspect + 0.9) * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (caption, img) in zip(axes.ravel(), items):
        ax.imshow(img if img.dtype == np.uint8 else np.clip(img, 0, 1), interpolation="nearest")
        ax.set_title(caption, fontsize=9)
    return _finish(fig, path, title)


def _twin_legend(ax, twin, loc: str) -> None:
    """One legend inside the axes for the lines of both y axes (a figure legend overlaps the right axis' label)."""
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    twin.legend(handles, [h.get_label() for h in handles], fontsize=8, loc=loc)


def training_curve(rows: list[dict], path=None, title: str | None = None) -> Figure:
    """Loss (log scale) and learning rate against the step, from training's metrics rows."""
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.plot(steps, [r["loss"] for r in rows], color="tab:blue", lw=1.2, label="training loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    lr = ax.twinx()
    lr.plot(steps, [r["lr"] for r in rows], color="tab:gray", lw=0.8, ls="--", label="learning rate")
    lr.set_ylabel("learning rate")
    _twin_legend(ax, lr, "upper right")  # the loss falls and the rate decays away from that corner
    return _finish(fig, path, title, ax)


def learning_curve(points: list[dict], path=None, title: str | None = None) -> Figure:
    """Closed-loop success (95% interval) of a run's snapshots against the training step, and the training
    loss logged at each of them (`stmerge-vla curve`'s points: step, rate, ci95, loss)."""
    steps = [p["step"] for p in points]
    rate = np.array([100 * p["rate"] for p in points])
    lo, hi = (np.array([100 * p["ci95"][i] for p in points]) for i in (0, 1))
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ax.errorbar(steps, rate, yerr=[rate - lo, hi - rate], fmt="o-", color="tab:green", capsize=3,
                label="success (95% CI)")
    ax.set_xlabel("training step")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(0, 100)
    loss = ax.twinx()
    loss.plot(steps, [p["loss"] for p in points], "s--", color="tab:blue", ms=4, lw=1, label="training loss")
    loss.set_yscale("log")
    loss.set_ylabel("training loss")
    _twin_legend(ax, loss, "upper center")  # success rises from the left, the loss falls to the right
    return _finish(fig, path, title, ax)


def success_latency(rows: list[Row], path=None, title: str | None = None) -> Figure:
    """Average closed-loop success (with its 95% interval) against batch-1 latency, one point per
    evaluated policy: colour by resolution, marker by method (rows of `stmerge-vla evaluate`)."""
    resolutions = sorted({r.resolution for r in rows})
    colours = dict(zip(resolutions, plt.cm.viridis(np.linspace(0.1, 0.8, len(resolutions)))))
    markers = {"baseline": "o", "tome": "s", "st-merge": "*", "+queues": "D"}
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for r in rows:
        s = r.success
        lo, hi = s.ci95
        method = r.name.split(" ")[0]
        ax.errorbar(r.latency_ms, 100 * s.rate, yerr=[[100 * (s.rate - lo)], [100 * (hi - s.rate)]],
                    fmt=markers.get(method, "P"), color=colours[r.resolution], ms=9 if method == "st-merge" else 6,
                    capsize=2, mfc="none" if "fine-tuned" in r.name else None)
    for res in resolutions:
        ax.plot([], [], "o", color=colours[res], label=f"{res} px")
    for method, marker in markers.items():
        ax.plot([], [], marker, color="k", label=method)
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("policy call latency, batch 1 (ms, log scale)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")  # the points sit low while success is low
    return _finish(fig, path, title, ax)


def fidelity_curves(curves: dict[str, dict[str, float]], path=None, title: str | None = None) -> Figure:
    """Cosine similarity to the unmerged encoder after each layer, one line per method (`stmerge_eval.cli.video`)."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for name, per_layer in curves.items():
        layers = sorted(per_layer)
        ax.plot(range(len(layers)), [per_layer[k] for k in layers], marker="o", ms=3, lw=1.2, label=name)
    ax.set_xlabel("encoder layer")
    ax.set_ylabel("cosine similarity to the baseline")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return _finish(fig, path, title, ax)


def cost_curves(series: dict[str, tuple], xlabel: str, ylabel: str, path=None, title: str | None = None,
                logy: bool = False) -> Figure:
    """One line per series (name -> (x values, y values)): e.g. GFLOPs or ms against the keep ratio."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for name, (xs, ys) in series.items():
        if len(xs) != len(ys):
            raise ValueError(f"series {name!r}: {len(xs)} x values and {len(ys)} y values")
        ax.plot(xs, ys, marker="o", ms=4, lw=1.2, label=name)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _finish(fig, path, title, ax)


def predicted_measured(points: dict[str, tuple], path=None, title: str | None = None,
                       label: str = "speed-up") -> Figure:
    """Measured against predicted values (name -> (predicted, measured) sequences), with the diagonal."""
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    high = 1.0
    for name, (predicted, measured) in points.items():
        if len(predicted) != len(measured):
            raise ValueError(f"points {name!r}: {len(predicted)} predicted and {len(measured)} measured")
        ax.plot(predicted, measured, "o", ms=5, label=name)
        high = max(high, *predicted, *measured)
    ax.plot([0, high * 1.05], [0, high * 1.05], color="gray", lw=0.8, ls="--", label="measured = predicted")
    ax.set_xlim(0, high * 1.05)
    ax.set_ylim(0, high * 1.05)
    ax.set_xlabel(f"predicted {label} (FLOPs ratio)")
    ax.set_ylabel(f"measured {label}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _finish(fig, path, title, ax)


def sweep_points(result: dict, path=None, title: str | None = None) -> Figure:
    """A validation sweep (`stmerge_eval.loops.video_sweep`): accuracy against the share of tokens kept, the
    prior and layout stages' settings as points, the keep stage's settings as lines, the baseline dashed."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    rows = [r for r in result["rows"] if "out_of_reach" not in r]
    for stage, marker in (("prior", "o"), ("layout", "s")):
        points = [r for r in rows if r["stage"] == stage]
        ax.plot([r["kept"] for r in points], [100 * r["accuracy"] for r in points], marker, ms=4, alpha=0.5,
                label=f"{stage} stage (keep {points[0]['keep']:g})" if points else None)
    for stage in dict.fromkeys(r["stage"] for r in rows if r["stage"].startswith("keep")):
        line = sorted((r for r in rows if r["stage"] == stage), key=lambda r: r["kept"])
        name = "chosen setting" if stage == "keep" else stage.removeprefix("keep, ")
        ax.plot([r["kept"] for r in line], [100 * r["accuracy"] for r in line], marker="o", ms=4, lw=1.2, label=name)
    ax.axhline(100 * result["baseline"]["accuracy"], color="gray", ls="--", lw=0.8, label="baseline (no merging)")
    ax.set_xlabel("share of the visual tokens kept")
    ax.set_ylabel("validation accuracy (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return _finish(fig, path, title, ax)


def fates(result: dict, path=None, title: str | None = None) -> Figure:
    """`stmerge_eval.loops.video_mechanism`: per schedule, the shares of the moving object's groups by what they
    were merged with (stacked bars) and the accuracy on the same clips (points, right axis)."""
    rows = [r for r in result["rows"] if r["name"] != "baseline"]
    fates_ = list(rows[0]["shares"]) if rows else []
    fig, ax = plt.subplots(figsize=(8.4, 4.2))
    x = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for fate in fates_:
        share = np.array([100 * r["shares"][fate] for r in rows])
        ax.bar(x, share, bottom=bottom, label=fate, width=0.7)
        bottom += share
    ax.set_xticks(x, [r["name"].replace("ST-Merge, ", "") for r in rows], rotation=35, ha="right", fontsize=7)
    ax.set_ylabel("moving object's groups (%)")
    right = ax.twinx()
    right.plot(x, [100 * r["accuracy"] for r in rows], "ko", ms=4, label="accuracy")
    right.plot(x, [100 * r["per_question"]["object"] for r in rows], "k^", ms=4, mfc="none",
               label="'which object moves?'")
    right.set_ylabel("accuracy on these clips (%)")
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    right.legend(handles, [h.get_label() for h in handles], fontsize=7, loc="upper left", bbox_to_anchor=(1.1, 1.0))
    return _finish(fig, path, title, ax)
