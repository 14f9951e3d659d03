"""stmerge_eval.report.plots: each picture from given inputs, at its size, as a figure and as a file."""

import matplotlib.image
import numpy as np
import pytest
from matplotlib.figure import Figure

from stmerge_eval.report import plots
from stmerge_eval.report.results import Row, Summary


def _png_shape(path):
    return matplotlib.image.imread(path).shape[:2]


def test_merge_map_fills_groups_and_draws_borders():
    groups = np.array([[0, 0], [1, 1]])
    image = np.zeros((4, 4, 3))
    image[:2] = 1.0
    out = plots.merge_map(image, groups, patch=2)
    assert out.shape == (4, 4, 3)
    np.testing.assert_allclose(out[0, 0], 1.0)  # group 0: the white half, inside its border
    np.testing.assert_allclose(out[1, 0], 0.1)  # its lower edge is a border
    np.testing.assert_allclose(out[3, 3], 0.0)
    with pytest.raises(ValueError, match="does not match 2x2 patches of 3 px"):
        plots.merge_map(image, groups, patch=3)


def test_panels_size_and_file(tmp_path):
    items = [(f"panel {i}", np.full((20, 40, 3), i * 60, np.uint8)) for i in range(3)]
    fig = plots.panels(items, tmp_path / "p.png", title="three", columns=2, size=2.0)
    assert isinstance(fig, Figure)
    height, width = fig.get_size_inches()[::-1] * 110
    assert _png_shape(tmp_path / "p.png") == (round(height), round(width))
    assert width == pytest.approx(2 * 2.0 * 110)
    with pytest.raises(ValueError, match="at least one"):
        plots.panels([])


def test_curves_return_figures_and_write_files(tmp_path):
    rows = [{"step": s, "loss": 1.0 / s, "lr": 1e-3} for s in range(1, 30, 5)]
    fig = plots.training_curve(rows)
    assert isinstance(fig, Figure) and tuple(fig.get_size_inches()) == (6, 3.4)
    plots.training_curve(rows, tmp_path / "loss.png")
    assert _png_shape(tmp_path / "loss.png") == (round(3.4 * 110), 6 * 110)

    evaluated = [Row(name=name, trained="no merging", resolution=res, tokens_per_camera=16, schedule={}, gflops=1.0,
                     latency_ms=ms, loop_ms_per_call=ms, calls=1, seconds=1.0, clipped_share=0.0, invalid_actions=0,
                     tasks={}, suites={"all": Summary.of(successes, 10)})
                 for name, res, ms, successes in [("baseline", 32, 12.0, 3), ("st-merge 50%", 32, 10.0, 2),
                                                  ("baseline", 64, 20.0, 4), ("tome 25%", 64, 14.0, 1)]]
    plots.success_latency(evaluated, tmp_path / "s.png", title="success")
    assert _png_shape(tmp_path / "s.png") == (4 * 110, round(6.4 * 110))

    fidelity = {"ToMe": {f"block{i:02d}": 1 - 0.1 * i for i in range(4)},
                "ST-Merge": {f"block{i:02d}": 1 - 0.05 * i for i in range(4)}}
    fig = plots.fidelity_curves(fidelity, tmp_path / "f.png")
    assert _png_shape(tmp_path / "f.png") == (round(3.8 * 110), round(6.4 * 110))
    assert [len(line.get_xdata()) for line in fig.axes[0].get_lines()] == [4, 4]


def test_cost_curves_and_predicted_measured(tmp_path):
    fig = plots.cost_curves({"layer 0": ([1.0, 0.5, 0.1], [10.0, 6.0, 2.0]), "layer 2": ([1.0, 0.5], [10.0, 8.0])},
                            "keep ratio", "GFLOPs", tmp_path / "c.png", logy=True)
    assert _png_shape(tmp_path / "c.png") == (round(3.8 * 110), round(6.4 * 110))
    assert [len(line.get_xdata()) for line in fig.axes[0].get_lines()] == [3, 2]
    with pytest.raises(ValueError, match="3 x values and 2 y values"):
        plots.cost_curves({"bad": ([1, 2, 3], [1, 2])}, "x", "y")
    fig = plots.predicted_measured({"SigLIP": ([1.0, 2.0, 4.0], [1.0, 1.8, 3.1])}, tmp_path / "p.png")
    assert _png_shape(tmp_path / "p.png") == (round(4.2 * 110), round(4.6 * 110))
    assert fig.axes[0].get_xlim()[1] == pytest.approx(4.2)
    with pytest.raises(ValueError, match="2 predicted and 1 measured"):
        plots.predicted_measured({"bad": ([1, 2], [1])})
