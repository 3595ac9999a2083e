"""The bottle's own figures: Fig. 4 (profiles per cluster), Fig. 7 (an aligned
demonstration) and Table 2 (the clustering by setup and phase), plus the run's set of
figures. Matplotlib (Agg), pure functions."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

__all__ = ["demonstration_figure", "profiles_figure", "table2_markdown", "group_name"]


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def group_name(segment) -> str:
    """A segment's group in the heatmap and the dendrogram: its setup and the paper's phase,
    ``"b4c3 I"`` (the first turning cycle, which breaks the seal) or ``"b4c3 II"`` (the later
    cycles), as in Table 2."""
    return f"{segment.setup} {'I' if int(segment.phase) == 1 else 'II'}"


def demonstration_figure(aligned, *, n_cycles: int = 4) -> Figure:
    """One aligned demonstration: torque, grip and angle over time (the paper's Fig. 7).

    The first turning cycle (phase I) is shaded blue and the later ones (phase II) green,
    as in the paper.

    Parameters
    ----------
    aligned : AlignedRecording
        With ``t``, ``torque``, ``grip``, ``angle`` (each shape (T,)) and ``cycles`` (index
        ranges ``[start, stop)`` of the turning cycles).
    n_cycles : int
        Cycles shaded (the ones the segments keep).
    """
    t = _np(aligned.t)
    rows = (("torque", "torque (N·m)"), ("grip", "grip force (N)"), ("angle", "cap angle (rad)"))
    cycles = list(aligned.cycles)[:n_cycles]
    fig = Figure(figsize=(10, 6.5))
    axes = fig.subplots(3, 1, sharex=True)
    for ax, (attr, label) in zip(axes, rows):
        ax.plot(t, _np(getattr(aligned, attr)), color="black", lw=0.9)
        for c, (start, stop) in enumerate(cycles):
            phase_one = c == 0
            ax.axvspan(t[start], t[min(stop, len(t)) - 1],
                       color="tab:blue" if phase_one else "tab:green", alpha=0.18, lw=0,
                       label=("phase I (cycle 1)" if phase_one else "phase II (cycles 2-"
                              f"{len(cycles)})") if c <= 1 else None)
        ax.set_ylabel(label)
    for c, (start, stop) in enumerate(cycles):
        axes[0].text(0.5 * (t[start] + t[min(stop, len(t)) - 1]), 1.0, f"{c + 1}",
                     transform=axes[0].get_xaxis_transform(), ha="center", va="bottom",
                     fontsize=8)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since the last synchronisation tap (s)")
    fig.suptitle(f"Aligned demonstration {aligned.setup} repetition {aligned.repetition}: "
                 "turning cycles shaded by phase")
    fig.tight_layout()
    return fig


def profiles_figure(segments: Sequence, labels, *, rate: float = 100.0) -> Figure:
    """Torque, grip and angle against time, one column per cluster (paper Fig. 4).

    Parameters
    ----------
    segments : sequence of objects with 1-D ``angle``, ``torque``, ``grip``
    labels : shape (N,), cluster of each segment
    """
    lab = _np(labels).astype(int)
    clusters = sorted(set(lab.tolist()))
    fig = Figure(figsize=(4.2 * len(clusters), 7.5))
    axes = np.asarray(fig.subplots(3, len(clusters), sharex="col", squeeze=False))
    rows = (("torque", "torque (N·m)"), ("grip", "grip force (N)"), ("angle", "angle (rad)"))
    for c_idx, c in enumerate(clusters):
        members = [i for i in range(len(lab)) if lab[i] == c]
        for r_idx, (attr, ylabel) in enumerate(rows):
            ax = axes[r_idx, c_idx]
            for i in members:
                y = _np(getattr(segments[i], attr))
                ax.plot(np.arange(len(y)) / rate, y, lw=0.6, alpha=0.6)
            if c_idx == 0:
                ax.set_ylabel(ylabel)
            if r_idx == 0:
                ax.set_title(f"cluster {c + 1} ({len(members)} series)")
            if r_idx == 2:
                ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def table2_markdown(segments: Sequence, labels) -> str:
    """The clustering in the layout of the paper's Table 2, as markdown.

    Rows: bottle x phase; columns: caps c1-c4. A cell names the cluster of that setup and
    phase (the majority over its repetitions and cycles, with the split when mixed). The
    setup name is shown in the phase I row, as in the paper.

    Parameters
    ----------
    segments : sequence of objects with ``bottle``, ``cap``, ``phase``, ``setup``
    labels : shape (N,)
    """
    lab = _np(labels).astype(int)
    cells: dict[tuple[str, int, str], Counter] = defaultdict(Counter)
    for seg, c in zip(segments, lab):
        cells[(seg.bottle, int(seg.phase), seg.cap)][int(c) + 1] += 1
    bottles = sorted({seg.bottle for seg in segments})
    caps = sorted({seg.cap for seg in segments} | {"c1", "c2", "c3", "c4"})
    lines = ["| Bottle | Phase | " + " | ".join(f"Cap {c[1:]}" for c in caps) + " |",
             "|---|---|" + "---|" * len(caps)]
    for bottle in bottles:
        for phase in (1, 2):
            row = []
            for cap in caps:
                count = cells.get((bottle, phase, cap))
                if not count:
                    row.append("")
                    continue
                ranked = count.most_common()
                text = f"Cluster {ranked[0][0]}"
                if len(ranked) > 1:
                    text += " (" + ", ".join(f"{k}: {n}" for k, n in ranked) + ")"
                if phase == 1:
                    text = f"({bottle}{cap}) " + text
                row.append(text)
            lines.append(f"| {bottle if phase == 1 else ''} | {'I' if phase == 1 else 'II'} | "
                         + " | ".join(row) + " |")
    sizes = Counter(int(c) + 1 for c in lab)
    lines.append("")
    lines.append("Cluster sizes: " + ", ".join(f"cluster {k}: {sizes[k]} series"
                                               for k in sorted(sizes)))
    return "\n".join(lines) + "\n"
