"""The LASA handwriting task: modules found without labels, MOSAIC reproductions online.

``python -m torchmosaic.train +exp=lasa`` runs :func:`train_lasa` (no Hydra here; the app
passes the composed config). With ``s`` = 2-D position (mm) and ``a`` = 2-D velocity (mm/s)
of the LASA demonstrations (:mod:`torchmosaic.data.lasa`, the task :data:`LASA`):

1. **module discovery** on the pool of all demonstrations of ``lasa.shapes``, without
   labels: the pairwise soft-DTW matrix of ``[x, y, vx, vy] / lasa.scale`` and Algorithm 1
   with ``cluster.threshold`` (``auto`` in ``conf/exp/lasa.yaml``:
   :func:`torchmosaic.cluster.threshold_auto`; a number; or ``null``, the paper's rule with
   each *file* as a setup). The adjusted Rand index against the pattern labels scores it;
2. **models**: per cluster, a forward GMM over ``(s_t, s_{t-1}, a_{t-1})`` (6-D) and an
   inverse GMM over ``(s_t, s*_{t+1}, a_{t-1}, a_t)`` (8-D), on the training
   demonstrations (all but ``lasa.heldout_index`` of each pattern), plus the cluster's
   reference trajectory; and the single-module baseline, one pair over all patterns;
3. **reproduction**: each held-out demonstration is reproduced online from its start
   point: :meth:`~torchmosaic.mosaic.MosaicMixer.step` in a loop that feeds back its own
   state, ``s_{t+1} = s_t + a_t / rate`` (the commanded velocity integrated), from rest
   (``s_{-1} = s_0``, ``a_{-1} = 0``), for as many steps as the demonstration has. The
   desired next state is the mixer's ``desired`` rule (``progress``: each module's
   reference increment at its reference sample nearest to ``s_t``, blended by the
   responsibilities). Three controllers: MOSAIC (blend), the single GMR, hard switching;
4. **metrics**: per held-out demonstration and controller, the DTW distance and the swept
   error area to the demonstration (:mod:`torchmosaic.reproduction`) and the distance of
   the end point to the target (the origin).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchmosaic.cluster import Clustering, adjusted_rand_index
from torchmosaic.data.lasa import LASA, LasaDemo, load_shapes
from torchmosaic.reproduction import dtw_distance, swept_error_area
from torchmosaic.task import check_heldout_split

__all__ = ["LasaRun", "check_shapes", "discover", "split_heldout", "reproduce", "run_lasa",
           "lasa_metrics", "lasa_figures", "train_lasa", "CONTROLLERS"]

log = logging.getLogger("torchmosaic")

CONTROLLERS = ("mosaic", "single", "single_pooled", "hard_switch", "own_module", "gmr_policy")
"""The reproductions compared: the MOSAIC blend, the single forward/inverse pair over all
patterns (the bottle's single baseline: its desired next state follows its own reference,
the barycenter of all patterns), ``single_pooled``: the same pair with MOSAIC's references
instead (the increment at the nearest sample of any module's reference, so that it has the
same information as MOSAIC and only the modules differ), hard switching, ``own_module``: the held-out
demonstration's own cluster's module alone (a reference: the error with perfect
responsibilities), and ``gmr_policy``: the LASA literature's GMR baseline, one GMM over
``(s, a)`` of all training demonstrations of all patterns and ``a_t = E[a | s_t]``
(no modules, no reference trajectory)."""


@dataclass
class LasaRun:
    """Everything :func:`run_lasa` produces."""

    demos: list
    distances: Tensor
    threshold: float
    threshold_rule: str
    clustering: Clustering
    ari: float
    train: list
    heldout: list
    modules: list
    fits: list
    single: object
    single_fit: dict
    controllers: dict
    paths: dict = field(default_factory=dict)            # name -> list of (T, 2) Tensors
    responsibilities: dict = field(default_factory=dict)  # name -> list of (T-1, K) arrays
    stage_seconds: dict = field(default_factory=dict)
    policy_fit: dict = field(default_factory=dict)


def episodes_of(demos: Sequence[LasaDemo]) -> list[tuple[Tensor, Tensor]]:
    """``(states, actions)`` of each demonstration."""
    return [(d.states, d.actions) for d in demos]


def pattern_labels(demos: Sequence[LasaDemo]) -> list[int]:
    """Pattern label of each demonstration as an integer (sorted label names)."""
    names = sorted({d.label for d in demos})
    return [names.index(d.label) for d in demos]


def discover(demos: Sequence[LasaDemo], cluster, scale) -> tuple[Tensor, float, str, Clustering]:
    """Module discovery on the pool, without labels (unless ``cluster.threshold`` is None).

    Returns
    -------
    distances : Tensor, shape (N, N)
    threshold : float
    rule : str
        ``"auto"``, ``"fixed"`` or ``"paper (files as setups)"``.
    clustering : Clustering
    """
    from torchmosaic.pipeline import discover_task_modules

    files = sorted({d.shape for d in demos})
    groups = torch.as_tensor([files.index(d.shape) for d in demos])
    distances, threshold, clustering = discover_task_modules(
        episodes_of(demos), LASA, cluster, groups=groups, scale=scale,
        names=[_demo_name(d) for d in demos])
    rule = ("auto" if cluster.threshold == "auto" else "fixed" if cluster.threshold is not None
            else "paper (files as setups)")
    return distances, threshold, rule, clustering


def split_heldout(demos: Sequence[LasaDemo], heldout_index: int) -> tuple[list[int], list[int]]:
    """Training and held-out indices: demonstration ``heldout_index`` of each pattern.

    A held-out demonstration is never trained on, not even as a copy under another file
    (:func:`torchmosaic.task.check_heldout_split`)."""
    train, held = [], []
    for label in dict.fromkeys(d.label for d in demos):
        members = [i for i, d in enumerate(demos) if d.label == label]
        if len(members) < 2:
            raise ValueError(f"pattern {label} has {len(members)} demonstration(s); holding "
                             "one out needs at least 2")
        try:
            out = members[heldout_index]
        except IndexError:
            raise IndexError(f"heldout_index={heldout_index} is out of range for pattern "
                             f"{label} ({len(members)} demonstrations); use -1 (the last)"
                             ) from None
        held.append(out)
        train.extend(i for i in members if i != out)
    check_heldout_split(episodes_of(demos), train, held, [_demo_name(d) for d in demos])
    return sorted(train), held


def reproduce(mixer, demo: LasaDemo) -> tuple[Tensor, np.ndarray]:
    """Reproduce ``demo`` online from its start point with ``mixer.step`` in a loop.

    The loop feeds back its own state: ``s_{t+1} = s_t + a_t * dt``, from rest
    (``s_{-1} = s_0``, ``a_{-1} = 0``), ``len(demo) - 1`` steps.

    Returns
    -------
    path : Tensor, shape (T, 2)
    responsibilities : ndarray, shape (T - 1, K)
    """
    dt = demo.dt
    s = demo.states[0].to(torch.float64).clone()
    s_prev = s.clone()
    a_prev = torch.zeros(2, dtype=torch.float64)
    mixer.reset()
    path, resp = [s.clone()], []
    for _ in range(len(demo) - 1):
        action, lam = mixer.step(s, s_prev, a_prev)
        s_prev, a_prev = s, action
        s = s + action * dt
        path.append(s.clone())
        resp.append(lam.numpy())
    return torch.stack(path), np.asarray(resp).reshape(len(demo) - 1, -1)


class PooledReference:
    """A one-module mixer whose desired next state comes from several modules' references.

    ``s*_{t+1} = s_t + v``, where ``v`` is the reference increment at the sample nearest to
    ``s_t`` among all the given modules' references (MOSAIC's own rule for ``d_s > 1``, but
    without responsibilities). With the single pair this is the fair single baseline: it
    sees the same reference trajectories as MOSAIC.
    """

    n_modules = 1

    def __init__(self, mixer, modules) -> None:
        self.mixer = mixer
        d_s = mixer.d_s
        self.states = torch.cat([m.reference[:, :d_s] for m in modules]).to(torch.float64)
        self.increments = torch.cat([m.reference_increments for m in modules]).to(torch.float64)

    def reset(self) -> None:
        self.mixer.reset()

    def step(self, s_t, s_prev, a_prev):
        s = torch.as_tensor(s_t, dtype=torch.float64)
        nearest = (s - self.states).pow(2).sum(-1).argmin()
        return self.mixer.step(s_t, s_prev, a_prev, s_next_desired=s + self.increments[nearest])


class GMRPolicy:
    """``a_t = E[a | s_t]`` by GMR from one GMM over ``(s, a)``: the autonomous-dynamics
    baseline of the LASA literature (velocity as a function of position), with the mixer's
    ``reset`` / ``step`` interface for :func:`reproduce`."""

    n_modules = 1

    def __init__(self, gmm):
        self.gmm = gmm
        self.regression = gmm.condition([0, 1], [2, 3])

    def reset(self) -> None:
        pass

    def step(self, s_t, s_prev, a_prev):
        mean = self.regression(torch.as_tensor(s_t, dtype=torch.float64).reshape(1, 2)).mean
        return mean[0].to(torch.float64), torch.ones(1, dtype=torch.float64)


def fit_gmr_policy(demos: Sequence[LasaDemo], indices: Sequence[int], model, *, seed: int = 0
                   ) -> tuple[GMRPolicy, dict]:
    """:class:`GMRPolicy` on the demonstrations ``indices``, the number of Gaussians by BIC
    over ``model.single_candidates``."""
    from torchmosaic.gmm import select_n_components

    x = torch.cat([torch.cat([demos[i].states, demos[i].actions], 1) for i in indices])
    gmm, bic = select_n_components(x.to(torch.float64), list(model.single_candidates),
                                   criterion="bic", reg_covar=float(model.reg_covar),
                                   max_iter=int(model.max_iter), tol=float(model.tol),
                                   n_init=int(model.n_init), seed=int(seed),
                                   patience=model.selection_patience)
    return GMRPolicy(gmm), {"n_components": int(gmm.n_components),
                            "bic": {str(k): float(v) for k, v in bic.items()}}


def check_shapes(lasa_cfg) -> None:
    """Check ``lasa.shapes`` against the LASA files, before a run writes anything.

    :func:`torchmosaic.config.validate` checks the keys' form without importing the
    loader; this names a missing optional dependency or a misspelt file (and the nearest
    one) as a config error.
    """
    import difflib

    from torchmosaic.config import ConfigError
    from torchmosaic.data.lasa import LasaUnavailableError, shape_names

    try:
        known = shape_names()
    except LasaUnavailableError as error:
        raise ConfigError(f"config key 'task.name': {error}", key="task.name",
                          fix='pip install "torchmosaic[lasa]"') from None
    for name in lasa_cfg.shapes:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            fix = f"set lasa.shapes=[{close[0] if close else known[0]}]"
            raise ConfigError(f"config key 'lasa.shapes': LASA has no file {name!r} (its 30 "
                              f"files: {known}); {fix}", key="lasa.shapes", fix=fix)


def _load_pool(lasa_cfg) -> list[LasaDemo]:
    """The demonstrations of ``lasa.shapes`` at ``lasa.rate``; the loader's errors in the
    command line's words."""
    from torchmosaic.config import ConfigError

    check_shapes(lasa_cfg)
    try:
        return load_shapes(list(lasa_cfg.shapes), rate=lasa_cfg.rate)
    except ValueError as error:        # the rate: (0, 1000] Hz
        raise ConfigError(f"config key 'lasa.rate': {error}", key="lasa.rate",
                          fix="set lasa.rate=25") from None


def run_lasa(cfg, *, progress: bool = False) -> LasaRun:
    """The whole LASA run on a plain :class:`~torchmosaic.config.Config`."""
    from torchmosaic.config import ConfigError
    from torchmosaic.pipeline import clusters_without_training, fit_task_modules, make_task_mixer

    stages = {}
    start = time.perf_counter()
    lasa_cfg = cfg.lasa
    demos = _load_pool(lasa_cfg)
    try:
        train, held = split_heldout(demos, int(lasa_cfg.heldout_index))
    except IndexError as error:        # the library's check, in the command line's words
        raise ConfigError(f"config key 'lasa.heldout_index': {error}", key="lasa.heldout_index",
                          fix="set lasa.heldout_index=-1 (the last demonstration of each "
                              "pattern)") from None
    stages["data"] = time.perf_counter() - start

    start = time.perf_counter()
    scale = torch.as_tensor(list(lasa_cfg.scale), dtype=torch.float64)
    distances, threshold, rule, clustering = discover(demos, cfg.cluster, scale)
    ari = adjusted_rand_index(clustering.labels, pattern_labels(demos))
    log.info("cluster: threshold %.4g (%s) -> %d modules for %d patterns, ARI %.3f",
             threshold, rule, clustering.n_clusters, len(set(pattern_labels(demos))), ari)
    stages["cluster"] = time.perf_counter() - start

    start = time.perf_counter()
    untrained = clusters_without_training(clustering.labels, train)
    names = [_demo_name(d) for d in demos]
    if untrained:                      # the library's check, in the command line's words
        members = [n for n, c in zip(names, clustering.labels.tolist()) if c == untrained[0]]
        raise ConfigError(f"cluster {untrained[0] + 1} of the clustering holds only held-out "
                          f"demonstrations ({members}), so its module has nothing to train on",
                          key="lasa.heldout_index",
                          fix="hold out another demonstration (lasa.heldout_index=0), or "
                              "merge clusters with a higher cluster.threshold")
    episodes = episodes_of(demos)
    train_episodes = [episodes[i] for i in train]
    modules, fits = fit_task_modules(episodes, clustering.labels, LASA, cfg.model,
                                     cluster=cfg.cluster, train_indices=train,
                                     distances=distances, seed=cfg.seed, names=names,
                                     progress=progress)
    single, single_fits = fit_task_modules(episodes, clustering.labels, LASA, cfg.model,
                                           cluster=cfg.cluster, train_indices=train,
                                           distances=distances, single=True, seed=cfg.seed,
                                           progress=progress)
    rate = lasa_cfg.rate               # the mixer's control period is 1 / rate
    controllers = {
        "mosaic": make_task_mixer(modules, LASA, cfg.mixer, episodes=train_episodes,
                                  rate=rate),
        "single": make_task_mixer(single, LASA, cfg.mixer, episodes=train_episodes,
                                  rate=rate),
        "hard_switch": make_task_mixer(modules, LASA, cfg.mixer, episodes=train_episodes,
                                       hard_switch=True, rate=rate),
    }
    policy, policy_fit = fit_gmr_policy(demos, train, cfg.model, seed=cfg.seed)
    stages["model"] = time.perf_counter() - start

    start = time.perf_counter()
    run = LasaRun(demos=demos, distances=distances, threshold=threshold, threshold_rule=rule,
                  clustering=clustering, ari=ari, train=train, heldout=held, modules=modules,
                  fits=fits, single=single[0], single_fit=single_fits[0],
                  controllers=controllers, stage_seconds=stages, policy_fit=policy_fit)
    pooled = PooledReference(controllers["single"], modules)
    own = [make_task_mixer([modules[int(clustering.labels[i])]], LASA, cfg.mixer,
                           episodes=train_episodes, rate=rate) for i in held]
    for name in CONTROLLERS:
        run.paths[name], run.responsibilities[name] = [], []
        with torch.no_grad():
            for b, i in enumerate(held):
                mixer = (own[b] if name == "own_module" else policy if name == "gmr_policy"
                         else pooled if name == "single_pooled" else controllers[name])
                path, resp = reproduce(mixer, demos[i])
                run.paths[name].append(path)
                run.responsibilities[name].append(resp)
    stages["reproduce"] = time.perf_counter() - start
    return run


def _demo_name(d: LasaDemo) -> str:
    return f"{d.label} d{d.index}"


def lasa_metrics(run: LasaRun) -> dict:
    """The metrics.json content of a LASA run."""
    demos, labels = run.demos, run.clustering.labels.tolist()
    clusters = []
    for j in range(run.clustering.n_clusters):
        members = [i for i, c in enumerate(labels) if c == j]
        clusters.append({"size": len(members),
                         "labels": sorted({demos[i].label for i in members}),
                         "demos": [_demo_name(demos[i]) for i in members]})
    per_demo = []
    for b, i in enumerate(run.heldout):
        d = demos[i]
        entry = {"demo": _demo_name(d), "label": d.label, "cluster": labels[i] + 1,
                 "samples": len(d), "sea": {}, "dtw": {}, "end_distance": {}}
        for name in CONTROLLERS:
            path = run.paths[name][b]
            entry["sea"][name] = swept_error_area(path, d.states)
            entry["dtw"][name] = dtw_distance(path, d.states)
            entry["end_distance"][name] = float(path[-1].norm())
        resp = run.responsibilities["mosaic"][b]
        entry["own_module_share"] = float((resp.argmax(1) == labels[i]).mean())
        per_demo.append(entry)

    def mean(key):
        return {name: float(np.mean([e[key][name] for e in per_demo]))
                for name in CONTROLLERS}

    return {
        "task": "lasa",
        "n_demos": len(demos),
        "n_patterns": len(set(pattern_labels(demos))),
        "n_modules": run.clustering.n_clusters,
        "threshold": run.threshold,
        "threshold_rule": run.threshold_rule,
        "ari": run.ari,
        "clusters": clusters,
        "clustering_passes": run.clustering.n_passes,
        "n_components": [f["n_components"] for f in run.fits],
        "single_n_components": run.single_fit["n_components"],
        "gmr_policy_n_components": run.policy_fit.get("n_components"),
        "heldout": per_demo,
        "sea_mean": mean("sea"),
        "dtw_mean": mean("dtw"),
        "end_distance_mean": mean("end_distance"),
        "n_segments": {"total": len(demos), "train": len(run.train),
                       "heldout": len(run.heldout)},
        "stage_seconds": dict(run.stage_seconds),
        "robot": None,
    }


# ---- figures ----------------------------------------------------------------------------

_COLORS = {"mosaic": "tab:blue", "single": "tab:orange", "single_pooled": "tab:brown", "hard_switch": "tab:green",
           "own_module": "tab:red", "gmr_policy": "tab:purple"}


def reproductions_figure(run: LasaRun):
    """One panel per held-out demonstration: its pattern's training demonstrations (grey),
    the held-out one (black, dashed) and each controller's reproduction."""
    from matplotlib.figure import Figure

    count = len(run.heldout)
    cols = min(count, 4)
    rows = int(np.ceil(count / cols))
    fig = Figure(figsize=(3.6 * cols, 3.4 * rows))
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False)).ravel()
    for b, (ax, i) in enumerate(zip(axes, run.heldout)):
        d = run.demos[i]
        for j in run.train:
            if run.demos[j].label == d.label:
                s = run.demos[j].states.numpy()
                ax.plot(s[:, 0], s[:, 1], color="0.75", lw=0.8)
        s = d.states.numpy()
        ax.plot(s[:, 0], s[:, 1], "k--", lw=1.2, label="held-out demo")
        for name in ("single", "single_pooled", "gmr_policy", "own_module", "hard_switch",
                     "mosaic"):
            p = run.paths[name][b].numpy()
            ax.plot(p[:, 0], p[:, 1], color=_COLORS.get(name), label=name,
                    lw={"own_module": 0.9, "mosaic": 1.6}.get(name, 1.2),
                    ls={"own_module": ":", "hard_switch": "--"}.get(name, "-"))
        ax.plot(s[0, 0], s[0, 1], "ko", ms=4)
        ax.plot(0, 0, "k*", ms=7)
        ax.set_title(_demo_name(d), fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=6)
    for ax in axes[count:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=6, loc="best")
    fig.suptitle("LASA: online reproductions of the held-out demonstrations (mm)")
    fig.tight_layout()
    return fig


def pool_figure(run: LasaRun):
    """The pool of demonstrations coloured by discovered module."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 4.5))
    ax = fig.subplots()
    labels = run.clustering.labels.tolist()
    colors = [f"C{k % 10}" for k in range(run.clustering.n_clusters)]
    seen = set()
    for d, c in zip(run.demos, labels):
        s = d.states.numpy()
        ax.plot(s[:, 0], s[:, 1], color=colors[c], lw=0.8,
                label=None if c in seen else f"module {c + 1}")
        seen.add(c)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=6)
    ax.set_title(f"Module discovery without labels: {run.clustering.n_clusters} modules, "
                 f"ARI {run.ari:.3f}", fontsize=9)
    fig.tight_layout()
    return fig


def lasa_figures(run: LasaRun, run_dir, writer=None) -> list[str]:
    """Write the PNG figures (and the same figures to TensorBoard); return their names."""
    from pathlib import Path

    from torchmosaic import figures

    run_dir = Path(run_dir)
    groups = figures.series_groups(run.demos)
    labels = run.clustering.labels
    module_names = [f"module {k + 1}" for k in range(run.clustering.n_clusters)]
    held_names = [f"{_demo_name(run.demos[i])} (module {int(labels[i]) + 1})"
                  for i in run.heldout]
    rate = float(run.demos[0].rate)
    makers = {
        "reproductions": lambda: reproductions_figure(run),
        "responsibilities": lambda: figures.responsibility_figure(
            run.responsibilities["mosaic"], held_names, module_names, rate=rate),
        "modules": lambda: pool_figure(run),
        "dtw_heatmap": lambda: figures.dtw_heatmap_figure(run.distances, labels, groups,
                                                          threshold=run.threshold),
        "dendrogram": lambda: figures.dendrogram_figure(run.clustering.to_linkage(), groups,
                                                        threshold=run.threshold),
    }
    return figures.write_figures(makers, run_dir, writer)


def _log_tensorboard(writer, metrics: dict) -> None:
    writer.add_scalar("cluster/ari", metrics["ari"], 0)
    writer.add_scalar("cluster/n_modules", metrics["n_modules"], 0)
    writer.add_scalar("cluster/threshold", metrics["threshold"], 0)
    for key in ("sea_mean", "dtw_mean", "end_distance_mean"):
        for name, value in metrics[key].items():
            writer.add_scalar(f"{key}/{name}", value, 0)
    for b, entry in enumerate(metrics["heldout"]):
        for key in ("sea", "dtw"):
            for name, value in entry[key].items():
                writer.add_scalar(f"heldout_{key}/{name}", value, b)


def train_lasa(cfg, run_dir, writer=None, *, progress: bool = False,
               figures: bool = True) -> dict:
    """Run the LASA task into ``run_dir``: metrics.json, checkpoint.pt, figures, TensorBoard.

    Parameters
    ----------
    cfg : Config
        A plain (validated) config with ``task.name == "lasa"``.
    run_dir : path
    writer : SummaryWriter, optional
    progress : bool
    figures : bool

    Returns
    -------
    dict
        The metrics (also written to ``run_dir/metrics.json``).
    """
    from pathlib import Path

    from torchmosaic._io import atomic_write_json
    from torchmosaic._version import __version__

    run_dir = Path(run_dir)
    run = run_lasa(cfg, progress=progress)
    start = time.perf_counter()
    metrics = lasa_metrics(run)
    metrics["shapes"] = list(cfg.lasa.shapes)
    metrics["rate"] = float(cfg.lasa.rate)
    _save_checkpoint(run, cfg, run_dir / "checkpoint.pt", metrics)
    if figures:
        metrics["figures"] = lasa_figures(run, run_dir, writer)
    if writer is not None:
        _log_tensorboard(writer, metrics)
    metrics["stage_seconds"]["save"] = time.perf_counter() - start
    metrics["versions"] = {"torchmosaic": __version__, "torch": torch.__version__}
    atomic_write_json(run_dir / "metrics.json", metrics)
    for name in CONTROLLERS:
        log.info("lasa: %-11s SEA %.0f mm^2, DTW %.2f mm (mean over %d held-out demos)", name,
                 metrics["sea_mean"][name], metrics["dtw_mean"][name], len(run.heldout))
    return metrics


def _save_checkpoint(run: LasaRun, cfg, path, metrics: dict) -> None:
    import dataclasses

    from torchmosaic.checkpoint import save_checkpoint

    save_checkpoint(path, mosaic=run.controllers["mosaic"], single=run.controllers["single"],
                    config=dataclasses.asdict(cfg), cycle_angle=0.0,
                    cluster_labels=run.clustering.labels.clone(),
                    segment_labels=[_demo_name(d) for d in run.demos],
                    metrics={k: metrics[k] for k in ("n_modules", "ari", "sea_mean",
                                                     "dtw_mean")})
