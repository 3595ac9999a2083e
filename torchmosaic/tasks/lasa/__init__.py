"""The LASA handwriting task: modules found without labels, MOSAIC reproductions online.

``python -m torchmosaic.train +exp=lasa`` runs it (:data:`TASK`, a
:class:`~torchmosaic.tasks.TaskPlugin`; the learning half is the one every task shares,
:func:`torchmosaic.pipeline.learn`), and ``python -m torchmosaic.evaluate +exp=lasa
checkpoint=PATH`` reruns its evaluation hook, the reproductions (:func:`evaluate_reproductions`).
With ``s`` = 2-D position (mm) and ``a`` = 2-D velocity (mm/s) of the LASA demonstrations
(:mod:`torchmosaic.data.lasa`, the task :data:`LASA`):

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
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchmosaic.cluster import Clustering, adjusted_rand_index
from torchmosaic.data.lasa import LASA, LasaDemo, load_shapes
from torchmosaic.mosaic import MosaicMixer
from torchmosaic.pipeline import EpisodeSet, LearningResult
from torchmosaic.task import check_heldout_split
from torchmosaic.tasks import TaskPlugin
from torchmosaic.tasks.lasa import config as lasa_config
from torchmosaic.tasks.lasa.reproduction import dtw_distance, swept_error_area

__all__ = ["LasaTask", "split_heldout", "reproduce", "reproduce_heldout",
           "reproduction_metrics", "evaluate_reproductions", "load_demos", "check_shapes",
           "check_lasa_config", "Reproductions",
           "REPRODUCED"]

log = logging.getLogger("torchmosaic")

REPRODUCED = ("mosaic", "single", "single_pooled", "hard_switch", "own_module", "gmr_policy")
"""The reproductions compared: the MOSAIC blend, the single forward/inverse pair over all
patterns (the bottle's single baseline: its desired next state follows its own reference,
the barycenter of all patterns), ``single_pooled``: the same pair with MOSAIC's references
instead (the increment at the nearest sample of any module's reference, so that it has the
same information as MOSAIC and only the modules differ), hard switching, ``own_module``: the held-out
demonstration's own cluster's module alone (a reference: the error with perfect
responsibilities), and ``gmr_policy``: the LASA literature's GMR baseline, one GMM over
``(s, a)`` of all training demonstrations of all patterns and ``a_t = E[a | s_t]``
(no modules, no reference trajectory)."""


def episodes_of(demos: Sequence[LasaDemo]) -> list[tuple[Tensor, Tensor]]:
    """``(states, actions)`` of each demonstration."""
    return [(d.states, d.actions) for d in demos]


def pattern_labels(demos: Sequence[LasaDemo]) -> list[int]:
    """Pattern label of each demonstration as an integer (sorted label names)."""
    names = sorted({d.label for d in demos})
    return [names.index(d.label) for d in demos]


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


def _demo_name(d: LasaDemo) -> str:
    return f"{d.label} d{d.index}"


# ---- figures ----------------------------------------------------------------------------

_COLORS = {"mosaic": "tab:blue", "single": "tab:orange", "single_pooled": "tab:brown", "hard_switch": "tab:green",
           "own_module": "tab:red", "gmr_policy": "tab:purple"}


def reproductions_figure(run: Reproductions):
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


def pool_figure(demos: Sequence[LasaDemo], clustering: Clustering, ari: float):
    """The pool of demonstrations coloured by discovered module."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 4.5))
    ax = fig.subplots()
    labels = clustering.labels.tolist()
    colors = [f"C{k % 10}" for k in range(clustering.n_clusters)]
    seen = set()
    for d, c in zip(demos, labels):
        s = d.states.numpy()
        ax.plot(s[:, 0], s[:, 1], color=colors[c], lw=0.8,
                label=None if c in seen else f"module {c + 1}")
        seen.add(c)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=6)
    ax.set_title(f"Module discovery without labels: {clustering.n_clusters} modules, "
                 f"ARI {ari:.3f}", fontsize=9)
    fig.tight_layout()
    return fig


@dataclass
class Reproductions:
    """The online reproductions of the held-out demonstrations (:func:`reproduce_heldout`)."""

    demos: list
    train: list
    heldout: list
    labels: list                                          # the module of each demonstration
    paths: dict = field(default_factory=dict)             # name -> list of (T, 2) Tensors
    responsibilities: dict = field(default_factory=dict)  # name -> list of (T-1, K) arrays


def check_shapes(lasa_cfg) -> None:
    """Check ``lasa.shapes`` against the LASA files, before a run writes anything.

    :func:`torchmosaic.config.validate` checks the keys' form without importing the
    loader; this names a missing optional dependency or a misspelt file (and the nearest
    one) as a config error.
    """
    import difflib

    from torchmosaic._config import ConfigError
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


def check_lasa_config(config: dict) -> None:
    """:func:`check_shapes` for a run config as plain containers (the task's pre-flight
    check, :attr:`torchmosaic.tasks.TaskPlugin.preflight`)."""
    from types import SimpleNamespace

    check_shapes(SimpleNamespace(**config["lasa"]))


def load_demos(config) -> tuple[list[LasaDemo], list[int], list[int]]:
    """The demonstrations of ``config.lasa.shapes`` at ``lasa.rate`` and their split
    (``lasa.heldout_index``); a bad file, rate or index is a
    :class:`~torchmosaic.config.ConfigError`."""
    from torchmosaic._config import ConfigError

    lasa_cfg = config.lasa
    check_shapes(lasa_cfg)
    try:
        demos = load_shapes(list(lasa_cfg.shapes), rate=lasa_cfg.rate)
    except ValueError as error:        # the rate: (0, 1000] Hz
        raise ConfigError(f"config key 'lasa.rate': {error}", key="lasa.rate",
                          fix="set lasa.rate=25") from None
    try:
        train, held = split_heldout(demos, int(lasa_cfg.heldout_index))
    except IndexError as error:        # the library's check, in the command line's words
        raise ConfigError(f"config key 'lasa.heldout_index': {error}", key="lasa.heldout_index",
                          fix="set lasa.heldout_index=-1 (the last demonstration of each "
                              "pattern)") from None
    return demos, train, held


def reproduce_heldout(controllers: dict, demos, train, held, labels) -> Reproductions:
    """Reproduce each held-out demonstration with each controller of :data:`REPRODUCED`.

    Parameters
    ----------
    controllers : dict
        ``mosaic``, ``single``, ``hard_switch`` (mixers) and ``gmr_policy``
        (:class:`GMRPolicy`); ``single_pooled`` and ``own_module`` are built from MOSAIC's
        modules.
    labels : sequence of int
        The module of each demonstration (the clustering's).
    """
    mosaic = controllers["mosaic"]
    modules = list(mosaic.internal_models)
    pooled = PooledReference(controllers["single"], modules)
    own = [MosaicMixer([modules[int(labels[i])]], task=mosaic.task,
                       **_options(mosaic)) for i in held]
    run = Reproductions(demos=list(demos), train=list(train), heldout=list(held),
                        labels=[int(v) for v in labels])
    for name in REPRODUCED:
        run.paths[name], run.responsibilities[name] = [], []
        with torch.no_grad():
            for b, i in enumerate(held):
                mixer = (own[b] if name == "own_module" else pooled if name == "single_pooled"
                         else controllers[name])
                path, resp = reproduce(mixer, demos[i])
                run.paths[name].append(path)
                run.responsibilities[name].append(resp)
    return run


def _options(mixer) -> dict:
    """The options of ``mixer`` for another mixer of the same task."""
    spec = mixer.spec()
    options = {k: v for k, v in spec.items() if k not in ("modules", "task", "hard_switch")}
    return {**options, "action_scale": mixer.action_scale}


def reproduction_metrics(run: Reproductions) -> dict:
    """Per held-out demonstration and controller: the swept error area, the DTW distance and
    the end point's distance to the target; and their means."""
    per_demo = []
    for b, i in enumerate(run.heldout):
        d = run.demos[i]
        entry = {"demo": _demo_name(d), "label": d.label, "cluster": run.labels[i] + 1,
                 "samples": len(d), "sea": {}, "dtw": {}, "end_distance": {}}
        for name in REPRODUCED:
            path = run.paths[name][b]
            entry["sea"][name] = swept_error_area(path, d.states)
            entry["dtw"][name] = dtw_distance(path, d.states)
            entry["end_distance"][name] = float(path[-1].norm())
        resp = run.responsibilities["mosaic"][b]
        entry["own_module_share"] = float((resp.argmax(1) == run.labels[i]).mean())
        per_demo.append(entry)

    def mean(key):
        return {name: float(np.mean([e[key][name] for e in per_demo]))
                for name in REPRODUCED}

    return {"heldout": per_demo, "sea_mean": mean("sea"), "dtw_mean": mean("dtw"),
            "end_distance_mean": mean("end_distance")}


def _gmm_entry(gmm) -> dict:
    state = {k: v.detach().cpu().clone() for k, v in gmm.state_dict().items()}
    return {"n_components": int(gmm.n_components), "n_features": int(gmm.n_features),
            "state_dict": state}


def _gmm_from_entry(entry: dict):
    from torchmosaic.gmm import GaussianMixture

    gmm = GaussianMixture(int(entry["n_components"]), int(entry["n_features"]))
    gmm.load_state_dict(entry["state_dict"])
    return gmm


def _log_tensorboard(writer, metrics: dict) -> None:
    for key in ("sea_mean", "dtw_mean", "end_distance_mean"):
        for name, value in metrics[key].items():
            writer.add_scalar(f"{key}/{name}", value, 0)
    for b, entry in enumerate(metrics["heldout"]):
        for key in ("sea", "dtw"):
            for name, value in entry[key].items():
                writer.add_scalar(f"heldout_{key}/{name}", value, b)


def evaluate_reproductions(checkpoint, config: dict, *, run_dir=None, writer=None) -> dict:
    """LASA's evaluation hook: reproduce the held-out demonstrations online from a checkpoint.

    Parameters
    ----------
    checkpoint : path or dict
        A LASA checkpoint (:func:`torchmosaic.checkpoint.load_checkpoint`).
    config : dict
        The run config as plain containers: ``lasa`` (shapes, rate, heldout_index) and
        ``logger.figures``.
    run_dir : path, optional
        Where the figures ``reproductions.png`` and ``responsibilities.png`` go.
    writer : SummaryWriter, optional

    Returns
    -------
    dict
        :func:`reproduction_metrics`, plus ``figures``: the files written.
    """
    from types import SimpleNamespace

    from torchmosaic.checkpoint import load_checkpoint, load_controllers

    source = checkpoint
    if not isinstance(checkpoint, dict):
        checkpoint = load_checkpoint(checkpoint)
    controllers = load_controllers(checkpoint, source=source)
    if "gmr_policy" not in checkpoint:
        from torchmosaic.checkpoint import CheckpointError

        raise CheckpointError(f"{source}: not a LASA checkpoint (it has no 'gmr_policy')",
                              path=None if isinstance(source, dict) else source,
                              fix="pass a checkpoint of python -m torchmosaic.train +exp=lasa")
    demos, train, held = load_demos(SimpleNamespace(lasa=SimpleNamespace(**config["lasa"])))
    labels = [int(v) for v in checkpoint["cluster_labels"]]
    mixers = {"mosaic": controllers["mosaic"], "single": controllers["single"],
              "hard_switch": controllers["hard_switch"],
              "gmr_policy": GMRPolicy(_gmm_from_entry(checkpoint["gmr_policy"]))}
    run = reproduce_heldout(mixers, demos, train, held, labels)
    metrics = reproduction_metrics(run)
    metrics["figures"] = []
    if run_dir is not None and (config.get("logger") or {}).get("figures", True):
        from torchmosaic import figures

        module_names = [f"module {k + 1}" for k in range(controllers["mosaic"].n_modules)]
        held_names = [f"{_demo_name(demos[i])} (module {labels[i] + 1})" for i in held]
        rate = float(demos[0].rate)
        metrics["figures"] = figures.write_figures({
            "reproductions": lambda: reproductions_figure(run),
            "responsibilities": lambda: figures.responsibility_figure(
                run.responsibilities["mosaic"], held_names, module_names, rate=rate),
        }, run_dir, writer)
    if writer is not None:
        _log_tensorboard(writer, metrics)
    for name in REPRODUCED:
        log.info("lasa: %-11s SEA %.0f mm^2, DTW %.2f mm (mean over %d held-out demos)", name,
                 metrics["sea_mean"][name], metrics["dtw_mean"][name], len(held))
    return metrics


class LasaTask(TaskPlugin):
    """LASA handwriting (see the module docstring)."""

    name = "lasa"
    task = LASA
    evaluation = "torchmosaic.tasks.lasa:evaluate_reproductions"
    evaluation_key = None
    train_command = "python -m torchmosaic.train +exp=lasa"
    preflight = "torchmosaic.tasks.lasa:check_lasa_config"
    evaluation_stage = "reproduce"
    config_nodes = lasa_config.LASA_NODES
    moved_keys = lasa_config.LASA_MOVED_KEYS

    def check_config(self, check) -> None:
        lasa_config.check_lasa_keys(check, active=check.get("task.name") == self.name)

    def log(self, writer, metrics: dict) -> None:
        for key, tag in (("ari", "cluster/ari"), ("n_modules", "cluster/n_modules"),
                         ("threshold", "cluster/threshold")):
            if key in metrics:
                writer.add_scalar(tag, metrics[key], 0)

    def load(self, cfg, *, progress: bool = False) -> EpisodeSet:
        demos, train, held = load_demos(cfg)
        files = sorted({d.shape for d in demos})
        return EpisodeSet(
            episodes=episodes_of(demos), train=train, heldout=held,
            names=[_demo_name(d) for d in demos], labels=[d.label for d in demos],
            groups=torch.as_tensor([files.index(d.shape) for d in demos]),
            group_names=[d.label for d in demos],
            scale=torch.as_tensor(list(cfg.lasa.scale), dtype=torch.float64),
            rate=float(cfg.lasa.rate),
            split_key="lasa.heldout_index",
            split_fix="hold out another demonstration (lasa.heldout_index=0), or merge "
                      "clusters with a higher cluster.threshold",
            member_key="demos", kind="demonstrations", source="LASA", raw=demos)

    def extras(self, result: LearningResult, cfg, *, progress: bool = False) -> dict:
        policy, fit = fit_gmr_policy(result.demos, result.train_indices, cfg.model,
                                     seed=cfg.seed)
        self._policy_fit = fit
        return {"gmr_policy": _gmm_entry(policy.gmm)}

    def metrics(self, result: LearningResult, cfg) -> dict:
        demos = result.demos
        labels = result.clustering.labels.tolist()
        threshold = cfg.cluster.threshold
        fit = getattr(self, "_policy_fit", {})
        return {
            "task": "lasa",
            "n_demos": len(demos),
            "n_patterns": len(set(pattern_labels(demos))),
            "threshold_rule": ("auto" if threshold == "auto" else "fixed"
                               if threshold is not None else "paper (files as setups)"),
            "ari": adjusted_rand_index(labels, pattern_labels(demos)),
            "gmr_policy_n_components": fit.get("n_components"),
            "shapes": list(cfg.lasa.shapes),
            "rate": float(cfg.lasa.rate),
        }

    def figures(self, result: LearningResult, run_dir, writer=None) -> list[str]:
        from torchmosaic import figures

        ari = adjusted_rand_index(result.clustering.labels, pattern_labels(result.demos))
        return figures.write_figures(
            {"modules": lambda: pool_figure(result.demos, result.clustering, ari)}, run_dir,
            writer)


#: the plug-in :func:`torchmosaic.tasks.get_task` returns for ``task.name=lasa``
TASK = LasaTask()
