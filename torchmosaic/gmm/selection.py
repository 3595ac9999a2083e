"""Choosing the number of components: BIC, AIC, BIC with the effective sample size, held-out
likelihood (the paper's Fig. 9 uses BIC).

100 Hz trajectory samples are far from independent, so `select_n_components` also offers BIC
with the effective sample size of autocorrelated segments (`effective_sample_size`) and
held-out likelihood. All candidates are fitted by the batched EM engine in a few padded
batches.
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
    _start_generators,
    _warn_not_converged,
)
from torchmosaic.gmm.mixture import GaussianMixture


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


def _sweep(xc: Tensor, cands: list[int], *, init: str, generators: tuple, reg_covar: float,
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
            result = _run_starts(xc, group, int(n_init), init, generators, reg_covar=reg_covar,
                                 max_iter=int(max_iter), tol=float(tol), sample_weight=sw,
                                 progress=progress, desc=f"EM K={group[-1]}..{group[0]}")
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
                        groups=None, folds=None, reg_covar: float = 1e-6, max_iter: int = 200,
                        tol: float = 1e-4, init: str = "kmeans++", n_init: int = 1,
                        seed: int = 0, sample_weight=None, progress: bool = False,
                        batched: bool = True, dtype: torch.dtype | None = None, device=None
                        ) -> tuple[GaussianMixture, dict[int, float]]:
    """Choose the number of components (the paper's Fig. 9 uses BIC).

    All candidates are fitted by EM in a few padded batches (several K at once), each model
    with its own convergence test. Every criterion is "lower is better":

    - ``"bic"``: ``-2 L + p log N`` (``L`` the log-likelihood, ``p`` the free parameters),
      every row counted as an independent sample;
    - ``"aic"``: ``-2 L + 2 p``;
    - ``"bic_effective"``: ``-2 (N_eff / N) L + p log N_eff``, with ``N_eff``
      (:func:`effective_sample_size`) the rows of each segment (``groups``) divided by its
      integrated autocorrelation time. Rows of a smooth 100 Hz trajectory are not
      independent, and plain BIC then keeps adding components;
    - ``"heldout"``: ``-2`` times the log-likelihood of held-out rows: for each fold
      (``folds``, default ``groups``), every candidate is fitted on the other folds and
      scored on this one; the chosen K is then refitted on all rows.

    Parameters
    ----------
    x : Tensor, shape (N, D)
    candidates : iterable of int
        Numbers of components to try.
    criterion : {"bic", "aic", "bic_effective", "heldout"}
    groups : Tensor or array of int, shape (N,), optional
        The segment (one contiguous recording) of each row, rows of a segment in time order.
        Needed by ``"bic_effective"`` (without it all rows are one series) and, unless
        ``folds`` is given, by ``"heldout"``.
    folds : Tensor or array of int, shape (N,), optional
        The held-out fold of each row for ``"heldout"`` (e.g. the repetition of its segment:
        leave one repetition out in turn). At least 2 distinct values.
    reg_covar, max_iter, tol, init, n_init, seed, sample_weight, progress
        As in `GaussianMixture.fit` (``init="params"`` is not available here).
    batched : bool
        Fit several candidates per EM batch (default) or one at a time.
    dtype, device
        Where to fit; default: those of ``x`` if it is a floating tensor, else float64 CPU.

    Returns
    -------
    best : GaussianMixture
        The fitted model (on all rows) with the lowest criterion.
    scores : dict int -> float
        The criterion for each candidate (for ``"heldout"``, the candidates small enough
        for every fold's training rows).
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion={criterion!r} is not known: use one of {list(CRITERIA)}.")
    if init == "params":
        raise ValueError("init='params' is not available in select_n_components: use "
                         "'kmeans++', 'kmeans' or 'random'.")
    cands = sorted({int(k) for k in candidates})
    if not cands or cands[0] < 1:
        raise ValueError(f"candidates must be positive integers; got {list(candidates)}.")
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
    options = {"init": init, "generators": _start_generators(seed, xc.device),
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
        fold_of = folds if folds is not None else groups
        if fold_of is None:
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
        scores = dict.fromkeys(kept, 0.0)
        for v in values:
            train = fold_of != v
            fits = _sweep(xc[train], kept, sw=None if sw is None else sw[train],
                          evaluate=xc[~train], **options)
            note(fits, f" without fold {v}")
            for k in kept:
                scores[k] += -2.0 * fits[k]["evaluate_total"]
        best_k = min(scores, key=scores.get)
        refit = _sweep(xc, [best_k], sw=sw, **options)
        note(refit, " on all rows")
        warn_unconverged()
        return model_from(best_k, refit[best_k]), scores

    fits = _sweep(xc, cands, sw=sw, **options)
    note(fits)
    warn_unconverged()
    total_weight = float(n if sw is None else sw.sum())
    if criterion == "bic_effective":
        n_eff = effective_sample_size(xc, None if groups is None else groups.cpu())
        n_eff = min(n_eff, total_weight)
        shrink, penalty = n_eff / total_weight, math.log(n_eff)
    else:
        shrink, penalty = 1.0, (math.log(n) if criterion == "bic" else 2.0)
    scores = {}
    for k in cands:
        n_params = (k - 1) + k * d + k * d * (d + 1) // 2
        scores[k] = -2.0 * shrink * fits[k]["total"] + n_params * penalty
    best_k = min(scores, key=scores.get)
    return model_from(best_k, fits[best_k]), {k: scores[k] for k in cands}


GaussianMixture.select_n_components = staticmethod(select_n_components)
