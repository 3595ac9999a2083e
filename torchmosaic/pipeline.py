"""The learning half as plain functions (no Hydra): what ``torchmosaic.train.train`` calls.

Stages (paper sec. 4.2-4.3):

1. :func:`load_demonstrations`: synthesize (cached by the data config's hash) or read a
   recorded folder, then preprocess into a :class:`~torchmosaic.data.DemoSet`;
2. :func:`discover_modules`: pairwise soft-DTW matrix, the threshold rule, Algorithm 1;
3. :func:`fit_modules` / :func:`fit_single`: one forward and one inverse GMM per module by
   EM, the number of Gaussians by ``model.selection``, plus each cluster's soft-DTW
   barycenter (:func:`fit_task_modules` and :func:`make_task_mixer` do the same for plain
   ``(states, actions)`` episodes of any :class:`~torchmosaic.task.Task`);
4. :func:`evaluate_heldout`: teacher-forced action RMSE on the held-out repetitions for the
   MOSAIC mixer, the single GMM and hard switching.

:func:`learn` runs them in order and times each stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torchmosaic._resources import CONF_DIR
from torchmosaic._version import __version__
from torchmosaic.cluster import Clustering, agglomerative, threshold_auto, threshold_from_groups
from torchmosaic.config import (
    ClusterConfig,
    Config,
    ConfigError,
    DataConfig,
    MixerConfig,
    ModelConfig,
)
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
from torchmosaic.task import BOTTLE, Task, check_heldout_split

__all__ = [
    "data_hash",
    "load_demonstrations",
    "zscore_feature_scale",
    "discover_modules",
    "discover_task_modules",
    "fit_modules",
    "fit_single",
    "make_mixer",
    "fit_task_modules",
    "make_task_mixer",
    "episode_action_scale",
    "evaluate_heldout",
    "cycle_angle",
    "learn",
    "LearningResult",
]

log = logging.getLogger("torchmosaic")

_SYNTH_FILES = ("data/synthesize.py", "data/recording.py", "bottle.py")


# ----------------------------------------------------------------------------------------
# stage 1: data
# ----------------------------------------------------------------------------------------

def data_hash(data: DataConfig) -> str:
    """Hash of everything the synthesized recordings depend on.

    The synthesis settings (setups, repetitions, seed) plus the source of the demonstrator
    and of the bottle definitions, so editing the generator invalidates the cache.
    """
    root = Path(__file__).resolve().parent
    payload = {"setups": list(data.setups), "repetitions": int(data.repetitions),
               "seed": int(data.seed), "version": __version__}
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode())
    for name in _SYNTH_FILES:
        path = root / name
        if path.exists():
            digest.update(path.read_bytes())
    for path in sorted((CONF_DIR / "bottle").glob("*.yaml")):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _synthesize_cached(data: DataConfig, *, progress: bool) -> tuple[list, Path]:
    """Synthesize the data set, or read it from the cache (verified against its manifest).

    A cache entry whose files do not match its ``manifest.json`` (a truncated or edited
    file, a missing one) is removed and rebuilt; temporaries of killed runs are removed.
    """
    from torchmosaic._io import check_manifest, lock, remove_stale_temporaries, write_manifest
    from torchmosaic.data import RecordingError, read_dataset, write_dataset
    from torchmosaic.data.synthesize import synthesize

    cache = Path(os.path.expanduser(data.cache_dir)) / f"synthetic-{data_hash(data)}"
    for path in remove_stale_temporaries(cache.parent, max_depth=0):
        log.info("data: removed %s, left behind by a killed run", path)
    if cache.is_dir():
        problem = check_manifest(cache)
        if problem is None:
            log.info("data: reading cached synthetic recordings from %s", cache)
            try:
                return read_dataset(cache, progress=progress), cache
            except RecordingError as error:
                problem = str(error).splitlines()[0]
        log.warning("data: the cached data set %s is damaged (%s); rebuilding it. The cache "
                    "folder %s only holds synthesized data and can be deleted at any time",
                    cache, problem, cache.parent)
        _discard(cache)
    log.info("data: synthesizing %d setups x %d repetitions (seed %d) into %s",
             len(data.setups), data.repetitions, data.seed, cache)
    recordings = synthesize(list(data.setups), repetitions=data.repetitions, seed=data.seed,
                            progress=progress)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cache.name}.", dir=cache.parent))
    fd = os.open(tmp, os.O_RDONLY)
    try:
        lock(fd)                          # a later start leaves a locked folder alone
        write_dataset(recordings, tmp, progress=False)
        write_manifest(tmp)
        try:
            os.replace(tmp, cache)        # atomic; another process may have won the race
        except OSError:
            if not cache.is_dir():
                raise
    finally:
        os.close(fd)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return recordings, cache


def _discard(folder: Path) -> None:
    """Remove a folder by first renaming it aside, so no reader sees it half deleted."""
    aside = folder.with_name(f".{folder.name}.damaged-{os.getpid()}")
    try:
        os.replace(folder, aside)
    except OSError:
        return                            # another process moved it already
    shutil.rmtree(aside, ignore_errors=True)


def load_demonstrations(data: DataConfig, *, progress: bool = False):
    """Get the recordings and preprocess them (paper sec. 4.1-4.2).

    Returns
    -------
    demos : DemoSet
    source : str
        The folder the recordings came from (the cache folder when synthesized).
    """
    from torchmosaic.config import MissingPathError
    from torchmosaic.data import preprocess, read_dataset

    if data.source == "folder":
        folder = Path(os.path.expanduser(str(data.folder)))
        if not folder.is_dir():
            raise MissingPathError(f"data.folder={folder} is not a folder of recordings; "
                                   "point data.folder at one or use data.source=synthetic",
                                   key="data.folder",
                                   fix="data.folder=<folder of recordings>")
        if data.format == "rosbag":
            from torchmosaic.data.rosbag import read_bag_dataset

            recordings = read_bag_dataset(folder, topics=data.topics, on_error=data.on_error,
                                          progress=progress)
        else:
            recordings = read_dataset(folder, on_error=data.on_error, progress=progress)
        source = folder
    else:
        recordings, source = _synthesize_cached(data, progress=progress)
    kwargs = {"rate": data.rate, "n_cycles": data.n_cycles, "on_error": data.on_error,
              "accept_out_of_range": bool(data.accept_out_of_range)}
    if data.cutoff_hz is not None:
        kwargs["cutoff_hz"] = data.cutoff_hz
    demos = preprocess(recordings, **kwargs)
    if data.feature_scale == "zscore":
        demos.feature_scale = zscore_feature_scale(demos)
    return demos, str(source)


def zscore_feature_scale(demos) -> Tensor:
    """Each channel's standard deviation over all segments, shape (3,): ``data.feature_scale=
    zscore``. Soft-DTW compares values across series, so a common shift changes no distance,
    and dividing by the standard deviations is the whole z-score here."""
    stacked = torch.cat([s.stacked() for s in demos.segments]).to(torch.float64)  # (sum T, 3)
    return stacked.std(0).clamp_min(1e-12)


def split_repetitions(demos, heldout: Sequence[int]) -> tuple[list[int], list[int]]:
    """Indices of the training and held-out segments."""
    heldout = {int(r) for r in heldout}
    train = [i for i, s in enumerate(demos.segments) if int(s.repetition) not in heldout]
    test = [i for i, s in enumerate(demos.segments) if int(s.repetition) in heldout]
    if not train or not test:
        raise ValueError(f"data.heldout_repetitions={sorted(heldout)} leaves "
                         f"{len(train)} training and {len(test)} held-out segments; "
                         "both must be non-empty")
    try:
        check_heldout_split(demos.episodes(), train, test, names=[
            f"{s.label} r{s.repetition} from {s.source}" for s in demos.segments])
    except ValueError as error:
        from torchmosaic.data import RecordingError

        raise RecordingError(str(error), fix="remove the copy from data.folder") from None
    return train, test


# ----------------------------------------------------------------------------------------
# stage 2: module discovery
# ----------------------------------------------------------------------------------------

def discover_modules(demos, cluster: ClusterConfig, *, progress: bool = False
                     ) -> tuple[Tensor, float, Clustering]:
    """Pairwise DTW distances, the paper's threshold rule and Algorithm 1 (sec. 4.3.1).

    Returns
    -------
    distances : Tensor, shape (N, N)
    threshold : float
    clustering : Clustering
    """
    return _discover(demos.series(), demos.groups(), cluster, progress=progress)


def discover_task_modules(episodes: Sequence, task: Task, cluster: ClusterConfig, *,
                          groups=None, scale=None, names: Sequence[str] | None = None,
                          progress: bool = False) -> tuple[Tensor, float, Clustering]:
    """:func:`discover_modules` for plain ``(states, actions)`` episodes of any task.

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

def _reference(demos, indices: Sequence[int], cluster: ClusterConfig,
               distances: Tensor | None = None) -> Tensor:
    """The reference trajectory of the segments ``indices`` in physical units, (T, 3).

    The soft-DTW barycenter (``cluster.reference="barycenter"``), or the medoid: the
    member with the least summed distance to the others (``"medoid"``, needs ``distances``).
    """
    return _episode_reference(demos.episodes(), demos.task, indices, cluster, distances,
                              demos.feature_scale)


def _episode_reference(episodes: Sequence, task: Task, indices: Sequence[int],
                       cluster: ClusterConfig, distances: Tensor | None = None,
                       scale=None) -> Tensor:
    """:func:`_reference` for episodes: shape (T, d_s + d_a), ``scale`` the series scale."""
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


def fit_modules(demos, labels: Tensor, train_indices: Sequence[int], model: ModelConfig,
                cluster: ClusterConfig, *, seed: int = 0, progress: bool = False,
                distances: Tensor | None = None) -> tuple[list[InternalModel], list[dict]]:
    """One forward/inverse pair per cluster, on the training segments of that cluster.

    Returns
    -------
    modules : list of InternalModel
    fits : list of dict
        Per module: ``bic`` curves (forward/inverse, K -> BIC), ``em`` log-likelihood
        histories of the selected models, ``n_components``, ``segments`` used.
    """
    return _fit_clusters(demos.episodes(), demos.task, labels, train_indices, model, cluster,
                         repetitions=[int(s.repetition) for s in demos.segments],
                         scale=demos.feature_scale, seed=seed, progress=progress,
                         distances=distances,
                         names=[f"{s.label} r{s.repetition}" for s in demos.segments])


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


def row_segments(demos, indices: Sequence[int], lag: int) -> tuple[Tensor, Tensor]:
    """Segment and repetition of each row of ``forward_data`` (``lag=1``) or
    ``inverse_data`` (``lag=2``) of the segments ``indices``, each shape (M,)."""
    return _row_groups(demos.episodes(), [int(s.repetition) for s in demos.segments],
                       indices, lag)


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


def fit_single(demos, train_indices: Sequence[int], model: ModelConfig, cluster: ClusterConfig,
               *, seed: int = 0, progress: bool = False, distances: Tensor | None = None
               ) -> tuple[InternalModel, dict]:
    """The single-module baseline: one forward/inverse pair on all training segments."""
    single_model = dataclasses.replace(model, forward_candidates=list(model.single_candidates))
    return _fit_one(demos.episodes(), demos.task, list(train_indices), single_model, cluster,
                    seed=seed, progress=progress, name="single", distances=distances,
                    repetitions=[int(s.repetition) for s in demos.segments],
                    scale=demos.feature_scale)


def action_scale(demos, indices: Sequence[int]) -> Tensor:
    """Standard deviation of (torque, grip) over the segments ``indices``, shape (2,)."""
    torque = torch.cat([torch.as_tensor(demos[i].torque) for i in indices])
    grip = torch.cat([torch.as_tensor(demos[i].grip) for i in indices])
    return torch.stack([torque.std(), grip.std()]).to(torch.float64)


# ----------------------------------------------------------------------------------------
# the generic entry: any task, episodes instead of a DemoSet
# ----------------------------------------------------------------------------------------

def fit_task_modules(episodes: Sequence, labels, task: Task, model: ModelConfig | None = None,
                     *, cluster: ClusterConfig | None = None,
                     train_indices: Sequence[int] | None = None, repetitions=None,
                     distances: Tensor | None = None, single: bool = False, seed: int = 0,
                     names: Sequence[str] | None = None, progress: bool = False
                     ) -> tuple[list[InternalModel], list[dict]]:
    """Fit one forward/inverse pair per cluster from plain episodes of any task.

    The same stage as :func:`fit_modules` (EM, the number of Gaussians by
    ``model.selection``, the size-aware ``reg_covar``, each cluster's reference trajectory),
    without a :class:`~torchmosaic.data.DemoSet`.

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
        The channels; its ``scale`` scales the series the barycenters are computed on.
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
    >>> modules, fits = fit_task_modules(episodes, clustering.labels, task, ModelConfig())
    >>> mixer = make_task_mixer(modules, task, MixerConfig(), episodes=episodes)
    """
    from torchmosaic.config import ClusterConfig as _ClusterConfig
    from torchmosaic.config import ModelConfig as _ModelConfig

    episodes = task.episodes(episodes, names)   # a bad episode is named before any fitting
    model = _ModelConfig() if model is None else model
    cluster = _ClusterConfig() if cluster is None else cluster
    train = list(range(len(episodes))) if train_indices is None else [int(i) for i in
                                                                       train_indices]
    if not train:
        raise ValueError("fit_task_modules: train_indices selects no episode")
    if repetitions is not None and len(repetitions) != len(episodes):
        raise ValueError(f"repetitions has {len(repetitions)} entries for {len(episodes)} "
                         "episodes; give one per episode")
    reps = None if repetitions is None else [int(r) for r in repetitions]
    if single:
        single_model = dataclasses.replace(model,
                                           forward_candidates=list(model.single_candidates))
        module, info = _fit_one(episodes, task, train, single_model, cluster, seed=seed,
                                progress=progress, name="single", distances=distances,
                                repetitions=reps, scale=task.scale)
        return [module], [info]
    labels = _check_labels(labels, len(episodes), names)
    return _fit_clusters(episodes, task, labels, train, model, cluster, repetitions=reps,
                         scale=task.scale, seed=seed, progress=progress, distances=distances,
                         names=names)


def episode_action_scale(episodes: Sequence, task: Task,
                         indices: Sequence[int] | None = None) -> Tensor:
    """Standard deviation of each action channel over the episodes ``indices``, (d_a,)."""
    episodes = task.episodes(episodes)
    chosen = range(len(episodes)) if indices is None else indices
    actions = torch.cat([episodes[i][1] for i in chosen]).to(torch.float64)
    return actions.std(0).clamp_min(1e-12)


def make_task_mixer(modules: Sequence[InternalModel], task: Task,
                    mixer: MixerConfig | None = None, *, episodes: Sequence | None = None,
                    action_scale: Tensor | None = None, hard_switch: bool = False,
                    rate: float | None = None) -> MosaicMixer:
    """A :class:`MosaicMixer` of any task with the options of ``mixer``.

    Parameters
    ----------
    modules : sequence of InternalModel
        From :func:`fit_task_modules`.
    task : Task
    mixer : MixerConfig, optional
        Defaults: ``MixerConfig()`` (the app's).
    episodes : sequence of (states, actions), optional
        The training episodes; their per-channel action standard deviation becomes
        ``action_scale`` when that is not given.
    action_scale : Tensor, shape (d_a,), optional
    hard_switch : bool
    rate : float, optional
        The episodes' sampling rate (Hz): the mixer's control period is ``1 / rate``
        (default: :class:`~torchmosaic.mosaic.MosaicMixer`'s ``dt``).
    """
    from torchmosaic.config import MixerConfig as _MixerConfig

    if action_scale is None and episodes is not None:
        action_scale = episode_action_scale(episodes, task)
    return make_mixer(modules, _MixerConfig() if mixer is None else mixer,
                      action_scale=action_scale, hard_switch=hard_switch, task=task, rate=rate)


def make_mixer(modules: Sequence[InternalModel], mixer: MixerConfig, *,
               action_scale: Tensor | None = None, hard_switch: bool = False,
               task: Task | None = BOTTLE, rate: float | None = None) -> MosaicMixer:
    """A :class:`MosaicMixer` with the options of ``mixer`` (``task``: the bottle's), its
    control period ``1 / rate`` (``rate``: the data's, Hz; None: the mixer's default)."""
    period = {} if rate is None else {"dt": 1.0 / float(rate)}
    return MosaicMixer(list(modules), smoothing=mixer.smoothing, task=task,
                       filter_domain=mixer.filter_domain,
                       responsibility=mixer.responsibility,
                       compensation_torque=mixer.compensation_torque, hard_switch=hard_switch,
                       desired=mixer.desired, desired_velocity=mixer.desired_velocity,
                       action_scale=action_scale, **period)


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
                own = own + own.new_tensor([mixer.compensation_torque]
                                           + [0.0] * (mixer.d_a - 1))
                result["rmse_oracle"][name] = sequence_rmse(own, sequences, scale)[0]
                result["rmse_by_cluster"][f"{name}_oracle"] = [
                    sequence_rmse(own, sequences, scale, labels == j)[0]
                    for j in range(n_clusters)]
    return result


def cycle_angle(demos, indices: Sequence[int] | None = None) -> float:
    """Mean demonstrated turning angle per cycle (rad): final minus initial angle."""
    indices = range(len(demos)) if indices is None else indices
    angles = [float(demos[i].angle[-1] - demos[i].angle[0]) for i in indices]
    return sum(angles) / len(angles)


# ----------------------------------------------------------------------------------------
# the whole learning half
# ----------------------------------------------------------------------------------------

@dataclass
class LearningResult:
    """Everything the learning half produces (the app writes it out)."""

    demos: object
    data_source: str
    distances: Tensor
    threshold: float
    clustering: Clustering
    train_indices: list[int]
    heldout_indices: list[int]
    mosaic: MosaicMixer
    single: MosaicMixer
    hard_switch: MosaicMixer
    module_fits: list[dict]
    single_fit: dict
    heldout: dict
    heldout_sequences: Sequences
    cycle_angle: float
    gradient: dict | None = None
    stage_seconds: dict = field(default_factory=dict)
    selection: str = "bic"


def learn(cfg: Config, *, progress: bool = True,
          on_stage: Callable[[str, float], None] | None = None) -> LearningResult:
    """Run the learning half: data, clustering, models, held-out evaluation.

    Parameters
    ----------
    cfg : Config
        A validated config (dataclasses).
    progress : bool
        Progress bars for the long steps.
    on_stage : callable(name, seconds), optional
        Called after each stage.
    """
    torch.manual_seed(cfg.seed)
    seconds: dict[str, float] = {}

    def done(name: str, start: float) -> None:
        seconds[name] = time.perf_counter() - start
        if on_stage is not None:     # first: the log line then says the stage's work is saved
            on_stage(name, seconds[name])
        log.info("stage %-8s %.2f s", name, seconds[name])

    start = time.perf_counter()
    demos, source = load_demonstrations(cfg.data, progress=progress)
    train_idx, test_idx = split_repetitions(demos, cfg.data.heldout_repetitions)
    log.info("data: %d segments (%d train, %d held out)", len(demos), len(train_idx),
             len(test_idx))
    done("data", start)

    start = time.perf_counter()
    distances, threshold, clustering = discover_modules(demos, cfg.cluster, progress=progress)
    log.info("cluster: threshold %.4g -> %d modules after %d passes", threshold,
             clustering.n_clusters, clustering.n_passes)
    done("cluster", start)

    start = time.perf_counter()
    untrained = clusters_without_training(clustering.labels, train_idx)
    if untrained:                      # the library's check, in the command line's words
        j = untrained[0]
        names = sorted({f"{demos[i].label} r{demos[i].repetition}"
                        for i in range(len(demos)) if int(clustering.labels[i]) == j})
        raise ConfigError(
            f"cluster {j + 1} of the clustering holds only held-out segments ({names}), so "
            "its module has nothing to train on", key="data.heldout_repetitions",
            fix="hold out another repetition (data.heldout_repetitions=[1]), or merge "
                "clusters with a higher cluster.threshold")
    modules, fits = fit_modules(demos, clustering.labels, train_idx, cfg.model, cfg.cluster,
                                seed=cfg.seed, progress=progress, distances=distances)
    single_module, single_fit = fit_single(demos, train_idx, cfg.model, cfg.cluster,
                                           seed=cfg.seed, progress=progress, distances=distances)
    scale = action_scale(demos, train_idx)
    mosaic = make_mixer(modules, cfg.mixer, action_scale=scale, rate=cfg.data.rate)
    single = make_mixer([single_module], cfg.mixer, action_scale=scale, rate=cfg.data.rate)
    done("model", start)

    heldout_seq = Sequences.from_segments([demos[i] for i in test_idx])
    heldout_labels = clustering.labels[test_idx]
    gradient = None
    if cfg.model.training == "gradient":
        start = time.perf_counter()
        before = action_rmse(mosaic, heldout_seq, mode="teacher")[0]
        before_rollout = action_rmse(mosaic, heldout_seq, mode="rollout")[0]
        train_seq = Sequences.from_segments([demos[i] for i in train_idx])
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
        demos=demos, data_source=source, distances=distances, threshold=threshold,
        clustering=clustering, train_indices=train_idx, heldout_indices=test_idx,
        mosaic=mosaic, single=single, hard_switch=hard, module_fits=fits,
        single_fit=single_fit, heldout=heldout, heldout_sequences=heldout_seq,
        cycle_angle=cycle_angle(demos, train_idx), gradient=gradient, stage_seconds=seconds,
        selection=cfg.model.selection)
