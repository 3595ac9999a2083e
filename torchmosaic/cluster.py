"""Module discovery: the paper's agglomerative clustering (sec. 3.2.2, Algorithm 1).

``agglomerative(distances, threshold)`` runs Algorithm 1 as written:

1. every series starts as its own cluster;
2. one *pass* (one "hierarchy" of the paper) visits the clusters that exist at the start of
   the pass, in order of their smallest member index (series order). A visited cluster A that
   has not been absorbed earlier in the pass finds its nearest neighbour B among all current
   clusters (average linkage: the mean distance over all cross pairs; ties go to the cluster
   with the smaller smallest member). If that distance is below the threshold (strictly),
   B is merged into A;
3. passes repeat until one merges nothing.

Distances are updated *immediately after every merge*: the merged cluster's average linkage
to every other cluster is recomputed exactly (running sums of the cross-pair distances), so
every decision uses the true average distances of the clusters as they are at that moment.
Consequently the *stop property* holds: after the last pass no pair of clusters has an
average distance below the threshold (each cluster's nearest neighbour is at or above it).

Cost (issue 19): each visit and each merge costs O(N) (clusters keep fixed slots in one
(N, N) table of running sums), so a pass is O(N^2) time and the table O(N^2) memory;
:meth:`Clustering.to_linkage` joins the final clusters by the nearest-neighbour chain
(O(K^2)), and :func:`threshold_auto` scores all N - 2 cuts by replaying the merges with
running sums instead of one O(N^2) silhouette per cut. 2,000 series take seconds.

``method="average"`` is the reference: scipy's average linkage (UPGMA, which always merges
the globally closest pair) cut at the same threshold. On well-separated data both agree; they
can differ where clusters chain, because Algorithm 1 lets the visited cluster merge with its
own nearest neighbour even when another pair elsewhere is closer, and the visiting order then
decides which merges happen first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "ALGORITHMS",
    "Clustering",
    "Merge",
    "agglomerative",
    "threshold_from_groups",
    "threshold_auto",
    "AutoThreshold",
    "silhouette_score",
    "adjusted_rand_index",
]

#: :func:`agglomerative`'s methods (the app's ``cluster.algorithm``)
ALGORITHMS = ("algorithm1", "average")


@dataclass(frozen=True)
class Merge:
    """One merge: clusters ``a`` and ``b`` (scipy linkage ids: 0..N-1 are series, N+k is the
    k-th merge) joined at average distance ``distance`` into ``size`` series, id ``new_id``."""

    a: int
    b: int
    distance: float
    size: int
    new_id: int


@dataclass
class Clustering:
    """Result of :func:`agglomerative`.

    Attributes
    ----------
    labels : LongTensor, shape (N,)
        Cluster of each series, numbered 0..n_clusters-1 in order of the smallest member.
    n_clusters : int
    history : list of list of Merge
        The merge history, one level per pass (passes that merged nothing are not listed).
    levels : list of LongTensor, each shape (N,)
        Labels after each pass (same length as ``history``).
    threshold : float
    method : str
    distances : Tensor, shape (N, N)
        The input distance matrix (float64, CPU), kept to complete the dendrogram.
    """

    labels: Tensor
    n_clusters: int
    history: list = field(default_factory=list)
    levels: list = field(default_factory=list)
    threshold: float = float("nan")
    method: str = "algorithm1"
    distances: Tensor | None = None

    @property
    def n_passes(self) -> int:
        """Number of passes that merged something (the paper's "times of merging")."""
        return len(self.history)

    def to_linkage(self) -> np.ndarray:
        """The merge tree in scipy's linkage format, shape (N-1, 4), for ``dendrogram``.

        Rows ``[id_a, id_b, distance, size]`` in merge order: first Algorithm 1's merges
        (distances below the threshold; in Algorithm 1's order they need not be monotonic),
        then the final clusters joined by plain average linkage above the threshold so the
        tree is complete. ``labels`` (not an ``fcluster`` cut) is the clustering result.
        """
        merges = [m for level in self.history for m in level]
        n = self.labels.numel()
        rows = [[m.a, m.b, m.distance, m.size] for m in merges]
        if self.distances is not None and self.n_clusters > 1:
            # join the final clusters with average linkage (distances >= threshold)
            members = {i: [i] for i in range(n)}
            for m in merges:
                members[m.new_id] = members.pop(m.a) + members.pop(m.b)
            ids = sorted(members)
            rows += _average_linkage([members[i] for i in ids], ids, n + len(merges),
                                     self.distances.to(torch.float64).numpy())
        return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def _average_linkage(groups: list[list[int]], ids: list[int], next_id: int,
                     distances: np.ndarray) -> list[list[float]]:
    """Average linkage (UPGMA) of the clusters ``groups`` (linkage ids ``ids``), as scipy's
    linkage rows ``[id_a, id_b, distance, size]`` with new ids from ``next_id``.

    The nearest-neighbour chain (Muellner 2011, scipy's algorithm for average linkage): O(K^2)
    time for K clusters, from their summed cross-pair distances (one O(N^2) pass over the
    matrix). Its merges sorted by distance (stably) are the globally-closest-pair merges.
    """
    k = len(groups)
    order = np.concatenate([np.asarray(g, dtype=np.int64) for g in groups])
    starts = np.cumsum([0] + [len(g) for g in groups[:-1]])
    permuted = distances[np.ix_(order, order)]
    sums = np.add.reduceat(np.add.reduceat(permuted, starts, axis=0), starts, axis=1)  # (K, K)
    del permuted
    sizes = np.array([len(g) for g in groups], dtype=np.float64)
    dead = np.zeros(k)
    found = []                                   # (distance, slot a, slot b) in chain order
    chain: list[int] = []
    for _ in range(k - 1):
        while True:
            if not chain:
                chain.append(int(np.flatnonzero(dead == 0.0)[0]))
            a = chain[-1]
            avg = sums[a] / (sizes[a] * sizes) + dead
            avg[a] = math.inf
            b = int(np.argmin(avg))
            if len(chain) > 1 and avg[chain[-2]] <= avg[b]:
                b = chain[-2]                    # ties: back along the chain (it terminates)
            if len(chain) > 1 and b == chain[-2]:
                break
            chain.append(b)
        chain.pop()
        chain.pop()
        found.append((float(avg[b]), a, b))
        sums[a] += sums[b]                       # b joins a's slot
        sums[:, a] += sums[:, b]
        sizes[a] += sizes[b]
        dead[b] = math.inf
    # sorted merges, relabelled through a union-find of the slots (scipy's ``label`` step)
    parent = list(range(k))
    label = list(ids)
    size = [len(g) for g in groups]

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    rows = []
    for dist, a, b in sorted(found, key=lambda t: t[0]):
        ra, rb = root(a), root(b)
        rows.append([min(label[ra], label[rb]), max(label[ra], label[rb]), dist,
                     size[ra] + size[rb]])
        parent[rb] = ra
        label[ra], size[ra] = next_id, size[ra] + size[rb]
        next_id += 1
    return rows


def _check_distances(distances) -> Tensor:
    d = torch.as_tensor(distances)
    if d.dim() != 2 or d.shape[0] != d.shape[1]:
        raise ValueError(f"distances must be a square (N, N) matrix, got shape {tuple(d.shape)}")
    if not d.dtype.is_floating_point:
        d = d.to(torch.float64)
    d = d.detach().to("cpu", torch.float64)
    if not bool(torch.isfinite(d).all()):
        raise ValueError("distances contain NaN or inf; recompute the distance matrix")
    if d.numel() and bool((d < 0).any()):
        raise ValueError(
            f"distances must be non-negative, found {float(d.min()):.3g}; use "
            "pairwise(method='divergence' or 'dtw'), not the raw soft-DTW values"
        )
    scale = float(d.abs().max()) if d.numel() else 0.0
    if d.numel() and not torch.allclose(d, d.T, rtol=0.0, atol=1e-9 * max(scale, 1e-300)):
        raise ValueError(
            f"distances must be symmetric, max |D - D.T| = {float((d - d.T).abs().max()):.3g}; "
            "symmetrize it with (D + D.T) / 2"
        )
    return d


def _check_threshold(threshold) -> float:
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        raise ValueError(f"threshold must be a positive number, got {threshold!r}") from None
    if not math.isfinite(t) or t <= 0:
        raise ValueError(f"threshold must be a positive finite number, got {threshold!r}")
    return t


def _relabel(groups_of_points: list[list[int]], n: int) -> Tensor:
    labels = torch.empty(n, dtype=torch.long)
    for k, members in enumerate(sorted(groups_of_points, key=min)):
        labels[members] = k
    return labels


def _alive_members(members: list[list[int]], dead: np.ndarray) -> list[list[int]]:
    return [members[p] for p in np.flatnonzero(dead == 0.0).tolist()]


def _algorithm1(d: Tensor, threshold: float):
    n = d.shape[0]
    # Clusters live in fixed slots (a merged cluster keeps the slot of the visitor A, B's slot
    # is retired), so the slot order is the order of smallest members and nothing is copied
    # on a merge: each visit and each merge costs O(N), a pass O(N^2) (not O(N^3)).
    members = [[i] for i in range(n)]
    ids = list(range(n))                     # linkage id of the cluster in each slot
    sums = d.numpy().copy()                  # sums[p, q]: summed cross-pair distances
    sizes = np.ones(n)
    dead = np.zeros(n)                       # +inf on retired slots
    alive = n
    next_id = n
    history, levels = [], []
    mergeable = True
    while mergeable:  # one pass = one hierarchy level
        mergeable = False
        level = []
        for a in np.flatnonzero(dead == 0.0).tolist():   # the clusters at the pass's start
            if dead[a] != 0.0:    # absorbed into another cluster earlier in this pass
                continue
            if alive < 2:
                break
            avg = sums[a] / (sizes[a] * sizes) + dead  # average linkage to every cluster
            avg[a] = math.inf
            b = int(np.argmin(avg))  # first minimum: smallest member order
            dist = float(avg[b])
            if dist < threshold:
                # merge B into A: A keeps its slot, so its place in the visiting order
                members[a] = members[a] + members[b]
                sums[a] += sums[b]
                sums[:, a] += sums[:, b]
                sums[a, a] = 0.0
                sizes[a] += sizes[b]
                dead[b] = math.inf
                alive -= 1
                level.append(Merge(ids[a], ids[b], dist, len(members[a]), next_id))
                ids[a] = next_id
                next_id += 1
                mergeable = True
        if level:
            history.append(level)
            levels.append(_relabel(_alive_members(members, dead), n))
    return _alive_members(members, dead), history, levels


def _scipy_average(d: Tensor, threshold: float):
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    n = d.shape[0]
    if n == 1:
        return [[0]], []
    z = linkage(squareform(d.numpy(), checks=False), method="average")
    cut = np.nextafter(threshold, -np.inf)  # fcluster keeps heights <= t; we need < threshold
    flat = fcluster(z, t=cut, criterion="distance")
    groups = [np.flatnonzero(flat == c).tolist() for c in np.unique(flat)]
    merges = [Merge(int(r[0]), int(r[1]), float(r[2]), int(r[3]), n + k)
              for k, r in enumerate(z) if r[2] < threshold]
    return groups, [merges] if merges else []


def agglomerative(distances, threshold: float, *, method: str = "algorithm1") -> Clustering:
    """Cluster series from their distance matrix: the paper's Algorithm 1 (sec. 3.2.2).

    Parameters
    ----------
    distances : Tensor or array, shape (N, N)
        Symmetric, non-negative, finite (e.g. :func:`torchmosaic.dtw.pairwise`).
    threshold : float
        Clusters merge while their average distance is strictly below it (> 0).
    method : {"algorithm1", "average"}
        ``"algorithm1"``: the paper's greedy passes (see the module docstring for the
        visiting order and distance updates). ``"average"``: scipy's average linkage cut at
        the threshold, as a reference (its history has a single level).

    Returns
    -------
    Clustering
    """
    if method not in ALGORITHMS:
        raise ValueError(f"method must be one of {ALGORITHMS}, got {method!r}")
    d = _check_distances(distances)
    threshold = _check_threshold(threshold)
    n = d.shape[0]
    if n == 0:
        raise ValueError("distances is empty; need at least one series")
    if method == "algorithm1":
        groups, history, levels = _algorithm1(d, threshold)
    else:  # "average"
        groups, history = _scipy_average(d, threshold)
        levels = [_relabel(groups, n)] if history else []
    labels = _relabel(groups, n)
    return Clustering(labels=labels, n_clusters=len(groups), history=history, levels=levels,
                      threshold=threshold, method=method, distances=d)


def threshold_from_groups(distances, groups, margin: float = 0.10) -> float:
    """The paper's threshold rule (sec. 4.3.1): the largest distance between two series of
    the same group (same setup and same cycle), times ``1 + margin`` (0.04 -> 0.044).

    Parameters
    ----------
    distances : Tensor or array, shape (N, N)
    groups : Tensor or sequence of int, shape (N,)
    margin : float
        Relative margin, >= 0.

    Returns
    -------
    float
    """
    d = _check_distances(distances)
    g = torch.as_tensor(groups).reshape(-1)
    if g.numel() != d.shape[0]:
        raise ValueError(f"groups has {g.numel()} entries but distances is "
                         f"{d.shape[0]}x{d.shape[0]}; pass one group id per series")
    if g.dtype.is_floating_point or g.dtype == torch.bool:
        raise ValueError(f"groups must hold integer ids, got dtype {g.dtype}")
    margin = float(margin)
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    same = (g[:, None] == g[None, :]) & ~torch.eye(g.numel(), dtype=torch.bool)
    if not bool(same.any()):
        raise ValueError("no group has two or more series; cannot derive a threshold")
    return float(d[same].max()) * (1.0 + margin)


def silhouette_score(distances, labels) -> float:
    """Mean silhouette (Rousseeuw, 1987) of a labeling from a precomputed distance matrix.

    For series i in cluster A: ``a(i)`` = mean distance to the other members of A, ``b(i)`` =
    the smallest mean distance to the members of another cluster, ``s(i) = (b - a) /
    max(a, b)``, and ``s(i) = 0`` for a series alone in its cluster (as scikit-learn's
    ``silhouette_score(..., metric="precomputed")``). Needs 2 <= n_clusters <= N - 1.
    """
    d = _check_distances(distances)
    lab = torch.as_tensor(labels).reshape(-1).long()
    n = d.shape[0]
    if lab.numel() != n:
        raise ValueError(f"labels has {lab.numel()} entries for {n} series")
    _, lab = torch.unique(lab, return_inverse=True)
    k = int(lab.max()) + 1 if n else 0
    if not 2 <= k <= n - 1:
        raise ValueError(f"the silhouette needs 2 to N-1 = {n - 1} clusters, got {k}")
    onehot = torch.nn.functional.one_hot(lab, k).to(torch.float64)  # (N, K)
    sizes = onehot.sum(0)
    sums = d @ onehot                                                # (N, K)
    own = sizes[lab]
    a = sums.gather(1, lab[:, None]).squeeze(1) / (own - 1).clamp_min(1)
    other = sums / sizes
    other.scatter_(1, lab[:, None], math.inf)
    b = other.min(1).values
    s = (b - a) / torch.maximum(a, b).clamp_min(1e-300)
    s = torch.where(own > 1, s, torch.zeros_like(s))
    return float(s.mean())


def _cut_silhouettes(d: np.ndarray, z: np.ndarray, top: int) -> dict:
    """Mean silhouette of every cut of the linkage tree ``z`` into k = 2..top clusters.

    The cut into k clusters is the partition after the first N - k merges of ``z`` (what
    ``fcluster(z, k, "maxclust")`` returns); where the merge heights on both sides of it tie
    there is no such cut (fcluster gives fewer clusters) and k is skipped. Instead of one
    O(N^2) silhouette per cut (O(N^3) over all cuts), the merges are replayed with running
    sums ``sums[i, c]`` of each series' distances to each cluster: a merge changes ``a(i)``
    only for the merged cluster's members, and ``b(i)`` only for the series whose nearest
    other cluster was one of the two merged (the merged cluster's mean distance is a
    weighted mean of theirs, never below the smaller), so each merge recomputes few rows.

    d : ndarray, shape (N, N); z : ndarray, shape (N - 1, 4). Returns {k: mean silhouette}.
    """
    n = d.shape[0]
    sums = d.copy()                                  # (N, C) summed distances to cluster slots
    sizes = np.ones(n)
    dead = np.zeros(n)                               # +inf on retired slots
    slot_of = np.arange(n)                           # cluster slot of each series
    members = [[i] for i in range(n)]
    slot_of_id = list(range(n))                      # linkage id -> slot
    everyone = np.arange(n)
    own = np.zeros(n)                                # a(i)
    other = np.empty(n)                              # b(i)
    nearest = np.empty(n, dtype=np.int64)            # the cluster slot giving b(i)
    silhouette = np.zeros(n)                         # s(i), 0 for a series alone

    def update_nearest(rows: np.ndarray) -> None:
        means = sums[rows] / sizes + dead            # (R, C)
        means[np.arange(rows.size), slot_of[rows]] = math.inf
        nearest[rows] = np.argmin(means, axis=1)
        other[rows] = means[np.arange(rows.size), nearest[rows]]

    def update_silhouette(rows: np.ndarray) -> None:
        a, b = own[rows], other[rows]
        with np.errstate(invalid="ignore"):  # b = inf at the last merge (one cluster left)
            s = (b - a) / np.maximum(np.maximum(a, b), 1e-300)
        silhouette[rows] = np.where(sizes[slot_of[rows]] > 1, s, 0.0)

    update_nearest(everyone)
    scores = {}
    for m in range(n - 1):
        p, q = slot_of_id[int(z[m, 0])], slot_of_id[int(z[m, 1])]
        sums[:, p] += sums[:, q]                     # q joins p's slot
        sizes[p] += sizes[q]
        dead[q] = math.inf
        members[p] += members[q]
        merged = np.asarray(members[p])
        slot_of[merged] = p
        slot_of_id.append(p)
        own[merged] = sums[merged, p] / (sizes[p] - 1)
        stale = np.flatnonzero((nearest == p) | (nearest == q))
        if stale.size:
            update_nearest(stale)
        update_silhouette(np.union1d(merged, stale))
        k = n - m - 1
        if 2 <= k <= top and z[m + 1, 2] > z[m, 2]:
            scores[k] = float(silhouette.mean())
    return scores


@dataclass(frozen=True)
class AutoThreshold:
    """Result of :func:`threshold_auto`.

    Attributes
    ----------
    threshold : float
        The clustering threshold (the geometric mean of the two merge heights around the
        chosen cut).
    n_clusters : int
        Clusters of the chosen cut of the average-linkage tree.
    silhouette : float
        Its mean silhouette (``nan`` when one cluster was chosen).
    scores : dict of int to float
        The mean silhouette of every cut tried, by number of clusters.
    """

    threshold: float
    n_clusters: int
    silhouette: float
    scores: dict


def threshold_auto(distances, *, max_clusters: int | None = None,
                   min_silhouette: float = 0.70) -> AutoThreshold:
    """An unsupervised clustering threshold: the cut of the dendrogram with the best silhouette.

    Algorithm 1's threshold rule (:func:`threshold_from_groups`) needs groups of series known
    to share a strategy (the paper's setups); a new data set has none. This rule needs no
    labels:

    1. build the average-linkage tree of the distance matrix (scipy's UPGMA, the globally
       greedy version of Algorithm 1's merges), merge heights ``h_1 <= ... <= h_{N-1}``;
    2. for every cut into k = 2 .. min(N - 1, max_clusters) clusters, compute the mean
       silhouette (Rousseeuw, 1987; :func:`silhouette_score`) of its labels;
    3. take the k with the largest mean silhouette (ties: the fewer clusters) and place the
       threshold between the two merge heights around that cut, at their geometric mean
       ``sqrt(h_{N-k} h_{N-k+1})``. Algorithm 1 then runs with that threshold; on data where
       Algorithm 1 and average linkage agree it finds the same k clusters;
    4. if even the best mean silhouette is below ``min_silhouette`` (0.70, the lower end
       of "a strong structure has been found" in Kaufman & Rousseeuw, *Finding Groups in
       Data*, 1990, ch. 2), the pool is taken as one cluster and the threshold is set above
       the last merge (``2 h_{N-1}``). Any pool of 3 or more series has some cut scoring
       0.3-0.6 (a Gaussian blob does), so a lower bar would always split. On LASA the
       single-shape files score 0.26-0.64 (one cluster each) and the multi-pattern pools
       0.92-0.99; the bottle data scores 0.91-0.93 over 10 seeds.

    The simpler "largest relative gap in the merge heights" was tried first and rejected:
    on the default bottle data its largest ratio (5.4) is the last merge, so it finds 2
    modules, while Table 2 (and the paper's rule) has 3 (ratio 4.8 at that cut); the
    silhouette finds 3 (0.915 against 0.847 for 2). docs/lasa.md gives the measurements.
    On random pools of 6 LASA shapes it was not tuned on (``benchmarks/label_free.py``) it
    merges two close shapes (JShape with JShape_2, CShape with Sharpc) in about one pool in
    eight: a whole pool's mean silhouette favours merging such twins.

    Parameters
    ----------
    distances : Tensor or array, shape (N, N)
    max_clusters : int, optional
        Largest number of clusters tried (default N - 1).
    min_silhouette : float
        Below this best mean silhouette the pool is one cluster (0 never gives one cluster).

    Returns
    -------
    AutoThreshold
    """
    from scipy.cluster.hierarchy import linkage
    from scipy.spatial.distance import squareform

    d = _check_distances(distances)
    n = d.shape[0]
    if n < 3:
        raise ValueError(f"threshold=auto needs at least 3 series to compare cuts, got {n}; "
                         "set a fixed cluster.threshold")
    top = n - 1 if max_clusters is None else int(max_clusters)
    if top < 2:
        raise ValueError(f"max_clusters must be >= 2, got {max_clusters!r}")
    top = min(top, n - 1)
    z = linkage(squareform(d.numpy(), checks=False), method="average")
    heights = np.maximum.accumulate(z[:, 2])  # UPGMA heights are monotone; guard rounding
    scores = _cut_silhouettes(d.numpy(), z, top)
    if not scores:
        raise ValueError("no cut of the dendrogram could be scored (all merge heights tied); "
                         "set a fixed cluster.threshold")
    best = max(scores, key=lambda k: (scores[k], -k))
    if scores[best] < min_silhouette:
        last = float(heights[-1])
        return AutoThreshold(threshold=2.0 * last if last > 0 else 1.0, n_clusters=1,
                             silhouette=float("nan"), scores=scores)
    low, high = float(heights[n - best - 1]), float(heights[n - best])
    threshold = math.sqrt(low * high) if low > 0 else 0.5 * high
    return AutoThreshold(threshold=threshold, n_clusters=best, silhouette=scores[best],
                         scores=scores)


def adjusted_rand_index(a, b) -> float:
    """Adjusted Rand index (Hubert & Arabie, 1985) between two labelings of N items.

    a, b : Tensor or sequence of int, shape (N,). Returns a float, 1 for identical partitions.
    """
    a = torch.as_tensor(a).reshape(-1).long()
    b = torch.as_tensor(b).reshape(-1).long()
    if a.numel() != b.numel():
        raise ValueError(f"labelings have different lengths: {a.numel()} and {b.numel()}")
    n = a.numel()
    if n < 2:
        return 1.0
    _, ai = torch.unique(a, return_inverse=True)
    _, bi = torch.unique(b, return_inverse=True)
    table = torch.zeros(int(ai.max()) + 1, int(bi.max()) + 1, dtype=torch.float64)
    table.index_put_((ai, bi), torch.ones(n, dtype=torch.float64), accumulate=True)

    def comb2(t):
        return (t * (t - 1) / 2).sum()

    sum_ij = comb2(table)
    sum_a = comb2(table.sum(1))
    sum_b = comb2(table.sum(0))
    total = n * (n - 1) / 2
    expected = sum_a * sum_b / total
    max_index = (sum_a + sum_b) / 2
    if float(max_index - expected) == 0.0:  # both trivial partitions (all one / all singletons)
        return 1.0
    return float((sum_ij - expected) / (max_index - expected))
