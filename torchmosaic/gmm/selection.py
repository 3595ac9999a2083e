"""Choosing the number of components: BIC, AIC, BIC with the effective sample size, held-out
likelihood (the paper's Fig. 9 uses BIC).

100 Hz trajectory samples are far from independent, so `select_n_components` also offers BIC
with the effective sample size of autocorrelated segments (`effective_sample_size`) and
held-out likelihood. The candidates are fitted by the batched EM engine in a few padded
batches, in ascending chunks, and the sweep stops once the criterion has not improved for
``patience`` candidates. Held-out selection over segments uses a few grouped folds
(:func:`grouped_folds`, scikit-learn's ``GroupKFold``), not one fold per segment.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from torchmosaic.gmm._validation import _naming_reg_covar
from torchmosaic.gmm.em import (
    _EMState,
    _Features,
    _log_likelihood,
    _run_starts,
    _warn_not_converged,
)
from torchmosaic.gmm.mixture import GaussianMixture
from torchmosaic.progress import bar

#: Grouped folds of ``criterion="heldout"`` when only ``groups`` is given (scikit-learn's
#: ``GroupKFold`` default).
N_FOLDS = 5
#: Candidates without improvement after which a sweep stops (``patience``).
PATIENCE = 3


def _buckets(candidates: list[int], max_columns: int) -> list[list[int]]:
    """Group candidate sizes (sorted descending) so that each batch's padded width
    len(bucket) * max(bucket) stays under ``max_columns`` and wastes little padding."""
    order = sorted(candidates, reverse=True)
    groups: list[list[int]] = []
    for k in order:
        if groups:
            g = groups[-1]
            width = (len(g) + 1) * g[0]
            if width <= max(max_columns, g[0]) and width <= 1.3 * (sum(g) + k):
                g.append(k)
                continue
        groups.append([k])
    return groups


CRITERIA = ("bic", "aic", "bic_effective", "heldout")


def autocorrelation_time(x, *, window: float = 5.0) -> Tensor:
    """Integrated autocorrelation time of each column of a series (Sokal's windowed estimate).

    ``tau = 1 + 2 sum_{t=1}^{M} rho(t)``, with ``rho`` the empirical autocorrelation and ``M``
    the smallest lag with ``M >= window * tau(M)`` (Sokal 1997; emcee uses the same rule). A
    series of ``T`` samples then carries about ``T / tau`` independent ones. For an AR(1)
    process with coefficient ``phi``, ``tau = (1 + phi) / (1 - phi)``.

    Parameters
    ----------
    x : Tensor, shape (T,) or (T, D)
        One series, rows in time order.
    window : float
        Sokal's window constant ``c`` (> 0).

    Returns
    -------
    Tensor, shape (D,) (or () for a 1-D input)
        Each column's ``tau``, clipped to ``[1, T]``; 1 for a constant column.
    """
    x = torch.as_tensor(x).detach().to("cpu", torch.float64)
    squeeze = x.dim() == 1
    x = x.reshape(x.shape[0], -1)
    t = x.shape[0]
    if t < 2:
        out = torch.ones(x.shape[1], dtype=torch.float64)
        return out[0] if squeeze else out
    centred = x - x.mean(0)
    size = 1 << (2 * t - 1).bit_length()  # zero-padded FFT: linear, not circular, correlation
    spectrum = torch.fft.rfft(centred, n=size, dim=0)
    acov = torch.fft.irfft(spectrum * spectrum.conj(), n=size, dim=0)[:t]  # (T, D)
    var = acov[0]
    rho = acov / torch.where(var > 0, var, torch.ones_like(var))
    taus = 2.0 * torch.cumsum(rho, 0) - 1.0  # tau(M) for M = 0..T-1
    lags = torch.arange(t, dtype=torch.float64).unsqueeze(-1)
    stop = lags >= window * taus  # (T, D)
    first = torch.where(stop.any(0), stop.float().argmax(0), torch.full_like(var, t - 1).long())
    tau = taus.gather(0, first.unsqueeze(0)).squeeze(0).clamp(1.0, float(t))
    tau = torch.where(var > 0, tau, torch.ones_like(tau))
    return tau[0] if squeeze else tau


def effective_sample_size(x, groups=None, *, window: float = 5.0) -> float:
    """Independent samples in a set of autocorrelated segments: ``sum_s T_s / tau_s``.

    ``tau_s`` is the largest integrated autocorrelation time (:func:`autocorrelation_time`)
    over the columns of segment ``s``: the slowest feature bounds the independent evidence.

    Parameters
    ----------
    x : Tensor, shape (N, D)
        Rows of all segments, each segment's rows in time order.
    groups : Tensor or array of int, shape (N,), optional
        Segment of each row (rows of one segment need not be contiguous, but keep their
        order). None: all rows form one series.
    window : float
        See :func:`autocorrelation_time`.

    Returns
    -------
    float, between ``number of segments`` and ``N``.
    """
    x = torch.as_tensor(x).detach().to("cpu", torch.float64)
    if groups is None:
        return float(x.shape[0] / autocorrelation_time(x, window=window).amax())
    groups = torch.as_tensor(np.asarray(groups)).reshape(-1)
    total = 0.0
    for g in torch.unique(groups).tolist():
        rows = x[groups == g]
        total += rows.shape[0] / float(autocorrelation_time(rows, window=window).amax())
    return total


def _group_labels(values, n: int, name: str) -> Tensor:
    try:
        labels = torch.as_tensor(np.asarray(values)).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a sequence of segment ids, one per row ({err}).") from err
    if labels.numel() != n:
        raise ValueError(f"{name} has {labels.numel()} entries but x has {n} rows: give one "
                         f"id per row of x.")
    return labels


def grouped_folds(groups, n_folds: int = N_FOLDS) -> Tensor:
    """The fold of each row: whole groups in ``min(n_folds, number of groups)`` folds.

    scikit-learn's ``GroupKFold`` (without shuffling) assignment: the groups, largest first
    (ties: the later group first), each go to the fold with the fewest rows so far, so the
    folds hold about the same number of rows and no group is split.

    Parameters
    ----------
    groups : Tensor or array, shape (N,)
        The group (segment) of each row.
    n_folds : int
        Folds wanted (>= 2); fewer groups than that give one fold per group.

    Returns
    -------
    Tensor of int64, shape (N,)
        The fold ``0 .. F-1`` of each row; fold ``f`` is the ``f``-th test set of
        ``GroupKFold(F).split(x, groups=groups)``.
    """
    if isinstance(n_folds, bool) or not isinstance(n_folds, (int, np.integer)) or n_folds < 2:
        raise ValueError(f"n_folds must be an integer >= 2 (the grouped folds of "
                         f"criterion='heldout'); got {n_folds!r}.")
    labels = np.asarray(torch.as_tensor(np.asarray(groups)).reshape(-1))
    unique, group_of_row = np.unique(labels, return_inverse=True)
    folds = min(int(n_folds), len(unique))
    sizes = np.bincount(group_of_row)
    order = np.argsort(sizes, kind="stable")[::-1]      # GroupKFold's order
    rows_in_fold = np.zeros(folds)
    fold_of_group = np.zeros(len(unique), dtype=np.int64)
    for g in order:
        lightest = int(np.argmin(rows_in_fold))
        rows_in_fold[lightest] += sizes[g]
        fold_of_group[g] = lightest
    return torch.from_numpy(fold_of_group[group_of_row])


def _chunks(cands: list[int], patience: int | None) -> list[list[int]]:
    """The ascending candidates in chunks of ``patience`` (all at once without patience):
    the sweep can stop after any chunk."""
    if patience is None:
        return [cands]
    return [cands[i:i + patience] for i in range(0, len(cands), patience)]


def _stalled(scores: dict[int, float], patience: int | None) -> bool:
    """Whether ``patience`` or more candidates above the best (lowest) score fail to beat it."""
    if patience is None:
        return False
    order = sorted(scores)
    best = min(order, key=scores.get)
    return len(order) - 1 - order.index(best) >= patience


def _sweep(xc: Tensor, cands: list[int], *, init: str, seed: int, reg_covar: float,
           max_iter: int, tol: float, n_init: int, sw: Tensor | None, progress: bool,
           batched: bool, evaluate: Tensor | None = None) -> dict[int, dict]:
    """EM for every candidate size on the centred rows ``xc`` (N, D), in padded batches.

    Returns, per K, the best of its ``n_init`` restarts (`_run_starts`: the first is the
    ``n_init=1`` one): parameters (centred coordinates), ``n_iter``, ``converged``,
    ``lower_bound``, ``history``, ``total`` (the weighted log-likelihood of ``xc``) and, when
    ``evaluate`` (M, D) is given, ``evaluate_total`` (the log-likelihood of those rows).
    """
    groups = _buckets(cands, 512) if batched else [[k] for k in cands]
    fits: dict[int, dict] = {}
    for group in groups:
        with torch.no_grad(), _naming_reg_covar(reg_covar):
            result = _run_starts(xc, group, int(n_init), init, None, reg_covar=reg_covar,
                                 max_iter=int(max_iter), tol=float(tol), sample_weight=sw,
                                 progress=progress, desc=f"EM K={group[-1]}..{group[0]}",
                                 seed=seed)
            # log-likelihood of the final parameters (one more batched E-step)
            final = _EMState(result["log_weights"], result["means"], result["covariances"],
                             result["valid"])
            log_norm = _log_likelihood(_Features(xc, None), final)
            total = (log_norm.sum(0) if sw is None else sw @ log_norm).cpu()  # (B,)
            held = (None if evaluate is None
                    else _log_likelihood(_Features(evaluate, None), final).sum(0).cpu())
        for gi, k in enumerate(group):
            rows = list(range(gi * int(n_init), (gi + 1) * int(n_init)))
            best = rows[int(torch.argmax(result["lower_bound"][rows]))]
            fits[k] = {"log_weights": result["log_weights"][best, :k],
                       "means": result["means"][best, :k],
                       "covariances": result["covariances"][best, :k],
                       "n_iter": int(result["n_iter"][best]),
                       "converged": bool(result["converged"][best]),
                       "lower_bound": float(result["lower_bound"][best]),
                       "history": result["history"][best],
                       "total": float(total[best]),
                       "evaluate_total": None if held is None else float(held[best])}
    return fits


def select_n_components(x, candidates: Iterable[int], *, criterion: str = "bic",
                        groups=None, folds=None, n_folds: int = N_FOLDS,
                        patience: int | None = PATIENCE, reg_covar: float = 1e-6,
                        max_iter: int = 200, tol: float = 1e-4, init: str = "kmeans++",
                        n_init: int = 1, seed: int = 0, sample_weight=None,
                        progress: bool = False, batched: bool = True,
                        dtype: torch.dtype | None = None, device=None
                        ) -> tuple[GaussianMixture, dict[int, float]]:
    """Choose the number of components (the paper's Fig. 9 uses BIC).

    The candidates are fitted by EM in padded batches (several K at once), each model with
    its own convergence test, in ascending chunks of ``patience`` candidates; the sweep
    stops after a chunk once the ``patience`` candidates above the best one so far all
    score worse. Each candidate ``K`` starts as ``GaussianMixture(K).fit(x, seed=seed)``
    does, whatever else shares its batch, chunk or fold, so stopping early never changes
    the score of a candidate it fitted. Every criterion is "lower is better":

    - ``"bic"``: ``-2 L + p log N`` (``L`` the log-likelihood, ``p`` the free parameters),
      every row counted as an independent sample;
    - ``"aic"``: ``-2 L + 2 p``;
    - ``"bic_effective"``: ``-2 (N_eff / N) L + p log N_eff``, with ``N_eff``
      (:func:`effective_sample_size`) the rows of each segment (``groups``) divided by its
      integrated autocorrelation time. Rows of a smooth 100 Hz trajectory are not
      independent, and plain BIC then keeps adding components;
    - ``"heldout"``: ``-2`` times the log-likelihood of held-out rows: for each fold
      (``folds``, or else ``n_folds`` grouped folds of ``groups``), every candidate is
      fitted on the other folds and scored on this one; the chosen K is then refitted on
      all rows.

    Parameters
    ----------
    x : Tensor, shape (N, D)
    candidates : iterable of int
        Numbers of components to try.
    criterion : {"bic", "aic", "bic_effective", "heldout"}
    groups : Tensor or array of int, shape (N,), optional
        The segment (one contiguous recording) of each row, rows of a segment in time order.
        Needed by ``"bic_effective"`` (without it all rows are one series) and, unless
        ``folds`` is given, by ``"heldout"``, which then splits the segments into
        ``n_folds`` grouped folds (:func:`grouped_folds`).
    folds : Tensor or array of int, shape (N,), optional
        The held-out fold of each row for ``"heldout"`` (e.g. the repetition of its segment:
        leave one repetition out in turn). At least 2 distinct values. Overrides
        ``n_folds``.
    n_folds : int
        Grouped folds of ``"heldout"`` when only ``groups`` is given (default 5, as
        scikit-learn's ``GroupKFold``; fewer segments give one fold per segment). Each
        segment lies whole in one fold. Before, every segment was its own fold, which
        costs one sweep per segment.
    patience : int or None
        Stop the sweep once this many candidates above the best one have not improved on
        it (default 3; ``None`` fits every candidate). The candidates are taken in
        ascending order, so a criterion with a single minimum ends the sweep a few
        candidates past it. The returned scores hold the candidates fitted.
    reg_covar, max_iter, tol, init, n_init, seed, sample_weight, progress
        As in `GaussianMixture.fit` (``init="params"`` is not available here). With
        ``progress``, a bar counts the candidate fits (per fold for ``"heldout"``) besides
        each EM batch's bar.
    batched : bool
        Fit several candidates per EM batch (default) or one at a time.
    dtype, device
        Where to fit; default: those of ``x`` if it is a floating tensor, else float64 CPU.

    Returns
    -------
    best : GaussianMixture
        The fitted model (on all rows) with the lowest criterion.
    scores : dict int -> float
        The criterion for each candidate fitted (for ``"heldout"``, of the candidates
        small enough for every fold's training rows; with ``patience``, up to where the
        sweep stopped).
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion={criterion!r} is not known: use one of {list(CRITERIA)}.")
    if init == "params":
        raise ValueError("init='params' is not available in select_n_components: use "
                         "'kmeans++', 'kmeans' or 'random'.")
    cands = sorted({int(k) for k in candidates})
    if not cands or cands[0] < 1:
        raise ValueError(f"candidates must be positive integers; got {list(candidates)}.")
    if patience is not None and (isinstance(patience, bool) or
                                 not isinstance(patience, (int, np.integer)) or patience < 1):
        raise ValueError(f"patience must be an integer >= 1 (candidates without improvement "
                         f"before the sweep stops) or None (fit every candidate); got "
                         f"{patience!r}.")
    patience = None if patience is None else int(patience)
    if dtype is None:
        dtype = x.dtype if isinstance(x, Tensor) and x.is_floating_point() else torch.float64
    if device is None:
        device = x.device if isinstance(x, Tensor) else torch.device("cpu")
    probe = GaussianMixture(cands[-1], int(np.shape(x)[-1]) if np.ndim(x) >= 1 else 1,
                            reg_covar=reg_covar, dtype=dtype, device=device)
    xc, center, sw = probe._prepare_fit(x, sample_weight)
    n, d = xc.shape
    if groups is not None:
        groups = _group_labels(groups, n, "groups")
    if folds is not None:
        folds = _group_labels(folds, n, "folds")
    options = {"init": init, "seed": int(seed),
               "reg_covar": reg_covar, "max_iter": max_iter, "tol": tol, "n_init": n_init,
               "progress": progress, "batched": batched}
    unconverged: list[tuple[str, list[float]]] = []   # (which fit, its history)

    def warn_unconverged() -> None:
        if unconverged and int(max_iter) > 0:
            _warn_not_converged(f"select_n_components({criterion!r})", unconverged,
                                int(max_iter), float(tol), stacklevel=4)

    def note(fits: dict[int, dict], where: str = "") -> None:
        unconverged.extend((f"the best start of K={k}{where}", fit["history"])
                           for k, fit in fits.items() if not fit["converged"])

    def model_from(k: int, fit: dict) -> GaussianMixture:
        model = GaussianMixture(k, d, reg_covar=reg_covar, dtype=dtype, device=device)
        with torch.no_grad():
            model._set_from_state(fit["log_weights"], fit["means"] + center, fit["covariances"])
        model.n_iter_ = fit["n_iter"]
        model.converged_ = fit["converged"]
        model.lower_bound_ = fit["lower_bound"]
        model.lower_bounds_ = fit["history"]
        return model

    if criterion == "heldout":
        if folds is not None:
            fold_of = folds
        elif groups is not None:
            fold_of = grouped_folds(groups, n_folds)
        else:
            raise ValueError("criterion='heldout' needs folds (the held-out fold of each row, "
                             "e.g. its repetition) or groups (its segment).")
        values = torch.unique(fold_of).tolist()
        if len(values) < 2:
            raise ValueError(f"criterion='heldout' needs at least 2 folds; got {values}.")
        fold_of = fold_of.to(xc.device)
        smallest = min(int((fold_of != v).sum()) for v in values)
        kept = [k for k in cands if k <= smallest]
        if not kept:
            raise ValueError(f"no candidate fits the smallest training fold ({smallest} rows): "
                             "use fewer components.")
        scores: dict[int, float] = {}
        with bar(len(kept) * len(values), enabled=progress, desc="heldout: K x fold",
                 unit="fit") as count:
            for chunk in _chunks(kept, patience):
                part = dict.fromkeys(chunk, 0.0)
                for v in values:
                    train = fold_of != v
                    fits = _sweep(xc[train], chunk, sw=None if sw is None else sw[train],
                                  evaluate=xc[~train], **options)
                    note(fits, f" without fold {v}")
                    for k in chunk:
                        part[k] += -2.0 * fits[k]["evaluate_total"]
                    count.update(len(chunk))
                scores.update(part)
                if _stalled(scores, patience):
                    break
        best_k = min(scores, key=scores.get)
        refit = _sweep(xc, [best_k], sw=sw, **options)
        note(refit, " on all rows")
        warn_unconverged()
        return model_from(best_k, refit[best_k]), scores

    total_weight = float(n if sw is None else sw.sum())
    if criterion == "bic_effective":
        n_eff = effective_sample_size(xc, None if groups is None else groups.cpu())
        n_eff = min(n_eff, total_weight)
        shrink, penalty = n_eff / total_weight, math.log(n_eff)
    else:
        shrink, penalty = 1.0, (math.log(n) if criterion == "bic" else 2.0)
    fits, scores = {}, {}
    with bar(len(cands), enabled=progress, desc=f"{criterion}: K", unit="fit") as count:
        for chunk in _chunks(cands, patience):
            part = _sweep(xc, chunk, sw=sw, **options)
            note(part)
            for k in chunk:
                n_params = (k - 1) + k * d + k * d * (d + 1) // 2
                scores[k] = -2.0 * shrink * part[k]["total"] + n_params * penalty
            fits.update(part)
            count.update(len(chunk))
            if _stalled(scores, patience):
                break
    warn_unconverged()
    best_k = min(scores, key=scores.get)
    return model_from(best_k, fits[best_k]), scores


GaussianMixture.select_n_components = staticmethod(select_n_components)
