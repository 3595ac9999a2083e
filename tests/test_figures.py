"""The heatmap and dendrogram are labelled by setup-and-phase groups, not by 84 names, and
their cluster colours never look like the links above the threshold."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb
from scipy.cluster.hierarchy import dendrogram, linkage

from torchmosaic.cluster import agglomerative
from torchmosaic.figures import (
    ABOVE_THRESHOLD_COLOR,
    CLUSTER_COLORS,
    dendrogram_figure,
    dendrogram_tree,
    dtw_heatmap_figure,
    group_runs,
    series_groups,
)
from torchmosaic.tasks.bottle.figures import group_name

SETUPS = ["b1c3", "b2c1", "b2c2", "b2c3", "b2c4", "b3c3", "b4c3"]


def _segments():
    # the order of a DemoSet: setup, repetition, cycle (7 x 3 x 4 = 84); what a Segment
    # carries that the labels come from
    return [SimpleNamespace(label=f"{s}_{c}", setup=s, repetition=r, cycle=c,
                            phase=1 if c == 1 else 2)
            for s in SETUPS for r in (1, 2, 3) for c in (1, 2, 3, 4)]


def _groups(segments) -> list[str]:
    return [group_name(s) for s in segments]


def test_series_groups_come_from_the_task():
    # the bottle's: setup and phase, as in Table 2
    assert _groups(_segments()[:2]) == ["b1c3 I", "b1c3 II"]
    # a generic task: the episode's name, or its index for a plain (states, actions) pair
    pair = (torch.zeros(3, 1), torch.zeros(3, 1))
    assert series_groups(["pour", pair, pair]) == ["pour", "episode 1", "episode 2"]
    assert group_runs(["a", "a", "b", "a"]) == [(0, 2, "a"), (2, 3, "b"), (3, 4, "a")]


def test_series_groups_of_the_lasa_demonstrations():
    lasa = pytest.importorskip("torchmosaic.data.lasa")
    try:
        demos = lasa.load_shapes(["JShape", "JShape_2", "Multi_Models_1"])
    except lasa.LasaUnavailableError as error:
        pytest.skip(str(error))
    from torchmosaic.config import Config
    from torchmosaic.tasks.lasa import TASK

    cfg = Config()
    cfg.task.name, cfg.lasa.shapes = "lasa", ["JShape", "JShape_2", "Multi_Models_1"]
    groups = TASK.load(cfg).group_names     # a pattern, underscores and all (not a cycle)
    assert groups == [d.label for d in demos]
    assert groups[:7] == ["JShape"] * 7 and groups[7:14] == ["JShape_2"] * 7
    assert groups[14:] == [f"Multi_Models_1#{p}" for p in (0, 0, 0, 1, 1, 2, 2)]


def _tick_labels(ax, axis):
    labels = ax.get_xticklabels() if axis == "x" else ax.get_yticklabels()
    return [t.get_text() for t in labels]


def _random_distances(n, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.random((n, n))
    d = (d + d.T) / 2
    np.fill_diagonal(d, 0)
    return d


def test_heatmap_ticks_name_the_setup_and_the_phase_once_each():
    segments = _segments()
    labels = np.array([0 if s.setup == "b4c3" else 1 for s in segments])
    fig = dtw_heatmap_figure(_random_distances(84), labels, _groups(segments),
                             threshold=0.5)
    ax = fig.axes[0]
    for axis in ("x", "y"):
        ticks = _tick_labels(ax, axis)
        assert len(ticks) == 14 and len(set(ticks)) == 14          # 7 setups x 2 phases
        assert "b4c3 I (3)" in ticks and "b1c3 II (9)" in ticks
        assert all(t.split(" ")[1] in ("I", "II") for t in ticks)


def test_heatmap_ticks_stay_distinct_when_a_group_is_split_between_clusters():
    segments = _segments()
    # b4c3's phase II: repetition 1 in cluster 0, the others in cluster 1
    labels = np.array([0 if s.setup == "b4c3" and (s.phase == 1 or s.repetition == 1) else 1
                       for s in segments])
    fig = dtw_heatmap_figure(_random_distances(84), labels, _groups(segments))
    ticks = _tick_labels(fig.axes[0], "x")
    assert len(ticks) == len(set(ticks)) == 15
    assert {"b4c3 II (cluster 1, 3)", "b4c3 II (cluster 2, 6)"} <= set(ticks)


def test_heatmap_of_single_series_groups_has_no_count():
    # a generic task's unnamed episodes: one tick per episode, without a "(1)"
    pair = (torch.zeros(3, 1), torch.zeros(3, 1))
    fig = dtw_heatmap_figure(_random_distances(4), [0, 0, 1, 1], series_groups([pair] * 4))
    assert _tick_labels(fig.axes[0], "x") == [f"episode {i}" for i in range(4)]


def test_dendrogram_labels_groups_of_leaves():
    segments = _segments()
    groups = _groups(segments)
    # segments of one group lie close together: the tree keeps them as neighbours
    centre = {g: i for i, g in enumerate(dict.fromkeys(groups))}
    x = torch.tensor([[10.0 * centre[g] + 0.01 * k] for k, g in enumerate(groups)],
                     dtype=torch.float64)
    distances = torch.cdist(x, x)
    clustering = agglomerative(distances, threshold=1.0)
    fig = dendrogram_figure(clustering.to_linkage(), groups, threshold=1.0)
    ticks = _tick_labels(fig.axes[0], "x")
    assert 14 <= len(ticks) < 84
    assert {t.rsplit(" (", 1)[0] for t in ticks} == set(centre)


def _blobs(n_clusters, seed=0):
    """Points in ``n_clusters`` tight, far-apart blobs of 3 to 6, and a threshold between."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(3, 7, n_clusters)
    points = np.concatenate([rng.normal(20.0 * k, 0.3, (m, 2)) for k, m in enumerate(sizes)])
    return linkage(points, "average"), 5.0


def _is_grey(color, tol=0.05):
    r, g, b = to_rgb(color)
    return max(r, g, b) - min(r, g, b) < tol


@pytest.mark.parametrize("n_clusters", [6, 8, 12])
def test_dendrogram_cluster_colours_are_never_the_above_threshold_grey(n_clusters):
    z, threshold = _blobs(n_clusters)
    ours = dendrogram_tree(z, threshold)
    # scipy's own colouring is the reference for which links are below the threshold
    # (its palette has a grey, C7, which is the bug: the sixth cluster looked unclustered)
    reference = dendrogram(z, no_plot=True, color_threshold=threshold,
                           above_threshold_color="above")
    assert ours["leaves"] == reference["leaves"]
    assert not any(_is_grey(c) for c in CLUSTER_COLORS) and _is_grey(ABOVE_THRESHOLD_COLOR)
    pairs = set()
    for mine, ref in zip(ours["color_list"], reference["color_list"]):
        if ref == "above":
            assert mine == ABOVE_THRESHOLD_COLOR
        else:
            assert mine in CLUSTER_COLORS and not _is_grey(mine)
            pairs.add((ref, mine))
    # one colour per cluster of scipy's (one-to-one while the palette lasts), and each
    # cluster's leaves one run of its colour: neighbouring clusters never share one
    # (both palettes have 9 colours and cycle through them from the left)
    assert (len(pairs) == len({ref for ref, _ in pairs}) == len({mine for _, mine in pairs})
            == min(n_clusters, len(CLUSTER_COLORS)))
    leaf_colours = ours["leaves_color_list"]
    assert len(group_runs(leaf_colours)) == n_clusters
    assert ABOVE_THRESHOLD_COLOR not in leaf_colours    # every leaf is in a cluster of >= 3


def test_dendrogram_figure_draws_no_cluster_in_grey():
    z, threshold = _blobs(8)
    ax = dendrogram_figure(z, [f"s{i}" for i in range(len(z) + 1)], threshold=threshold).axes[0]
    drawn = [tuple(c[:3]) for coll in ax.collections for c in coll.get_colors()]
    clusters = [c for c in drawn if not np.allclose(c, to_rgb(ABOVE_THRESHOLD_COLOR))]
    assert len(set(clusters)) == 8
    assert not any(_is_grey(c) for c in clusters)
