"""Tests for torchmosaic.cluster: Algorithm 1, the threshold rule and the ARI."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch
from scipy.cluster.hierarchy import dendrogram, is_valid_linkage

from torchmosaic.cluster import adjusted_rand_index, agglomerative, threshold_from_groups

# the package exports a function named dtw, which shadows the submodule attribute
tdtw = importlib.import_module("torchmosaic.dtw")


def _warped_copies(n_prototypes=5, copies=6, seed=0):
    """Prototype signals (3 features), each copied with random time warps and noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 200)
    protos = []
    for k in range(n_prototypes):
        freq = 1.0 + k
        protos.append(np.stack([np.sin(2 * np.pi * freq * t + k),
                                np.cos(np.pi * (k + 1) * t) * (1 + 0.3 * k),
                                t ** (k + 1) * 2 - 1], axis=1))
    series, groups = [], []
    for k, proto in enumerate(protos):
        for _ in range(copies):
            length = int(rng.integers(60, 90))
            # monotone random warp of [0, 1]
            steps = rng.gamma(4.0, size=length)
            warp = np.concatenate([[0.0], np.cumsum(steps)[:-1]]) / steps[:-1].sum()
            idx = np.clip(warp * (len(t) - 1), 0, len(t) - 1)
            warped = np.stack([np.interp(idx, np.arange(len(t)), proto[:, d])
                               for d in range(3)], axis=1)
            series.append(torch.tensor(warped + 0.02 * rng.normal(size=warped.shape)))
            groups.append(k)
    return series, torch.tensor(groups)


@pytest.mark.parametrize("method", ["algorithm1", "average"])
def test_recovers_planted_groups(method):
    series, groups = _warped_copies()
    perm = torch.randperm(len(series), generator=torch.Generator().manual_seed(1))
    series = [series[i] for i in perm]
    groups = groups[perm]
    dist = tdtw.pairwise(series)  # defaults: path-normalised divergence, gamma 0.1
    threshold = threshold_from_groups(dist, groups)
    result = agglomerative(dist, threshold, method=method)
    assert result.n_clusters == 5
    assert adjusted_rand_index(result.labels, groups) == 1.0


def _avg(d, a, b):
    return d[np.ix_(a, b)].mean()


@pytest.mark.parametrize("seed", range(6))
def test_stop_property_on_random_matrices(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 40))
    a = rng.random((n, n))
    d = (a + a.T) / 2
    np.fill_diagonal(d, 0.0)
    threshold = float(np.quantile(d[np.triu_indices(n, 1)], rng.uniform(0.05, 0.6)))
    result = agglomerative(torch.tensor(d), threshold)
    labels = result.labels.numpy()
    members = [np.flatnonzero(labels == k) for k in range(result.n_clusters)]
    assert sorted(np.unique(labels)) == list(range(result.n_clusters))
    for p in range(len(members)):
        for q in range(p + 1, len(members)):
            assert _avg(d, members[p], members[q]) >= threshold
    # every recorded merge was below the threshold, and the levels are nested partitions
    assert all(m.distance < threshold for level in result.history for m in level)
    assert len(result.levels) == len(result.history) == result.n_passes
    if result.levels:
        assert torch.equal(result.levels[-1], result.labels)
    for finer, coarser in zip(result.levels, result.levels[1:]):
        for k in np.unique(finer.numpy()):
            assert len(np.unique(coarser.numpy()[finer.numpy() == k])) == 1
    assert sum(len(level) for level in result.history) == n - result.n_clusters


def test_agrees_with_average_linkage_on_separated_data():
    from sklearn.cluster import AgglomerativeClustering

    rng = np.random.default_rng(3)
    centres = rng.normal(scale=10.0, size=(6, 2))
    pts = np.concatenate([c + 0.3 * rng.normal(size=(int(rng.integers(3, 9)), 2))
                          for c in centres])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    threshold = 3.0
    ours = agglomerative(d, threshold)
    ref = AgglomerativeClustering(n_clusters=None, metric="precomputed", linkage="average",
                                  distance_threshold=threshold).fit(d)
    scipy_avg = agglomerative(d, threshold, method="average")
    assert ours.n_clusters == ref.n_clusters_ == scipy_avg.n_clusters == 6
    assert adjusted_rand_index(ours.labels, ref.labels_) == 1.0
    assert adjusted_rand_index(scipy_avg.labels, ref.labels_) == 1.0


def test_greedy_order_can_differ_from_average_linkage():
    # a-b = 1.0, b-c = 0.5, a-c = 1.5, threshold 1.2. Algorithm 1 visits a first and merges
    # it with its nearest neighbour b; then {a,b}-c = (1.5 + 0.5)/2 = 1.0 < 1.2 merges all.
    # Average linkage merges the closest pair b-c first; a-{b,c} = 1.25 >= 1.2 stops there.
    d = torch.tensor([[0.0, 1.0, 1.5], [1.0, 0.0, 0.5], [1.5, 0.5, 0.0]])
    greedy = agglomerative(d, 1.2)
    average = agglomerative(d, 1.2, method="average")
    assert greedy.labels.tolist() == [0, 0, 0]
    assert average.labels.tolist() == [0, 1, 1]
    assert greedy.n_passes == 1 and [m.distance for m in greedy.history[0]] == [1.0, 1.0]


def test_to_linkage_is_a_valid_scipy_tree():
    series, groups = _warped_copies(n_prototypes=3, copies=4, seed=2)
    dist = tdtw.pairwise(series)
    result = agglomerative(dist, threshold_from_groups(dist, groups))
    z = result.to_linkage()
    n = len(series)
    assert z.shape == (n - 1, 4)
    assert is_valid_linkage(z)
    dendrogram(z, no_plot=True)
    # replaying the first n - n_clusters rows (Algorithm 1's merges) gives the labels
    members = {i: {i} for i in range(n)}
    for k, row in enumerate(z[: n - result.n_clusters]):
        members[n + k] = members.pop(int(row[0])) | members.pop(int(row[1]))
        assert row[2] < result.threshold and row[3] == len(members[n + k])
    partition = sorted(sorted(s) for s in members.values())
    expected = sorted(np.flatnonzero(result.labels.numpy() == k).tolist()
                      for k in range(result.n_clusters))
    assert partition == expected
    assert np.all(z[n - result.n_clusters:, 2] >= result.threshold)


def test_threshold_from_groups_is_max_within_group_distance_plus_margin():
    d = torch.tensor([[0.0, 0.04, 0.5, 0.6],
                      [0.04, 0.0, 0.7, 0.8],
                      [0.5, 0.7, 0.0, 0.03],
                      [0.6, 0.8, 0.03, 0.0]], dtype=torch.float64)
    assert threshold_from_groups(d, [0, 0, 1, 1]) == pytest.approx(0.044)
    assert threshold_from_groups(d, [0, 0, 1, 1], margin=0.0) == pytest.approx(0.04)
    assert threshold_from_groups(d, [7, 3, 3, 7]) == pytest.approx(0.7 * 1.1)


def test_adjusted_rand_index_matches_sklearn():
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(4)
    for _ in range(20):
        n = int(rng.integers(2, 60))
        a, b = rng.integers(0, 5, n), rng.integers(0, 4, n)
        assert adjusted_rand_index(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12)
        assert adjusted_rand_index(a, a) == 1.0
    assert adjusted_rand_index([0, 0, 1, 1], [5, 5, 2, 2]) == 1.0


def test_bad_inputs_raise_clear_errors():
    good = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match="square"):
        agglomerative(torch.zeros(2, 3), 1.0)
    with pytest.raises(ValueError, match="symmetric"):
        agglomerative(torch.tensor([[0.0, 1.0], [2.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="non-negative"):
        agglomerative(torch.tensor([[0.0, -1.0], [-1.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="NaN or inf"):
        agglomerative(torch.tensor([[0.0, float("nan")], [float("nan"), 0.0]]), 1.0)
    for threshold in (0.0, -0.5, float("inf")):
        with pytest.raises(ValueError, match="threshold"):
            agglomerative(good, threshold)
    with pytest.raises(ValueError, match="method"):
        agglomerative(good, 1.0, method="ward")
    with pytest.raises(ValueError, match="groups has 3 entries"):
        threshold_from_groups(good, [0, 0, 1])
    with pytest.raises(ValueError, match="no group has two"):
        threshold_from_groups(good, [0, 1])
    with pytest.raises(ValueError, match="square"):
        threshold_from_groups(torch.zeros(3), [0, 0, 0])
    with pytest.raises(ValueError, match="margin"):
        threshold_from_groups(good, [0, 0], margin=-0.1)
    with pytest.raises(ValueError, match="different lengths"):
        adjusted_rand_index([0, 1], [0, 1, 2])


# ---- issue 19: discovery for thousands of series without O(N^3) steps --------------------

def _random_matrices(count=8, seed=10):
    """Random symmetric matrices (uniform, Gaussian blobs, integer distances with ties)."""
    from scipy.spatial.distance import cdist

    rng = np.random.default_rng(seed)
    for k in range(count):
        n = int(rng.integers(6, 90))
        if k % 3 == 0:
            a = rng.random((n, n))
            d = (a + a.T) / 2
        elif k % 3 == 1:
            centres = rng.normal(scale=3.0, size=(4, 3))
            pts = centres[rng.integers(0, 4, n)] + 0.5 * rng.normal(size=(n, 3))
            d = cdist(pts, pts)
        else:  # many tied merge heights
            a = rng.integers(1, 5, (n, n)).astype(float)
            d = np.minimum(a, a.T)
        np.fill_diagonal(d, 0.0)
        yield d, float(np.quantile(d[np.triu_indices(n, 1)], rng.uniform(0.02, 0.5)))


def _algorithm1_reference(d, threshold):
    """Algorithm 1 as the module docstring states it, recomputing every average linkage
    from the members (the slow, literal transcription)."""
    clusters = [[i] for i in range(len(d))]
    passes = []
    merged = True
    while merged:
        merged = False
        level = []
        for start in [c[0] for c in clusters]:  # clusters at the pass start, in series order
            here = [c for c in clusters if c[0] == start]
            if not here or len(clusters) < 2:
                continue
            a = here[0]
            others = [c for c in clusters if c is not a]
            avg = [d[np.ix_(a, c)].mean() for c in others]
            b = others[int(np.argmin(avg))]
            if min(avg) < threshold:
                level.append((sorted(a), sorted(b), float(min(avg))))
                a.extend(b)
                clusters.remove(b)
                merged = True
        if level:
            passes.append(level)
    return sorted(sorted(c) for c in clusters), passes


def test_algorithm1_equals_its_literal_transcription():
    for d, threshold in _random_matrices():
        result = agglomerative(torch.tensor(d), threshold)
        groups, passes = _algorithm1_reference(d, threshold)
        labels = result.labels.numpy()
        assert sorted(np.flatnonzero(labels == k).tolist()
                      for k in range(result.n_clusters)) == groups
        members = {i: [i] for i in range(len(d))}
        got = []
        for level in result.history:
            got.append([])
            for m in level:
                got[-1].append((sorted(members[m.a]), sorted(members[m.b]), m.distance))
                members[m.new_id] = members.pop(m.a) + members.pop(m.b)
        assert [[(a, b) for a, b, _ in level] for level in got] == \
            [[(a, b) for a, b, _ in level] for level in passes]
        np.testing.assert_allclose([x for level in got for _, _, x in level],
                                   [x for level in passes for _, _, x in level], rtol=1e-12)


def test_to_linkage_above_the_threshold_is_scipys_average_linkage():
    from scipy.cluster.hierarchy import linkage
    from scipy.spatial.distance import squareform

    for d, threshold in _random_matrices(seed=11):
        if len(np.unique(d)) < d.size // 4:
            continue  # tied heights: scipy and a greedy search may pick different ties
        # a threshold below every distance: Algorithm 1 merges nothing, so the whole tree is
        # the average-linkage join of the singletons
        tiny = agglomerative(torch.tensor(d), float(d[d > 0].min()) / 2)
        assert tiny.n_clusters == len(d)
        ref = linkage(squareform(d, checks=False), method="average")
        z = tiny.to_linkage()
        np.testing.assert_array_equal(z[:, [0, 1, 3]], ref[:, [0, 1, 3]])
        np.testing.assert_allclose(z[:, 2], ref[:, 2], rtol=1e-12)
        # above Algorithm 1's merges: the same join of its final clusters, brute force
        result = agglomerative(torch.tensor(d), threshold)
        z = result.to_linkage()
        n, done = len(d), len(d) - result.n_clusters
        members = {i: [i] for i in range(n)}
        for k, row in enumerate(z[:done]):
            members[n + k] = members.pop(int(row[0])) + members.pop(int(row[1]))
        for k, row in enumerate(z[done:], start=done):
            ids = sorted(members)
            best = min(((d[np.ix_(members[a], members[b])].mean(), a, b)
                        for i, a in enumerate(ids) for b in ids[i + 1:]))
            assert (int(row[0]), int(row[1])) == best[1:]
            assert row[2] == pytest.approx(best[0], rel=1e-12)
            members[n + k] = members.pop(best[1]) + members.pop(best[2])


def test_threshold_auto_scores_every_cut_as_sklearn_does():
    from scipy.cluster.hierarchy import linkage
    from scipy.spatial.distance import squareform
    from sklearn.metrics import silhouette_score as sk_silhouette

    from torchmosaic.cluster import threshold_auto

    def cut(z, n, k):
        """The first n - k merges of scipy's tree, applied (not ``fcluster``: scipy 1.10's
        maxclust cut of a tree with tied heights differs from later releases')."""
        members = {i: [i] for i in range(n)}
        for step, (a, b) in enumerate(z[: n - k, :2].astype(int)):
            members[n + step] = members.pop(a) + members.pop(b)
        labels = np.empty(n, dtype=int)
        for label, rows in enumerate(members.values()):
            labels[rows] = label
        return labels

    for d, _ in _random_matrices(seed=12):
        auto = threshold_auto(torch.tensor(d), min_silhouette=0.0)
        z = linkage(squareform(d, checks=False), method="average")
        n, expected = len(d), {}
        for k in range(2, n):
            if z[n - k - 1, 2] < z[n - k, 2]:   # tied heights: no cut into exactly k
                expected[k] = sk_silhouette(d, cut(z, n, k), metric="precomputed")
        assert auto.scores.keys() == expected.keys()
        np.testing.assert_allclose([auto.scores[k] for k in expected], list(expected.values()),
                                   rtol=0, atol=1e-12)
        assert auto.n_clusters == max(expected, key=lambda k: (expected[k], -k))
