"""The learning half as plain functions (no Hydra), for the episodes of any task.

Stages (paper sec. 4.3), each on ``(states, actions)`` episodes of a
:class:`~torchmosaic.task.Task`:

1. :func:`discover_modules`: pairwise soft-DTW matrix, the threshold rule, Algorithm 1;
2. :func:`fit_modules`: one forward and one inverse GMM per module by EM (or one pair on
   all episodes, ``single=True``), the number of Gaussians by ``model.selection``, plus each
   cluster's soft-DTW barycenter; :func:`make_mixer` blends them;
3. :func:`evaluate_heldout`: teacher-forced action RMSE on the held-out episodes for the
   MOSAIC mixer, the single GMM and hard switching.

:func:`learn` runs them in order on an :class:`EpisodeSet` and times each stage. What
gives the episodes (the bottle's recordings, LASA's files) is a task of
:mod:`torchmosaic.tasks`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchmosaic._config import (
    AppConfig,
    ClusterConfig,
    ConfigError,
    MixerConfig,
    ModelConfig,
)
from torchmosaic.cluster import Clustering, agglomerative, threshold_auto, threshold_from_groups
from torchmosaic.dtw import barycenter, pairwise
from torchmosaic.mosaic import (
    InternalModel,
    MosaicMixer,
    Sequences,
    action_rmse,
    fine_tune,
    fit_internal_model,
    sequence_rmse,
)
from torchmosaic.task import Task

__all__ = [
    "discover_modules",
    "fit_modules",
    "make_mixer",
    "episode_action_scale",
    "evaluate_heldout",
    "size_aware_reg_covar",
    "clusters_without_training",
    "learn",
    "EpisodeSet",
    "LearningResult",
]

log = logging.getLogger("torchmosaic")


# ----------------------------------------------------------------------------------------
# stage 2: module discovery
# ----------------------------------------------------------------------------------------

def discover_modules(episodes: Sequence, task: Task, cluster: ClusterConfig, *,
                          groups=None, scale=None, names: Sequence[str] | None = None,
                          progress: bool = False) -> tuple[Tensor, float, Clustering]:
    """Pairwise DTW distances, a threshold and Algorithm 1 (sec. 4.3.1), for any task.

    Parameters
    ----------
    episodes : sequence of (states (T_i, d_s), actions (T_i, d_a))
    task : Task
    cluster : ClusterConfig
        ``cluster.threshold`` (a number, or ``"auto"``: no labels,
        :func:`torchmosaic.cluster.threshold_auto`), or ``None`` for the paper's rule, which
        needs ``groups``.
    groups : Tensor, shape (N,), optional
        Same-setup groups of the episodes for the paper's threshold rule.
    scale : sequence of float, optional
        What the series are divided by (default: ``task.scale``).
    names : sequence of str, optional
        One name per episode, for the messages about a bad episode.
    progress : bool
        A progress bar on stderr for the pairwise soft-DTW matrix.

    Returns
    -------
    distances : Tensor, shape (N, N)
    threshold : float
    clustering : Clustering
    """
    episodes = task.episodes(episodes, names)   # a bad episode is named before any DTW
    if cluster.threshold is None and groups is None:
        raise ValueError("ClusterConfig(threshold=None) uses the paper's rule, which needs "
                         "the same-setup groups of the episodes; pass groups= or set "
                         "ClusterConfig.threshold to a number or 'auto'")
    return _discover(task.series(episodes, scale), groups, cluster, progress=progress)


def _discover(series, groups, cluster: ClusterConfig, *, progress: bool
              ) -> tuple[Tensor, float, Clustering]:
    def distances_on(executor) -> Tensor:
        return pairwise(series, method=cluster.method, gamma=cluster.gamma,
                        normalize=None if cluster.normalize == "none" else cluster.normalize,
                        band=cluster.band, progress=progress, tile_size=cluster.tile_size,
                        executor=executor)

    if cluster.backend == "dask":
        distances = _on_dask(distances_on, cluster.scheduler_address)
    elif cluster.backend == "local":
        distances = distances_on(None)
    else:
        raise ConfigError(f"cluster.backend must be 'local' or 'dask', got {cluster.backend!r}",
                          key="cluster.backend", fix="cluster.backend=local")
    if cluster.threshold == "auto":
        threshold = threshold_auto(distances).threshold
    elif cluster.threshold is not None:
        threshold = float(cluster.threshold)
    else:
        threshold = threshold_from_groups(distances, groups, margin=cluster.margin)
    clustering = agglomerative(distances, threshold, method=cluster.algorithm)
    return distances, threshold, clustering


def _on_dask(compute, scheduler_address: str | None) -> Tensor:
    """``compute(executor)`` on a Dask cluster; a missing package or a scheduler that does
    not answer is a :class:`ConfigError` naming the key to change."""
    from torchmosaic.distributed import (
        DaskUnavailableError,
        SchedulerUnreachableError,
        dask_executor,
    )

    try:
        with dask_executor(scheduler_address) as executor:
            return compute(executor)
    except DaskUnavailableError as error:
        raise ConfigError(f"cluster.backend='dask': {error}", key="cluster.backend",
                          fix="cluster.backend=local") from None
    except SchedulerUnreachableError as error:
        raise ConfigError(f"cluster.scheduler_address: {error}", key="cluster.scheduler_address",
                          fix="cluster.scheduler_address=tcp://<scheduler host>:8786") from None


# ----------------------------------------------------------------------------------------
# stage 3: models
# ----------------------------------------------------------------------------------------

def _episode_reference(episodes: Sequence, task: Task, indices: Sequence[int],
                       cluster: ClusterConfig, distances: Tensor | None = None,
                       scale=None) -> Tensor:
    """The reference trajectory of the episodes ``indices`` in physical units, (T, d_s + d_a).

    The soft-DTW barycenter (``cluster.reference="barycenter"``) of the series divided by
    ``scale``, or the medoid: the member with the least summed distance to the others
    (``"medoid"``, needs ``distances``).
    """
    indices = list(indices)
    if cluster.reference == "medoid" and distances is not None:
        sub = distances[indices][:, indices]
        best = indices[int(sub.sum(1).argmin())]
        return task.stacked(*episodes[best]).to(torch.float64)
    scale = torch.as_tensor(task.scale if scale is None else scale, dtype=torch.float64)
    series = task.series([episodes[i] for i in indices], scale=scale)
    center = barycenter(series, gamma=cluster.barycenter_gamma,
                        max_iter=cluster.barycenter_max_iter)
    return (center * scale.to(center)).to(torch.float64)


def _fit_kwargs(model: ModelConfig, seed: int, progress: bool) -> dict:
    return {"selection": model.selection,
            "differences": model.differences, "reg_covar": model.reg_covar,
            "max_iter": model.max_iter, "tol": model.tol, "n_init": model.n_init,
            "seed": seed, "progress": progress, "inverse_inputs": model.inverse_inputs,
            "n_folds": model.heldout_folds, "patience": model.selection_patience}


def clusters_without_training(labels, train_indices: Sequence[int]) -> list[int]:
    """The clusters (labels ``0 .. K-1``) none of whose episodes is in ``train_indices``."""
    labels = torch.as_tensor(labels).long()
    trained = {int(labels[i]) for i in train_indices}
    return [j for j in range(int(labels.max()) + 1) if j not in trained]


def _named(indices: Sequence[int], names: Sequence[str] | None, limit: int = 5) -> str:
    """``"3 ('Angle d6'), 5 ('Angle d1')"``: episodes by index and name, for messages."""
    shown = [f"{i} ({names[i]!r})" if names is not None else str(i) for i in indices[:limit]]
    return ", ".join(shown) + (f" and {len(indices) - limit} more" if len(indices) > limit
                               else "")


def _check_labels(labels, n_episodes: int, names: Sequence[str] | None = None) -> Tensor:
    """``labels`` as a long tensor, checked: one cluster index per episode, ``0 .. K-1``,
    every cluster non-empty. The messages speak the library's argument names."""
    raw = torch.as_tensor(labels)
    if raw.dim() != 1 or raw.shape[0] != n_episodes:
        raise ValueError(f"labels has shape {tuple(raw.shape)} for {n_episodes} episodes; "
                         "give one cluster index per episode, shape (N,)")
    if raw.dtype == torch.bool or raw.is_complex() or (
            raw.is_floating_point() and not bool((raw == raw.round()).all())):
        bad = (0 if not raw.is_floating_point() else
               int((raw != raw.round()).nonzero()[0]))
        raise ValueError(f"labels must be integer cluster indices, got {raw[bad].item()!r} for "
                         f"episode {_named([bad], names)}; give 0 .. K-1")
    labels = raw.long()
    if n_episodes and bool((labels < 0).any()):
        i = int((labels < 0).nonzero()[0])
        raise ValueError(f"labels: episode {_named([i], names)} has label {int(labels[i])}; "
                         "labels are cluster indices 0 .. K-1")
    present = sorted(set(labels.tolist()))
    missing = [j for j in range(present[-1] + 1 if present else 0) if j not in present]
    if missing:
        raise ValueError(f"labels hold {present}: cluster {missing[0]} has no episode; number "
                         "the clusters 0 .. K-1 without gaps, e.g. "
                         "labels = torch.unique(labels, return_inverse=True)[1]")
    return labels


def _fit_clusters(episodes, task, labels, train_indices, model, cluster, *, repetitions,
                  scale, seed, progress, distances, names=None):
    labels = torch.as_tensor(labels).long()
    n_clusters = int(labels.max()) + 1
    untrained = clusters_without_training(labels, train_indices)
    if untrained:                                      # before any fitting
        j = untrained[0]
        members = [i for i in range(len(labels)) if int(labels[i]) == j]
        raise ValueError(
            f"labels: no episode of cluster {j} is in train_indices (episodes "
            f"{_named(members, names)} have label {j} and are all left out), so its module "
            "has nothing to fit on; include one of them in train_indices, or give them "
            "another cluster's label")
    modules, fits = [], []
    for j in range(n_clusters):
        members = [i for i in train_indices if int(labels[i]) == j]
        log.info("model: module %d/%d on %d segments", j + 1, n_clusters, len(members))
        module, info = _fit_one(episodes, task, members, model, cluster, seed=seed,
                                progress=progress, name=f"cluster {j + 1}",
                                distances=distances, repetitions=repetitions, scale=scale)
        modules.append(module)
        fits.append(info)
    return modules, fits


def size_aware_reg_covar(model: ModelConfig, per_demo: float, n_segments: int) -> float:
    """``max(reg_covar, per_demo / n_segments)``: the variance floor of a model fitted on
    ``n_segments`` segments, with ``per_demo`` one of ``model.forward_reg_per_demo`` and
    ``model.inverse_reg_per_demo`` (see :class:`~torchmosaic.config.ModelConfig`). The
    single baseline gets the same rule with all training segments."""
    return max(float(model.reg_covar), float(per_demo) / max(n_segments, 1))


def _row_groups(episodes, repetitions, indices, lag) -> tuple[Tensor, Tensor]:
    counts = [len(episodes[i][0]) - lag for i in indices]
    segment = torch.repeat_interleave(torch.as_tensor(list(indices)), torch.as_tensor(counts))
    repetition = torch.repeat_interleave(
        torch.as_tensor([int(repetitions[i]) for i in indices]), torch.as_tensor(counts))
    return segment, repetition


def _fit_one(episodes, task, members, model, cluster, *, seed, progress, name,
             distances=None, repetitions=None, scale=None):
    regs = {kind: size_aware_reg_covar(model, getattr(model, f"{kind}_reg_per_demo"),
                                       len(members)) for kind in ("forward", "inverse")}
    # heldout selection leaves one training repetition out in turn; with a single training
    # repetition (or none given) it holds out model.heldout_folds grouped folds of whole
    # segments, and with a single segment it cannot hold anything out and falls back to
    # bic_effective (recorded in the fit's "selection")
    if repetitions is None:
        repetitions = [0] * len(episodes)
    forward_groups, forward_reps = _row_groups(episodes, repetitions, members, 1)
    inverse_groups, inverse_reps = _row_groups(episodes, repetitions, members, 2)
    one_repetition = len(torch.unique(forward_reps)) < 2
    kwargs = _fit_kwargs(model, seed, progress)
    if kwargs["selection"] == "heldout" and len(members) < 2:
        log.warning("model: %s has a single training segment, so model.selection=heldout has "
                    "nothing to hold out; using bic_effective for it", name)
        kwargs["selection"] = "bic_effective"
    chosen = [episodes[i] for i in members]
    module, bic = fit_internal_model(
        task.forward_rows(chosen), task.inverse_rows(chosen),
        forward_candidates=model.forward_candidates,
        inverse_candidates=model.inverse_candidates if name != "single"
        else model.single_candidates,
        reference=_episode_reference(episodes, task, members, cluster, distances, scale),
        name=name, inverse_reg_covar=regs["inverse"], forward_reg_covar=regs["forward"],
        forward_groups=forward_groups, inverse_groups=inverse_groups,
        forward_folds=None if one_repetition else forward_reps,
        inverse_folds=None if one_repetition else inverse_reps,
        d_s=task.d_s, **kwargs)
    info = {
        "bic": bic,
        "selection": kwargs["selection"],
        "em": {"forward": list(module.forward_model.gmm.lower_bounds_),
               "inverse": list(module.inverse_model.gmm.lower_bounds_)},
        "n_components": {"forward": module.forward_model.n_components,
                         "inverse": module.inverse_model.n_components},
        "segments": len(members),
        "inverse_reg_covar": regs["inverse"],
        "forward_reg_covar": regs["forward"],
    }
    return module, info


def fit_modules(episodes: Sequence, labels, task: Task, model: ModelConfig | None = None,
                *, cluster: ClusterConfig | None = None,
                train_indices: Sequence[int] | None = None, repetitions=None,
                distances: Tensor | None = None, single: bool = False, seed: int = 0,
                names: Sequence[str] | None = None, scale=None, progress: bool = False
                ) -> tuple[list[InternalModel], list[dict]]:
    """Fit one forward/inverse pair per cluster from the episodes of any task (sec. 4.3.2).

    EM, the number of Gaussians by ``model.selection``, the size-aware ``reg_covar``, and
    each cluster's reference trajectory.

    Parameters
    ----------
    episodes : sequence of (states, actions)
        Tensors of shapes ``(T_i, d_s)`` and ``(T_i, d_a)`` (a 1-D ``states`` when
        ``d_s = 1``), at the control rate, T_i >= 3.
    labels : Tensor or sequence of int, shape (N,)
        Cluster of each episode, ``0 .. K-1`` with every cluster non-empty and holding at
        least one episode of ``train_indices`` (e.g. ``Clustering.labels``); checked before
        any fitting. Ignored when ``single``.
    task : Task
        The channels.
    model : ModelConfig, optional
        Candidates, selection, ``reg_covar``... (defaults: ``ModelConfig()``).
    cluster : ClusterConfig, optional
        ``reference`` (``"barycenter"`` or ``"medoid"``), ``barycenter_gamma``,
        ``barycenter_max_iter`` (defaults: ``ClusterConfig()``).
    train_indices : sequence of int, optional
        The episodes to fit on (all by default).
    repetitions : sequence of int, shape (N,), optional
        A fold per episode for ``model.selection="heldout"`` (leave one fold out); without
        it the episodes are split into ``model.heldout_folds`` grouped folds (default 5),
        each episode whole in one fold.
    distances : Tensor, shape (N, N), optional
        Pairwise distances between the episodes, for ``cluster.reference="medoid"``.
    single : bool
        Fit one module on all training episodes instead (the single-GMM baseline, with
        ``model.single_candidates``); returns lists of length 1.
    seed : int
    names : sequence of str, optional
        One name per episode, for the messages about a bad episode.
    scale : sequence of float, optional
        What the series are divided by for the barycenters (default: ``task.scale``).
    progress : bool
        Progress bars on stderr: one per model's selection sweep (candidate fits, per fold
        for ``heldout``) and one per EM batch.

    Returns
    -------
    modules : list of InternalModel
        One per cluster, in label order, named ``"cluster j"`` (``"single"``).
    fits : list of dict
        Per module: ``bic`` curves, ``selection``, ``em`` histories, ``n_components``,
        ``segments`` (episodes used), ``forward_reg_covar``, ``inverse_reg_covar``.

    Examples
    --------
    >>> modules, fits = fit_modules(episodes, clustering.labels, task, ModelConfig())
    >>> mixer = make_mixer(modules, task, MixerConfig(), episodes=episodes)
    """
    from torchmosaic._config import ClusterConfig as _ClusterConfig
    from torchmosaic._config import ModelConfig as _ModelConfig

    episodes = task.episodes(episodes, names)   # a bad episode is named before any fitting
    model = _ModelConfig() if model is None else model
    cluster = _ClusterConfig() if cluster is None else cluster
    train = list(range(len(episodes))) if train_indices is None else [int(i) for i in
                                                                       train_indices]
    if not train:
        raise ValueError("fit_modules: train_indices selects no episode")
    if repetitions is not None and len(repetitions) != len(episodes):
        raise ValueError(f"repetitions has {len(repetitions)} entries for {len(episodes)} "
                         "episodes; give one per episode")
    reps = None if repetitions is None else [int(r) for r in repetitions]
    scale = task.scale if scale is None else scale
    if single:
        single_model = dataclasses.replace(model,
                                           forward_candidates=list(model.single_candidates))
        module, info = _fit_one(episodes, task, train, single_model, cluster, seed=seed,
                                progress=progress, name="single", distances=distances,
                                repetitions=reps, scale=scale)
        return [module], [info]
    labels = _check_labels(labels, len(episodes), names)
    return _fit_clusters(episodes, task, labels, train, model, cluster, repetitions=reps,
                         scale=scale, seed=seed, progress=progress, distances=distances,
                         names=names)


def episode_action_scale(episodes: Sequence, task: Task,
                         indices: Sequence[int] | None = None) -> Tensor:
    """Standard deviation of each action channel over the episodes ``indices``, (d_a,)."""
    episodes = task.episodes(episodes)
    chosen = range(len(episodes)) if indices is None else indices
    actions = torch.cat([episodes[i][1] for i in chosen]).to(torch.float64)
    return actions.std(0).clamp_min(1e-12)


def make_mixer(modules: Sequence[InternalModel], task: Task, mixer: MixerConfig | None = None,
               *, episodes: Sequence | None = None, action_scale: Tensor | None = None,
               action_offset: Sequence[float] | None = None, hard_switch: bool = False,
               rate: float | None = None) -> MosaicMixer:
    """A :class:`MosaicMixer` of any task with the options of ``mixer``.

    Parameters
    ----------
    modules : sequence of InternalModel
        From :func:`fit_modules`.
    task : Task
    mixer : MixerConfig, optional
        Defaults: ``MixerConfig()`` (the app's).
    episodes : sequence of (states, actions), optional
        The training episodes; their per-channel action standard deviation becomes
        ``action_scale`` when that is not given.
    action_scale : Tensor, shape (d_a,), optional
    action_offset : sequence of float, shape (d_a,), optional
        The task's constant added to every command (the bottle's compensation torque).
    hard_switch : bool
    rate : float, optional
        The episodes' sampling rate (Hz): the mixer's control period is ``1 / rate``
        (default: :class:`~torchmosaic.mosaic.MosaicMixer`'s ``dt``).
    """
    from torchmosaic._config import MixerConfig as _MixerConfig

    mixer = _MixerConfig() if mixer is None else mixer
    if action_scale is None and episodes is not None:
        action_scale = episode_action_scale(episodes, task)
    period = {} if rate is None else {"dt": 1.0 / float(rate)}
    return MosaicMixer(list(modules), smoothing=mixer.smoothing, task=task,
                       filter_domain=mixer.filter_domain,
                       responsibility=mixer.responsibility, action_offset=action_offset,
                       hard_switch=hard_switch, desired=mixer.desired,
                       desired_velocity=mixer.desired_velocity, action_scale=action_scale,
                       **period)


# ----------------------------------------------------------------------------------------
# stage 4: evaluation
# ----------------------------------------------------------------------------------------

def evaluate_heldout(controllers: dict[str, MosaicMixer], sequences: Sequences,
                     labels: Tensor | None = None) -> dict:
    """Action RMSE of each controller on the held-out sequences.

    Parameters
    ----------
    controllers : dict name -> MosaicMixer
    sequences : Sequences
    labels : Tensor, shape (B,), optional
        Cluster of each held-out sequence; adds the per-cluster breakdown, the oracle and
        how often the time-averaged responsibilities pick the segment's own cluster.

    Returns
    -------
    dict with, per controller name:

    - ``rmse``: teacher-forced one-step RMSE of the actions (the demonstrated states and
      previous action as inputs, :meth:`MosaicMixer.forward`), each channel divided by its
      training standard deviation, pooled: the ``heldout_rmse`` of metrics.json;
    - ``rmse_<channel>`` for each action channel of the controller's task: the same in
      physical units (the bottle: ``rmse_torque`` in N·m, ``rmse_grip`` in N);
    - ``rmse_rollout``: the actions generated along the demonstrated states with the
      controller's own previous actions (:func:`torchmosaic.mosaic.rollout`), normalized
      and pooled like ``rmse``; this compounds errors and can diverge;

    and, with labels:

    - ``rmse_by_cluster``: ``rmse`` over the held-out segments of each cluster (a list in
      cluster order; None for a cluster without held-out segments);
    - ``rmse_oracle`` (multi-module controllers that blend, not hard-switching ones, which
      share their modules): ``rmse`` when every segment is given its own cluster's inverse
      model (one-hot responsibilities from the true labels), the error the modules would
      reach with perfect responsibilities; per cluster in ``rmse_by_cluster`` under
      ``"<name>_oracle"``;
    - ``module_accuracy`` (multi-module controllers).
    """
    first = next(iter(controllers.values()), None)
    channels = [] if first is None else [f"rmse_{n}" for n in first.task.action_names]
    result = {"rmse": {}, **{key: {} for key in channels}, "rmse_rollout": {},
              "module_accuracy": {}, "rmse_by_cluster": {}, "rmse_oracle": {}}
    labels = None if labels is None else torch.as_tensor(labels).long()
    n_clusters = 0 if labels is None else int(labels.max()) + 1
    for name, mixer in controllers.items():
        scale = mixer.action_scale
        with torch.no_grad():
            out = mixer(sequences.s_t, sequences.s_prev, sequences.a_prev, sequences.s_next)
        pooled, per_channel = sequence_rmse(out.actions, sequences, scale)
        result["rmse"][name] = pooled
        for channel, value in zip(mixer.task.action_names, per_channel):
            result.setdefault(f"rmse_{channel}", {})[name] = value
        result["rmse_rollout"][name] = action_rmse(mixer, sequences, mode="rollout")[0]
        if labels is None:
            continue
        result["rmse_by_cluster"][name] = [
            sequence_rmse(out.actions, sequences, scale, labels == j)[0]
            for j in range(n_clusters)]
        if mixer.n_modules > 1:
            mask = sequences.mask.unsqueeze(-1).to(out.responsibilities)
            mean = (out.responsibilities * mask).sum(1) / mask.sum(1)
            result["module_accuracy"][name] = float((mean.argmax(-1) == labels).double().mean())
            if n_clusters == mixer.n_modules and not mixer.hard_switch:
                # each segment gets its own cluster's command: out.module_actions (B, T, K, d_a)
                own = out.module_actions[torch.arange(len(labels)), :, labels]  # (B, T, d_a)
                if mixer.action_offset is not None:
                    own = own + own.new_tensor(mixer.action_offset)
                result["rmse_oracle"][name] = sequence_rmse(own, sequences, scale)[0]
                result["rmse_by_cluster"][f"{name}_oracle"] = [
                    sequence_rmse(own, sequences, scale, labels == j)[0]
                    for j in range(n_clusters)]
    return result


# ----------------------------------------------------------------------------------------
# the whole learning half, for any task
# ----------------------------------------------------------------------------------------

@dataclass
class EpisodeSet:
    """The demonstrations of a task as the learning half takes them (what a task's ``load``
    returns; see :mod:`torchmosaic.tasks`).

    Attributes
    ----------
    episodes : list of (states (T_i, d_s), actions (T_i, d_a))
    train, heldout : list of int
        The training and the held-out episodes (the held-out ones score the controllers).
    names : list of str, optional
        One name per episode, for messages and metrics (``"b4c3 r2"``, ``"Angle d6"``).
    labels : list of str, optional
        The setup or class of each episode (``"b4c3_1"``, ``"Angle"``), listed per cluster in
        metrics.json.
    groups : Tensor, shape (N,), optional
        Same-setup groups, for the paper's threshold rule (``cluster.threshold=null``).
    group_names : list of str, optional
        The group each episode is drawn under in the heatmap and the dendrogram.
    folds : list of int, optional
        A fold per episode (the bottle's repetitions) for held-out model selection.
    scale : Tensor, shape (d_s + d_a,), optional
        What the series are divided by for soft-DTW and the barycenters (default: the
        task's ``scale``).
    action_offset : list of float, shape (d_a,), optional
        The task's own constant added to every command (``mixer.action_offset`` overrides
        it).
    split_key, split_fix : str, optional
        The config key that chose the held-out episodes and what to type instead, for the
        message about a cluster with no training episode.
    rate : float, optional
        The episodes' sampling rate (Hz): the controllers' control period is ``1 / rate``.
    member_key : str
        The key under which metrics.json lists a cluster's members.
    member_names : list of str, optional
        How metrics.json and the checkpoint name each episode (default: ``names``).
    kind : str
        What the task calls its episodes, for messages (``"segments"``).
    source : str
        Where the demonstrations came from.
    raw : object
        The task's own demonstrations (a DemoSet, LASA demos), for its metrics and figures.
    """

    episodes: list
    train: list
    heldout: list
    names: list | None = None
    labels: list | None = None
    groups: Tensor | None = None
    group_names: list | None = None
    folds: list | None = None
    scale: Tensor | None = None
    action_offset: list | None = None
    split_key: str | None = None
    split_fix: str | None = None
    rate: float | None = None
    member_key: str = "episodes"
    member_names: list | None = None
    kind: str = "episodes"
    source: str = ""
    raw: object = None


@dataclass
class LearningResult:
    """Everything the learning half produces (the app writes it out)."""

    data: EpisodeSet
    task: Task
    distances: Tensor
    threshold: float
    clustering: Clustering
    modules: list
    mosaic: MosaicMixer
    single: MosaicMixer
    hard_switch: MosaicMixer
    module_fits: list[dict]
    single_fit: dict
    heldout: dict
    heldout_sequences: Sequences
    gradient: dict | None = None
    stage_seconds: dict = field(default_factory=dict)
    selection: str = "bic"

    @property
    def demos(self):
        """The task's own demonstrations (``data.raw``)."""
        return self.data.raw

    @property
    def train_indices(self) -> list[int]:
        return self.data.train

    @property
    def heldout_indices(self) -> list[int]:
        return self.data.heldout


def learn(data: EpisodeSet, task: Task, cfg: AppConfig, *, progress: bool = True,
          on_stage: Callable[[str, float], None] | None = None) -> LearningResult:
    """Run the learning half on a task's episodes: discover the modules, fit them and the
    single baseline, mix them, and score the controllers on the held-out episodes.

    Parameters
    ----------
    data : EpisodeSet
        The episodes and their split (a task's ``load``).
    task : Task
        Their channels.
    cfg : Config
        A validated config (dataclasses): ``seed``, ``cluster``, ``model``, ``mixer``.
    progress : bool
        Progress bars for the long steps.
    on_stage : callable(name, seconds), optional
        Called after each stage (``cluster``, ``model``, ``gradient``, ``evaluate``).
    """
    torch.manual_seed(cfg.seed)
    seconds: dict[str, float] = {}

    def done(name: str, start: float) -> None:
        seconds[name] = time.perf_counter() - start
        if on_stage is not None:     # first: the log line then says the stage's work is saved
            on_stage(name, seconds[name])
        log.info("stage %-8s %.2f s", name, seconds[name])

    episodes, names = data.episodes, data.names
    offset = cfg.mixer.action_offset if cfg.mixer.action_offset is not None else \
        data.action_offset
    if offset is not None and len(offset) != task.d_a:
        raise ConfigError(f"mixer.action_offset has {len(offset)} value(s); the task "
                          f"{task.name!r} has {task.d_a} action channels "
                          f"{list(task.action_names)}, one value each",
                          key="mixer.action_offset",
                          fix=f"mixer.action_offset=[{','.join(['0'] * task.d_a)}]")
    start = time.perf_counter()
    distances, threshold, clustering = discover_modules(
        episodes, task, cfg.cluster, groups=data.groups, scale=data.scale, names=names,
        progress=progress)
    log.info("cluster: threshold %.4g -> %d modules after %d passes", threshold,
             clustering.n_clusters, clustering.n_passes)
    done("cluster", start)

    start = time.perf_counter()
    untrained = clusters_without_training(clustering.labels, data.train)
    if untrained:                      # the library's check, in the command line's words
        j = untrained[0]
        members = sorted({names[i] if names else str(i) for i in range(len(episodes))
                          if int(clustering.labels[i]) == j})
        raise ConfigError(
            f"cluster {j + 1} of the clustering holds only held-out {data.kind} ({members}), so "
            "its module has nothing to train on", key=data.split_key,
            fix=data.split_fix or "hold out other episodes, or merge clusters with a higher "
                                  "cluster.threshold")
    fit = {"cluster": cfg.cluster, "train_indices": data.train, "repetitions": data.folds,
           "distances": distances, "seed": cfg.seed, "names": names, "scale": data.scale,
           "progress": progress}
    modules, fits = fit_modules(episodes, clustering.labels, task, cfg.model, **fit)
    (single_module,), (single_fit,) = fit_modules(episodes, None, task, cfg.model, single=True,
                                                  **fit)
    scale = episode_action_scale(episodes, task, data.train)
    options = {"action_scale": scale, "action_offset": offset, "rate": data.rate}
    mosaic = make_mixer(modules, task, cfg.mixer, **options)
    single = make_mixer([single_module], task, cfg.mixer, **options)
    done("model", start)

    heldout_seq = Sequences.from_episodes([episodes[i] for i in data.heldout])
    heldout_labels = clustering.labels[data.heldout]
    gradient = None
    if cfg.model.training == "gradient":
        start = time.perf_counter()
        before = action_rmse(mosaic, heldout_seq, mode="teacher")[0]
        before_rollout = action_rmse(mosaic, heldout_seq, mode="rollout")[0]
        train_seq = Sequences.from_episodes([episodes[i] for i in data.train])
        losses = fine_tune(mosaic, train_seq, steps=cfg.model.gradient_steps,
                           lr=cfg.model.gradient_lr, batch_size=cfg.model.gradient_batch,
                           seed=cfg.seed, progress=progress)
        after = action_rmse(mosaic, heldout_seq, mode="teacher")[0]
        after_rollout = action_rmse(mosaic, heldout_seq, mode="rollout")[0]
        gradient = {"heldout_rmse_before": before, "heldout_rmse_after": after,
                    "improved": bool(after < before),
                    "heldout_rmse_rollout_before": before_rollout,
                    "heldout_rmse_rollout_after": after_rollout,
                    "losses": losses}
        log.info("gradient fine-tuning: held-out RMSE %.4f -> %.4f (%s); rollout %.4f -> %.4f",
                 before, after, "improved" if after < before else "not improved",
                 before_rollout, after_rollout)
        done("gradient", start)

    start = time.perf_counter()
    hard = mosaic.with_options(hard_switch=True)
    controllers = {"mosaic": mosaic, "single": single, "hard_switch": hard}
    heldout = evaluate_heldout(controllers, heldout_seq, heldout_labels)
    log.info("held-out RMSE: %s", {k: round(v, 4) for k, v in heldout["rmse"].items()})
    done("evaluate", start)
    for mixer in controllers.values():
        mixer.reset()
    return LearningResult(
        data=data, task=task, distances=distances, threshold=threshold, clustering=clustering,
        modules=modules, mosaic=mosaic, single=single, hard_switch=hard, module_fits=fits,
        single_fit=single_fit, heldout=heldout, heldout_sequences=heldout_seq,
        gradient=gradient, stage_seconds=seconds, selection=cfg.model.selection)
