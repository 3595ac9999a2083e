"""The paper's figures: what each one must show (the chosen K, the threshold, the phases)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.cluster.hierarchy import linkage

from torchmosaic import figures
from torchmosaic.tasks.bottle import figures as bottle_figures


def test_bic_figure_marks_the_criterion_and_each_minimum():
    curves = [{"forward": {1: 50.0, 2: 10.0, 4: 30.0}, "inverse": {"1": 8.0, "2": 9.0, "4": 7.5}}]
    fig = figures.bic_figure(curves, ["cluster 1"], criterion="heldout")
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["forward: K=2 (min 10)", "inverse: K=4 (min 7.5)"]
    assert "model.selection=heldout" in fig._suptitle.get_text()
    assert "held-out" in ax.get_ylabel()
    # a filled marker sits on each minimum
    points = {tuple(np.asarray(line.get_xydata())[0]) for line in ax.lines
              if len(line.get_xdata()) == 1}
    assert {(2.0, 10.0), (4.0, 7.5)} <= points


def test_dendrogram_uses_a_log_axis_and_draws_the_threshold():
    rng = np.random.default_rng(0)
    # merge heights from 1e-4 to ~10: squashed on a linear axis
    points = np.concatenate([rng.normal(0, 1e-4, (5, 2)), rng.normal(10, 1e-2, (5, 2))])
    z = linkage(points, "average")
    fig = figures.dendrogram_figure(z, [f"s{i}" for i in range(10)], threshold=0.5)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    low, high = ax.get_ylim()
    assert low <= z[:, 2].min() and high >= z[:, 2].max()
    assert any(np.allclose(line.get_ydata(), 0.5) for line in ax.lines)
    assert figures.dendrogram_figure(z, [f"s{i}" for i in range(10)],
                                     log_scale=False).axes[0].get_yscale() == "linear"


def test_demonstration_figure_shades_phase_one_and_two():
    t = np.arange(0, 10, 0.01)
    rec = SimpleNamespace(t=t, torque=np.sin(t), grip=np.cos(t) + 2, angle=t / 3,
                          setup="b4c3", repetition=1,
                          cycles=[(100, 200), (300, 400), (500, 600), (700, 800), (850, 900)])
    fig = bottle_figures.demonstration_figure(rec, n_cycles=4)
    assert len(fig.axes) == 3
    for ax in fig.axes:
        spans = [p for p in ax.patches]
        assert len(spans) == 4  # only the cycles kept
        colours = {tuple(np.round(p.get_facecolor()[:3], 3)) for p in spans}
        assert len(colours) == 2  # phase I and phase II differ
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["phase I (cycle 1)", "phase II (cycles 2-4)"]
