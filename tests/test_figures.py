"""The heatmap and dendrogram are labelled by setup-and-phase groups, not by 84 names."""

from __future__ import annotations

import numpy as np
import torch

from torchmosaic.cluster import agglomerative
from torchmosaic.figures import (
    dendrogram_figure,
    dtw_heatmap_figure,
    group_runs,
    segment_group,
)

SETUPS = ["b1c3", "b2c1", "b2c2", "b2c3", "b2c4", "b3c3", "b4c3"]


def _names():
    # the order of a DemoSet: setup, repetition, cycle (7 x 3 x 4 = 84)
    return [f"{s}_{c} r{r}" for s in SETUPS for r in (1, 2, 3) for c in (1, 2, 3, 4)]


def test_segment_groups_are_setup_and_phase():
    assert segment_group("b4c3_1 r2") == "b4c3 cycle 1"
    assert segment_group("b4c3_3 r1") == "b4c3 cycles 2+"
    assert segment_group("other") == "other"
    assert group_runs(["a", "a", "b", "a"]) == [(0, 2, "a"), (2, 3, "b"), (3, 4, "a")]


def _tick_labels(ax, axis):
    labels = ax.get_xticklabels() if axis == "x" else ax.get_yticklabels()
    return [t.get_text() for t in labels]


def test_heatmap_has_one_label_per_group_and_cluster():
    names = _names()
    rng = np.random.default_rng(0)
    d = rng.random((84, 84))
    d = (d + d.T) / 2
    np.fill_diagonal(d, 0)
    labels = np.array([0 if n.startswith("b4c3") else 1 for n in names])
    fig = dtw_heatmap_figure(d, labels, names, threshold=0.5)
    ax = fig.axes[0]
    for axis in ("x", "y"):
        ticks = _tick_labels(ax, axis)
        assert len(ticks) == 14                                 # 7 setups x 2 phases
        assert "b4c3 cycle 1 (3)" in ticks and "b1c3 cycles 2+ (9)" in ticks


def test_dendrogram_labels_groups_of_leaves():
    names = _names()
    # segments of one group lie close together: the tree keeps them as neighbours
    centre = {g: i for i, g in enumerate(dict.fromkeys(segment_group(n) for n in names))}
    x = torch.tensor([[10.0 * centre[segment_group(n)] + 0.01 * k] for k, n in
                      enumerate(names)], dtype=torch.float64)
    distances = torch.cdist(x, x)
    clustering = agglomerative(distances, threshold=1.0)
    fig = dendrogram_figure(clustering.to_linkage(), names, threshold=1.0)
    ticks = _tick_labels(fig.axes[0], "x")
    assert 14 <= len(ticks) < 84
    assert {t.rsplit(" (", 1)[0] for t in ticks} == set(centre)
