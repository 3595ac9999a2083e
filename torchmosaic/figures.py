"""The paper's figures from results: matplotlib (Agg), pure functions, no state.

Each ``*_figure`` function returns a new :class:`matplotlib.figure.Figure` (the caller saves
it, logs it to TensorBoard, and closes it). The figures of one task alone (the bottle's
Fig. 4, Fig. 7 and Table 2) are in that task's folder, :mod:`torchmosaic.tasks.bottle.figures`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

__all__ = [
    "write_figures",
    "dtw_heatmap_figure",
    "dendrogram_figure",
    "bic_figure",
    "episode_profiles_figure",
    "responsibility_figure",
    "save_figure",
    "series_groups",
    "group_runs",
    "dendrogram_tree",
    "CLUSTER_COLORS",
    "ABOVE_THRESHOLD_COLOR",
]


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def save_figure(fig: Figure, path, *, writer=None, tag: str | None = None) -> None:
    """Save ``fig`` as a PNG atomically; with ``writer``, log the same pixels as ``tag``."""
    from torchmosaic._io import write_png

    write_png(fig, path, writer=writer, tag=tag, dpi=110, bbox_inches="tight")


def write_figures(makers: dict, run_dir, writer=None) -> list[str]:
    """Make, save (``<run_dir>/<name>.png``, atomically) and log each figure.

    Parameters
    ----------
    makers : dict of str to callable
        Figure name -> a function of no arguments returning a Figure.
    run_dir : path
    writer : torch.utils.tensorboard.SummaryWriter, optional
        Also logs each figure as ``figures/<name>``.

    Returns
    -------
    list of str
        The file names written, in order.
    """
    from pathlib import Path

    written = []
    for name, make in makers.items():
        fig = make()
        save_figure(fig, Path(run_dir) / f"{name}.png", writer=writer, tag=f"figures/{name}")
        written.append(f"{name}.png")
    return written


def series_groups(series: Sequence) -> list[str]:
    """The group of each series, by which the heatmap and the dendrogram label their axes.

    A string (an episode's name, or the group a task gives it) is the group itself;
    anything else (a plain ``(states, actions)`` episode) is ``"episode <i>"``, its index
    in ``series``. A task gives its own names through
    :attr:`torchmosaic.pipeline.EpisodeSet.group_names` (the bottle: ``"b4c3 I"``).

    Parameters
    ----------
    series : sequence of names or episodes, length N

    Returns
    -------
    list of str, length N
    """
    return [item if isinstance(item, str) else f"episode {i}" for i, item in enumerate(series)]


def group_runs(groups: Sequence[str]) -> list[tuple[int, int, str]]:
    """Runs of equal consecutive groups: ``(start, stop, group)``, ``stop`` exclusive."""
    runs: list[tuple[int, int, str]] = []
    for i, group in enumerate(groups):
        if runs and runs[-1][2] == group:
            runs[-1] = (runs[-1][0], i + 1, group)
        else:
            runs.append((i, i + 1, group))
    return runs


def _label_groups(ax, groups: Sequence[str], axis: str, positions=None, fontsize: float = 7,
                  clusters: Sequence[int] | None = None) -> None:
    """One tick label per run of equal groups (at its centre) instead of one per item.

    A run of several series is labelled ``"<group> (<count>)"``. A group that several
    clusters share (its series sit in several runs) also names the run's cluster, so that
    no two ticks read the same.
    """
    positions = np.arange(len(groups)) if positions is None else np.asarray(positions)
    runs = group_runs(groups)
    repeated = {g for g, n in Counter(g for _, _, g in runs).items() if n > 1}
    ticks = [(positions[a] + positions[b - 1]) / 2 for a, b, _ in runs]
    names = []
    for a, b, g in runs:
        parts = ([f"cluster {int(clusters[a]) + 1}"] if g in repeated and clusters is not None
                 else []) + ([str(b - a)] if b - a > 1 else [])
        names.append(f"{g} ({', '.join(parts)})" if parts else g)
    if axis == "x":
        ax.set_xticks(ticks, names, rotation=90, fontsize=fontsize)
    else:
        ax.set_yticks(ticks, names, fontsize=fontsize)


def dtw_heatmap_figure(distances, labels, groups: Sequence[str], *,
                       threshold: float | None = None) -> Figure:
    """Pairwise distances ordered by cluster (paper Fig. 8).

    Parameters
    ----------
    distances : Tensor or array, shape (N, N)
    labels : Tensor or array, shape (N,)
        Cluster of each series.
    groups : sequence of str, length N
        The group of each series (:func:`series_groups`: ``"b4c3 I"``, ``"Angle"``...).
        Within a cluster the series are ordered by group, and the axes carry one label per
        group (with the cluster, where a group is split between clusters).
    """
    d = _np(distances)
    lab = _np(labels).astype(int)
    groups = list(groups)
    if len(groups) != len(lab):
        raise ValueError(f"groups has {len(groups)} entries for {len(lab)} series; pass one "
                         "group per series (figures.series_groups)")
    group_rank = {g: k for k, g in enumerate(dict.fromkeys(groups))}
    # by cluster, then by group, so each group is labelled once per cluster
    order = np.lexsort((np.arange(len(lab)), [group_rank[g] for g in groups], lab))
    fig = Figure(figsize=(9, 8))
    ax = fig.subplots()
    image = ax.imshow(d[np.ix_(order, order)], cmap="viridis", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="distance (path-normalized)")
    bounds = np.flatnonzero(np.diff(lab[order])) + 0.5
    for b in bounds:
        ax.axhline(b, color="white", lw=1.2)
        ax.axvline(b, color="white", lw=1.2)
    ordered = [groups[i] for i in order]
    _label_groups(ax, ordered, "x", clusters=lab[order])
    _label_groups(ax, ordered, "y", clusters=lab[order])
    title = "Pairwise soft-DTW distances, ordered by cluster"
    if threshold is not None:
        title += f" (threshold {threshold:.3g})"
    ax.set_title(title)
    return fig


#: Link colours of the clusters below the threshold: matplotlib's tab10 without its grey
#: (scipy's default palette includes it, so a sixth cluster looked unclustered).
CLUSTER_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                  "#e377c2", "#bcbd22", "#17becf")
#: Colour of the links at or above the threshold (a grey no cluster has).
ABOVE_THRESHOLD_COLOR = "#737373"


def _link_colors(z: np.ndarray, threshold: float) -> dict[int, str]:
    """The colour of every link (scipy id ``N + row``) of the linkage ``z``, shape (N-1, 4).

    A link below ``threshold`` takes the colour of its cluster, the topmost link below the
    threshold above it; clusters take :data:`CLUSTER_COLORS` in turn from left to right
    (scipy's leaf order: the first child of each row on the left), so neighbours differ.
    Links at or above the threshold are :data:`ABOVE_THRESHOLD_COLOR`.
    """
    n = len(z) + 1
    colors: dict[int, str] = {}
    next_color = 0
    stack: list[tuple[int, str | None]] = [(2 * n - 2, None)]  # (node, its cluster's colour)
    while stack:
        node, inherited = stack.pop()
        if node < n:
            continue
        row = z[node - n]
        if row[2] >= threshold:
            color, inherited = ABOVE_THRESHOLD_COLOR, None
        elif inherited is None:
            color = inherited = CLUSTER_COLORS[next_color % len(CLUSTER_COLORS)]
            next_color += 1
        else:
            color = inherited
        colors[node] = color
        stack.append((int(row[1]), inherited))
        stack.append((int(row[0]), inherited))  # popped first: the left subtree
    return colors


def dendrogram_tree(linkage, threshold: float | None = None, ax=None) -> dict:
    """scipy's ``dendrogram`` of ``linkage`` with cluster colours that are never the grey of
    the links above the threshold.

    Parameters
    ----------
    linkage : array, shape (N-1, 4)
        scipy's linkage format (e.g. :meth:`torchmosaic.cluster.Clustering.to_linkage`).
    threshold : float, optional
        Links below it are coloured by cluster (default: scipy's, 0.7 times the largest
        merge height).
    ax : matplotlib Axes, optional
        Where to draw; without it nothing is drawn.

    Returns
    -------
    dict
        scipy's output (``leaves``, ``color_list``, ``leaves_color_list``, ...).
    """
    from scipy.cluster.hierarchy import dendrogram

    z = _np(linkage).astype(float)
    cut = float(threshold) if threshold is not None else 0.7 * float(z[:, 2].max())
    colors = _link_colors(z, cut)
    # Algorithm 1 merges need not be monotonic; dendrogram draws them as given
    return dendrogram(z, no_labels=True, ax=ax, no_plot=ax is None, color_threshold=cut,
                      link_color_func=colors.__getitem__,
                      above_threshold_color=ABOVE_THRESHOLD_COLOR)


def dendrogram_figure(linkage, groups: Sequence[str], *, threshold: float | None = None,
                      log_scale: bool = True) -> Figure:
    """The merge tree of the clustering (scipy linkage format, shape (N-1, 4)).

    The merge heights span orders of magnitude (same-setup merges near 1e-3, the last
    merge across strategies near 1), so the height axis is logarithmic by default, and the
    clustering threshold is drawn across it. The leaves are labelled by group, once per run
    of a group; the links below the threshold are coloured by cluster
    (:func:`dendrogram_tree`).

    Parameters
    ----------
    linkage : array, shape (N-1, 4)
    groups : sequence of str, length N
        The group of each series (:func:`series_groups`).
    threshold : float, optional
        Drawn as a dashed line; merges below it are coloured by cluster.
    log_scale : bool
        Logarithmic height axis (default) or linear.
    """
    z = _np(linkage).astype(float)
    fig = Figure(figsize=(12, 5.5))
    ax = fig.subplots()
    if len(z):
        tree = dendrogram_tree(z, threshold, ax=ax)
        leaves = tree["leaves"]
        # scipy puts leaf k at x = 5 + 10 k
        _label_groups(ax, [groups[i] for i in leaves], "x",
                      positions=5 + 10 * np.arange(len(leaves)))
        if log_scale:
            heights = z[:, 2][z[:, 2] > 0]
            if heights.size:
                low = float(heights.min()) / 2.0
                high = max(float(heights.max()), threshold or 0.0) * 2.0
                ax.set_yscale("log", nonpositive="clip")
                ax.set_ylim(low, high)
                ax.grid(True, axis="y", which="both", lw=0.3, alpha=0.5)
    if threshold is not None:
        ax.axhline(threshold, color="red", ls="--", lw=1.2, label=f"threshold {threshold:.3g}")
        ax.legend(loc="upper left")
    ax.set_ylabel("merge height: average distance" + (" (log scale)" if log_scale else ""))
    ax.set_title("Dendrogram: Algorithm 1 merges below the threshold, average linkage above it")
    return fig


_CRITERION_LABELS = {
    "bic": "BIC",
    "aic": "AIC",
    "bic_effective": "BIC, effective sample size",
    "heldout": "held-out -2 log-likelihood",
}


def bic_figure(curves: Sequence[Mapping[str, Mapping[int, float]]],
               names: Sequence[str] | None = None, *, criterion: str = "bic") -> Figure:
    """The selection criterion against the number of Gaussians per module (paper Fig. 9).

    Each curve marks its minimum (the chosen K) with a filled marker and a dotted line, and
    the legend gives that K and the criterion's value there.

    Parameters
    ----------
    curves : sequence of {"forward": {K: score}, "inverse": {K: score}}
        The criterion per candidate (lower is better), as ``select_n_components`` returns.
    names : sequence of str, optional
    criterion : str
        The criterion's name (``model.selection``), shown in the title and the axis label.
    """
    label = _CRITERION_LABELS.get(criterion, criterion)
    n = len(curves)
    fig = Figure(figsize=(4.2 * n, 3.6))
    axes = np.atleast_1d(fig.subplots(1, n))
    for j, (ax, curve) in enumerate(zip(axes, curves)):
        for kind, marker in (("forward", "o"), ("inverse", "s")):
            if kind not in curve:
                continue
            ks = sorted(int(k) for k in curve[kind])
            values = [curve[kind][k] if k in curve[kind] else curve[kind][str(k)] for k in ks]
            at = int(np.argmin(values))
            best = ks[at]
            line, = ax.plot(ks, values, marker=marker, ms=3,
                            label=f"{kind}: K={best} (min {values[at]:.4g})")
            ax.plot([best], [values[at]], marker=marker, ms=8, color=line.get_color(),
                    markeredgecolor="black")
            ax.axvline(best, color=line.get_color(), ls=":", lw=1)
        ax.set_xlabel("number of Gaussians K")
        ax.set_ylabel(label)
        ax.set_title(names[j] if names else f"cluster {j + 1}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"Number of Gaussians chosen by model.selection={criterion} ({label}; "
                 "lower is better)", fontsize=10)
    fig.tight_layout()
    return fig


def episode_profiles_figure(episodes: Sequence, labels, task, *, rate: float = 100.0
                            ) -> Figure:
    """Every channel of a task against time, one column per cluster (Fig. 4 for any task).

    Parameters
    ----------
    episodes : sequence of (states (T_i, d_s), actions (T_i, d_a))
    labels : shape (N,), cluster of each episode
    task : torchmosaic.task.Task
        Names and units of the channels; the rows are the actions, then the states.
    rate : float
        Samples per second.
    """
    lab = _np(labels).astype(int)
    clusters = sorted(set(lab.tolist()))
    episodes = task.episodes(episodes)
    channels = ([("action", j, n, u) for j, (n, u) in
                 enumerate(zip(task.action_names, task.action_units))]
                + [("state", j, n, u) for j, (n, u) in
                   enumerate(zip(task.state_names, task.state_units))])
    fig = Figure(figsize=(4.2 * len(clusters), 2.5 * len(channels)))
    axes = np.asarray(fig.subplots(len(channels), len(clusters), sharex="col", squeeze=False))
    for c_idx, c in enumerate(clusters):
        members = [i for i in range(len(lab)) if lab[i] == c]
        for r_idx, (kind, j, name, unit) in enumerate(channels):
            ax = axes[r_idx, c_idx]
            for i in members:
                y = _np(episodes[i][1 if kind == "action" else 0][:, j])
                ax.plot(np.arange(len(y)) / rate, y, lw=0.6, alpha=0.6)
            if c_idx == 0:
                ax.set_ylabel(f"{name} ({unit})" if unit else name)
            if r_idx == 0:
                ax.set_title(f"cluster {c + 1} ({len(members)} series)")
            if r_idx == len(channels) - 1:
                ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def responsibility_figure(responsibilities: Sequence, names: Sequence[str],
                          module_names: Sequence[str], *, rate: float = 100.0,
                          max_panels: int = 12) -> Figure:
    """Held-out responsibility traces, one panel per segment.

    Parameters
    ----------
    responsibilities : sequence of arrays, each shape (T_i, K)
    names : sequence of str, one per trace (e.g. the segment label and its cluster)
    module_names : sequence of str, length K
    """
    count = min(len(responsibilities), max_panels)
    cols = 3
    rows = max(1, int(np.ceil(count / cols)))
    fig = Figure(figsize=(4.3 * cols, 2.2 * rows))
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, resp, name in zip(axes, responsibilities[:count], names[:count]):
        r = _np(resp)
        t = np.arange(r.shape[0]) / rate
        for k in range(r.shape[1]):
            ax.plot(t, r[:, k], lw=1, label=module_names[k])
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("time (s)", fontsize=7)
    for ax in axes[count:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6, loc="center right")
    fig.suptitle("Held-out responsibilities (filtered)")
    fig.tight_layout()
    return fig
