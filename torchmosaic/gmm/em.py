"""The batched EM engine: E- and M-steps for B mixtures at once, and their initialisation.

Several independent mixtures (a batch of ``B`` models of at most ``K`` components each, unused
components padded with ``-inf`` mixing logits) are fitted together, each with its own
convergence test (scikit-learn's semantics). One model is ``B = 1``; `select_n_components`
and ``n_init > 1`` use larger batches. Nothing here records autograd graphs.

The E-step evaluates ``log w_k + log N(x | k)`` with the expanded quadratic form of
:func:`torchmosaic.gmm.density.quadratic_coefficients` (one GEMM of per-point features
against per-component coefficients), and the exact form
(:func:`torchmosaic.gmm.density.whitened_log_prob`) for the few components the expansion
would round badly.

Small problems (the models of a module: a few hundred rows, a few dozen components) run on
one CPU thread (`_threads_for`): their GEMMs and batched Cholesky factorizations are too
small to split, and on shared cores the threads' synchronization made them up to 8x slower.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Sequence

import torch
from torch import Tensor

from torchmosaic.gmm._validation import _convergence_warning
from torchmosaic.gmm.density import (
    _BLOCK_BYTES,
    _chunk_rows,
    expansion_is_inexact,
    log_normalizer,
    precision_factors,
    quadratic_coefficients,
    whitened_log_prob,
)
from torchmosaic.progress import bar

#: Below this many ``rows x features x components`` per EM iteration (about 33 M: every model
#: of a module, and the single baseline of README's Task example), EM on the CPU runs on
#: one thread (`_threads_for`).
_ONE_THREAD_WORK = 1 << 25


@contextlib.contextmanager
def _threads_for(x: Tensor, n_columns: int) -> Iterator[None]:
    """Run the enclosed EM on one CPU thread when it is small: ``x`` (N, D) the rows,
    ``n_columns`` the components of the whole batch. Restores torch's thread count after."""
    n, d = x.shape
    work = n * (1 + d + d * (d + 1) // 2) * max(int(n_columns), 1)
    threads = torch.get_num_threads()
    if x.device.type != "cpu" or threads == 1 or work >= _ONE_THREAD_WORK:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)

_LLOYD_ITERATIONS = 20

class _EMState:
    """Parameters of B mixtures of at most K components, in data coordinates shifted by
    ``center``. ``valid`` (B, K) marks real (unpadded) components."""

    def __init__(self, log_weights: Tensor, means: Tensor, covariances: Tensor, valid: Tensor,
                 padded: bool | None = None):
        self.log_weights = log_weights  # (B, K)
        self.means = means  # (B, K, D)
        self.covariances = covariances  # (B, K, D, D)
        self.valid = valid  # (B, K)
        self.padded = bool((~valid).any()) if padded is None else padded
        self.refresh()

    def refresh(self) -> None:
        b, k, d = self.means.shape
        chol, inv_chol, precisions = precision_factors(self.covariances.reshape(b * k, d, d))
        self.inv_chol = inv_chol  # (BK, D, D), L^-1
        self.precisions = precisions  # (BK, D, D)
        self.log_norm = log_normalizer(self.log_weights.reshape(-1), chol)  # (BK,)

    def select(self, rows: Tensor) -> _EMState:
        s = object.__new__(_EMState)
        b, k, d = self.means.shape
        s.log_weights = self.log_weights[rows]
        s.means = self.means[rows]
        s.covariances = self.covariances[rows]
        s.valid = self.valid[rows]
        s.padded = self.padded
        s.inv_chol = self.inv_chol.view(b, k, d, d)[rows].reshape(-1, d, d)
        s.precisions = self.precisions.view(b, k, d, d)[rows].reshape(-1, d, d)
        s.log_norm = self.log_norm.view(b, k)[rows].reshape(-1)
        return s


class _Features:
    """Per-point features ``[1, x, x_i x_j (i <= j)]`` (N, F) shared by the E- and M-steps, so
    each step is one GEMM against them. ``weighted`` holds the same rows times the sample
    weights (the M-step sums)."""

    def __init__(self, x: Tensor, sample_weight: Tensor | None):
        n, d = x.shape
        rows, cols = torch.triu_indices(d, d, device=x.device)
        self.x = x
        self.d = d
        self.rows, self.cols = rows, cols
        self.matrix = torch.cat([torch.ones(n, 1, dtype=x.dtype, device=x.device), x,
                                 x[:, rows] * x[:, cols]], 1)  # (N, 1 + D + D(D+1)/2)
        self.weighted = (self.matrix if sample_weight is None
                         else self.matrix * sample_weight.unsqueeze(-1))
        # (F, N) copy for the M-step GEMM: F^T @ resp is ~2.5x faster than resp^T @ F here
        self.weighted_t = self.weighted.T.contiguous()
        # position of (i, j) in the packed upper triangle, for unpacking (D, D)
        unpack = torch.empty(d, d, dtype=torch.long, device=x.device)
        unpack[rows, cols] = torch.arange(rows.numel(), device=x.device)
        unpack[cols, rows] = torch.arange(rows.numel(), device=x.device)
        self.unpack = unpack.reshape(-1)


def _log_prob_coefficients(state: _EMState, feats: _Features) -> tuple[Tensor, Tensor]:
    """Coefficients (F, B*K) such that ``features @ coef`` is ``log w_k + log N(x | k)``
    (:func:`~torchmosaic.gmm.density.quadratic_coefficients`), and the components (flat
    indices) that must be evaluated exactly instead (`_exact_log_prob`).

    The expansion makes the E-step one GEMM of the features (N, F) with these coefficients
    instead of building an (N, K, D) tensor.
    """
    b, k, d = state.means.shape
    mu = state.means.reshape(b * k, d)
    prec = state.precisions  # (BK, D, D)
    coef = quadratic_coefficients(state.log_norm, mu, prec, feats.rows, feats.cols)
    var = state.covariances.reshape(b * k, d, d).diagonal(dim1=-2, dim2=-1)
    risky = expansion_is_inexact(mu, var, prec)
    if state.padded:
        risky &= state.valid.reshape(-1)
    return coef, risky.nonzero()[:, 0]


def _exact_log_prob(x: Tensor, state: _EMState, idx: Tensor) -> Tensor:
    """``log w_k + log N(x | k)`` from differences ``x - mu_k``, for flat components idx (R,).
    Returns (N, R)."""
    d = x.shape[1]
    return whitened_log_prob(x, state.means.reshape(-1, d)[idx], state.inv_chol[idx],
                             state.log_norm[idx])


def _log_likelihood(feats: _Features, state: _EMState) -> Tensor:
    """Per-point log-likelihood of every model, log p(x_n | model b), shape (N, B)."""
    x = feats.x
    n = x.shape[0]
    b, k, _ = state.means.shape
    coef, risky = _log_prob_coefficients(state, feats)
    out = torch.empty(n, b, dtype=x.dtype, device=x.device)
    step = _chunk_rows(n, b * k)
    for start in range(0, n, step):
        stop = min(n, start + step)
        block = feats.matrix[start:stop] @ coef
        if risky.numel():
            block.index_copy_(1, risky, _exact_log_prob(x[start:stop], state, risky))
        out[start:stop] = _normalize(block.view(stop - start, b, k))[0]
    return out


def _normalize(log_prob: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Unnormalised responsibilities from log_prob (N, B, K), in place.

    Returns log_norm (N, B), ``e = exp(log_prob - max)`` (N, B, K) and ``1 / sum_k e``
    (N, B, 1): the responsibilities are ``e / sum_k e``. Log-ratios are clamped just above
    the log of the smallest normal number before ``exp`` (a responsibility below ~1e-307
    instead of 0): torch's exp is several times slower on inputs that underflow.
    """
    top = log_prob.amax(-1, keepdim=True)  # (N, B, 1)
    floor = math.log(torch.finfo(log_prob.dtype).tiny) + 1.0
    e = log_prob.sub_(top).clamp_min_(floor).exp_()
    total = e.sum(-1, keepdim=True)
    log_norm = (top + total.log()).squeeze(-1)
    return log_norm, e, total.reciprocal_()


def _params_from_sums(feats: _Features, sums: Tensor, valid: Tensor, reg_covar: float,
                      resp_columns, padded: bool | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """scikit-learn's ``_estimate_gaussian_parameters`` from the responsibility-weighted
    feature sums (F, B*K) = sum_n r_nk [1, x_n, x_n x_n'].

    Where the uncentred second moment would cancel badly (mu^2 >> variance), the covariance
    is recomputed from centred differences with ``resp_columns(idx) -> (N, R)`` (the
    responsibilities, times the sample weights, of those flat components).
    Returns log_weights (B, K), means (B, K, D), covariances (B, K, D, D) with ``reg_covar``
    added to the diagonal.
    """
    x, d = feats.x, feats.d
    b, k = valid.shape
    sums = sums.T  # (BK, F)
    eps = torch.finfo(x.dtype).eps
    nk = sums[:, 0] + 10 * eps  # (BK,)  as scikit-learn
    inv_nk = nk.reciprocal().unsqueeze(-1)
    means = sums[:, 1:1 + d] * inv_nk  # (BK, D)
    second = (sums[:, 1 + d:][:, feats.unpack] * inv_nk).view(b * k, d, d)
    cov = second - means.unsqueeze(-1) * means.unsqueeze(-2)  # (BK, D, D)
    # cancellation guard (a negative variance counts as risky too)
    var = cov.diagonal(dim1=-2, dim2=-1)
    risky = (means.square() > (var + reg_covar) * (1e-10 / eps)).any(-1)
    if bool(risky.any()):
        idx = risky.nonzero()[:, 0]
        weights = resp_columns(idx)  # (N, R)
        diff = x.unsqueeze(0) - means[idx].unsqueeze(1)  # (R, N, D)
        cov[idx] = ((diff * weights.T.unsqueeze(-1)).mT @ diff) / nk[idx].view(-1, 1, 1)
    var.add_(reg_covar)
    nk = nk.view(b, k)
    if bool((~valid).any()) if padded is None else padded:
        nk = nk.masked_fill(~valid, 0.0)
        log_weights = (nk / nk.sum(-1, keepdim=True)).log().masked_fill(~valid, -math.inf)
    else:
        log_weights = nk.log() - nk.sum(-1, keepdim=True).log()
    return log_weights, means.view(b, k, d), cov.view(b, k, d, d)


def _m_step(feats: _Features, resp: Tensor, valid: Tensor, reg_covar: float
            ) -> tuple[Tensor, Tensor, Tensor]:
    """M-step from explicit responsibilities resp (N, B, K) (used by the initialisation)."""
    n = resp.shape[0]
    flat = resp.reshape(n, -1)
    sums = feats.weighted_t @ flat  # (F, BK)

    def resp_columns(idx):
        cols = flat[:, idx]
        return cols if feats.weighted is feats.matrix else cols * feats.weighted[:, :1]

    return _params_from_sums(feats, sums, valid, reg_covar, resp_columns)


def _em_iteration(feats: _Features, state: _EMState, reg_covar: float,
                  sample_weight: Tensor | None, work: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One E-step and M-step for the B models of ``state``, in row blocks that fit in cache.

    Returns the mean log-likelihood under the current parameters (B,) and the new
    log_weights (B, K), means (B, K, D), covariances (B, K, D, D).
    """
    x = feats.x
    n = x.shape[0]
    b, k, _ = state.means.shape
    width = b * k
    coef, risky = _log_prob_coefficients(state, feats)
    sums = torch.zeros(coef.shape[0], width, dtype=x.dtype, device=x.device)
    log_norm = torch.empty(n, b, dtype=x.dtype, device=x.device)
    step = _chunk_rows(n, width)
    for start in range(0, n, step):
        stop = min(n, start + step)
        m = stop - start
        block = torch.mm(feats.matrix[start:stop], coef, out=work[:m * width].view(m, width))
        if risky.numel():
            block.index_copy_(1, risky, _exact_log_prob(x[start:stop], state, risky))
        norm, e, inv_total = _normalize(block.view(m, b, k))
        log_norm[start:stop] = norm
        weighted_t = feats.weighted_t[:, start:stop]
        if b == 1:  # scale the (F, m) features rather than the (m, K) responsibilities
            sums.addmm_(weighted_t * inv_total.view(1, m), e.view(m, width))
        else:
            sums.addmm_(weighted_t, e.mul_(inv_total).view(m, width))
    lb = _weighted_mean_loglik(log_norm, sample_weight)

    def resp_columns(idx):  # recomputed for the few components that need a centred pass
        model = idx // k
        resp = (_exact_log_prob(x, state, idx) - log_norm[:, model]).exp()
        return resp if feats.weighted is feats.matrix else resp * feats.weighted[:, :1]

    return (lb, *_params_from_sums(feats, sums, state.valid, reg_covar, resp_columns,
                                   state.padded))


def _weighted_mean_loglik(log_norm: Tensor, sample_weight: Tensor | None) -> Tensor:
    """Mean log-likelihood per model, (B,), from log_norm (N, B)."""
    if sample_weight is None:
        return log_norm.mean(0)
    return (sample_weight @ log_norm) / sample_weight.sum()


def _run_em(x: Tensor, state: _EMState, *, reg_covar: float, max_iter: int, tol: float,
            sample_weight: Tensor | None, progress: bool = False, desc: str = "EM",
            previous_bound: float = -math.inf) -> dict:
    """EM for a batch of mixtures with scikit-learn's iteration and convergence semantics.

    Each model stops on its own when its mean log-likelihood changes by less than ``tol``;
    its parameters are then those after that iteration's M-step and its ``lower_bound`` the
    log-likelihood computed in that iteration's E-step (as scikit-learn records them).
    ``x`` must already be centred (the state is in the same coordinates).
    ``previous_bound`` is what the first iteration's change is measured against: ``-inf``
    for a fresh start, the last ``lower_bound_`` for a warm start (scikit-learn's
    ``warm_start``).
    """
    with _threads_for(x, state.means.shape[0] * state.means.shape[1]):
        return _run_em_loop(x, state, reg_covar=reg_covar, max_iter=max_iter, tol=tol,
                            sample_weight=sample_weight, progress=progress, desc=desc,
                            previous_bound=previous_bound)


def _run_em_loop(x: Tensor, state: _EMState, *, reg_covar: float, max_iter: int, tol: float,
                 sample_weight: Tensor | None, progress: bool, desc: str,
                 previous_bound: float) -> dict:
    """`_run_em`'s iterations (on the threads it chose)."""
    b = state.means.shape[0]
    n, d = x.shape
    feats = _Features(x, sample_weight)
    width = b * state.means.shape[1]
    # blocks only grow in rows as converged models leave the batch: size for the worst case
    work = torch.empty(min(n * width, max(_BLOCK_BYTES // 4, 64 * width)), dtype=x.dtype,
                       device=x.device)
    out_lw = state.log_weights.clone()
    out_mu = state.means.clone()
    out_cov = state.covariances.clone()
    lower_bound = torch.full((b,), -math.inf, dtype=x.dtype)
    n_iter = torch.zeros(b, dtype=torch.long)
    converged = torch.zeros(b, dtype=torch.bool)
    history: list[list[float]] = [[] for _ in range(b)]
    active = torch.arange(b)
    prev = torch.full((b,), float(previous_bound), dtype=x.dtype, device=x.device)
    pbar = bar(max_iter, enabled=progress, desc=desc)
    try:
        for it in range(1, max_iter + 1):
            lb, lw, mu, cov = _em_iteration(feats, state, reg_covar, sample_weight, work)
            state = _EMState(lw, mu, cov, state.valid, state.padded)
            change = lb - prev
            prev = lb
            lb_cpu = lb.cpu()
            for j, m in enumerate(active.tolist()):
                history[m].append(float(lb_cpu[j]))
            done = (change.abs() < tol).cpu()
            finish = done | (it == max_iter)
            if bool(finish.any()):
                rows = finish.nonzero()[:, 0]
                models = active[rows]
                dev_rows = rows.to(x.device)
                out_lw[models.to(x.device)] = lw[dev_rows]
                out_mu[models.to(x.device)] = mu[dev_rows]
                out_cov[models.to(x.device)] = cov[dev_rows]
                lower_bound[models] = lb_cpu[rows]
                n_iter[models] = it
                converged[models] = done[rows]
                keep = (~finish).nonzero()[:, 0]
                if keep.numel() == 0:
                    break
                active = active[keep]
                keep_dev = keep.to(x.device)
                state = state.select(keep_dev)
                prev = prev[keep_dev]
            pbar.update(1)
            pbar.set_postfix(loglik=f"{float(lb_cpu.max()):.5g}", models=int(active.numel()))
    finally:
        pbar.close()
    return {"log_weights": out_lw, "means": out_mu, "covariances": out_cov,
            "lower_bound": lower_bound, "n_iter": n_iter, "converged": converged,
            "history": history}


def _start_generators(seed: int, device) -> tuple[torch.Generator, torch.Generator]:
    """The generators of `_run_starts` for ``seed``: the first starts' (seeded with ``seed``,
    as a single start always was) and the other starts' (seeded from a draw of a separate
    generator of ``seed``, so that it never takes from the first one's stream)."""
    first = torch.Generator(device=device).manual_seed(int(seed))
    draw = torch.Generator().manual_seed(int(seed))
    restarts = torch.Generator(device=device).manual_seed(
        int(torch.randint(2**62, (1,), generator=draw)))
    return first, restarts


def _run_starts(x: Tensor, n_components: Sequence[int], n_init: int, init: str,
                generators: tuple[torch.Generator, torch.Generator] | None, *,
                reg_covar: float, max_iter: int, tol: float, sample_weight: Tensor | None,
                progress: bool = False, desc: str = "EM", seed: int | None = None) -> dict:
    """``n_init`` initialisations and EM runs for each entry of ``n_components``.

    Returns `_run_em`'s result with the rows grouped by entry (the starts of entry ``i`` are
    rows ``i * n_init`` to ``(i + 1) * n_init - 1``), plus ``valid`` (B, K), the unpadded
    components. The first start of every entry is the ``n_init=1`` one: it takes the same
    draws from ``generators[0]`` and runs in the same batch as with ``n_init=1``, so its
    result is the same to the last bit and the best of ``n_init`` starts is never worse than
    one start (scikit-learn runs its starts one after another and has the same property).
    The other starts draw from ``generators[1]`` and run as a second batch.

    With ``seed`` (and ``generators=None``), every entry draws its starts from its own fresh
    ``_start_generators(seed)``: entry ``K`` then starts exactly as a lone fit of ``K``
    components with that seed, whichever entries share its batch (`select_n_components`
    relies on this, so that its chunks and folds do not change any candidate's start).
    """
    options = {"reg_covar": reg_covar, "max_iter": max_iter, "tol": tol,
               "sample_weight": sample_weight, "progress": progress}
    more = int(n_init) - 1

    def starts(which: int, repeat: int) -> _EMState:
        entries = [k for k in n_components for _ in range(repeat)]
        if seed is None:
            return _init_state(x, entries, init, generators[which], reg_covar, sample_weight)
        return _stack_states([
            _init_state(x, [k] * repeat, init, _start_generators(seed, x.device)[which],
                        reg_covar, sample_weight) for k in n_components])

    with _threads_for(x, int(n_init) * sum(int(k) for k in n_components)):
        return _run_starts_on(x, n_components, more, starts, desc, options)


def _run_starts_on(x: Tensor, n_components: Sequence[int], more: int, starts, desc: str,
                   options: dict) -> dict:
    """`_run_starts`'s initialisations and EM runs (on the threads it chose)."""
    state = starts(0, 1)
    result = _run_em(x, state, desc=desc, **options)
    result["valid"] = state.valid
    if more == 0:
        return result
    m = len(n_components)
    state = starts(1, more)
    extra = _run_em(x, state, desc=f"{desc} (restarts)", **options)
    extra["valid"] = state.valid
    order = [row for i in range(m) for row in [i] + [m + i * more + j for j in range(more)]]
    merged = {"history": [(result["history"] + extra["history"])[row] for row in order]}
    for key, value in result.items():
        if key != "history":
            both = torch.cat([value, extra[key]])
            merged[key] = both[torch.as_tensor(order, device=both.device)]
    return merged


def _stack_states(states: Sequence[_EMState]) -> _EMState:
    """One batch of the mixtures of ``states``, padded to the largest K (padded components:
    weight 0, mean 0, identity covariance, not ``valid``)."""
    k = max(s.means.shape[1] for s in states)
    parts: dict[str, list[Tensor]] = {"lw": [], "mu": [], "cov": [], "valid": []}
    for s in states:
        b, ks, d = s.means.shape
        pad = k - ks
        parts["lw"].append(torch.nn.functional.pad(s.log_weights, (0, pad), value=-math.inf))
        parts["mu"].append(torch.nn.functional.pad(s.means, (0, 0, 0, pad)))
        eye = torch.eye(d, dtype=s.covariances.dtype, device=s.covariances.device)
        parts["cov"].append(torch.cat([s.covariances, eye.expand(b, pad, d, d)], 1))
        parts["valid"].append(torch.nn.functional.pad(s.valid, (0, pad), value=False))
    return _EMState(*(torch.cat(parts[key]) for key in ("lw", "mu", "cov", "valid")))


def _warn_not_converged(what: str, fits: Sequence[tuple[str, Sequence[float]]], max_iter: int,
                        tol: float, stacklevel: int, note: str = "") -> None:
    """One :class:`ConvergenceWarning` for the fits (a label and a log-likelihood history
    each) that EM stopped at ``max_iter`` (scikit-learn warns for the best start it keeps)."""
    def change(history):
        return (f"last change {history[-1] - history[-2]:.3g}" if len(history) > 1
                else "after one iteration")

    listed = "; ".join(f"{label}: {change(history)}" for label, history in fits)
    warnings.warn(f"{what} did not converge: EM stopped at max_iter={max_iter} with the mean "
                  f"log-likelihood still changing by tol={tol:g} or more ({listed}){note}. "
                  f"Increase max_iter (or tol), try another init or more n_init, or check for "
                  f"degenerate data.", _convergence_warning(), stacklevel=stacklevel)


# --------------------------------------------------------------------------------------------
# initialisation (batched)
# --------------------------------------------------------------------------------------------


def _kmeans_plusplus(x: Tensor, n_models: int, n_centers: int, generator: torch.Generator,
                     sample_weight: Tensor | None) -> Tensor:
    """k-means++ seeding (scikit-learn's greedy variant with 2 + log K local trials) for
    ``n_models`` independent seedings at once. Returns centre indices (B, K).

    Distances are computed in float32 (they only steer the sampling)."""
    n = x.shape[0]
    x32 = x.float()
    x_sq = x32.square().sum(-1)  # (N,)
    sw = None if sample_weight is None else sample_weight.float()
    n_trials = 2 + int(math.log(max(n_centers, 1)))
    rows = torch.arange(n_models, device=x.device)

    def sq_dist(idx: Tensor) -> Tensor:  # (M,) -> (M, N)
        c = x32[idx]
        return torch.addmm(x_sq[idx].unsqueeze(1) + x_sq, c, x32.T, alpha=-2.0).clamp_min_(0.0)

    start = torch.ones(n_models, n, device=x.device) if sw is None else sw.expand(n_models, n)
    first = torch.multinomial(start, 1, generator=generator)[:, 0]  # (B,)
    indices = [first]
    closest = sq_dist(first)  # (B, N)
    for _ in range(1, n_centers):
        prob = closest if sw is None else closest * sw
        empty = prob.sum(-1, keepdim=True) <= 0  # all points on the chosen centres
        if bool(empty.any()):
            prob = torch.where(empty, torch.ones_like(prob), prob)
        cand = torch.multinomial(prob, n_trials, replacement=True, generator=generator)  # (B, T)
        dist = sq_dist(cand.reshape(-1)).view(n_models, n_trials, n)
        dist = torch.minimum(dist, closest.unsqueeze(1), out=dist)  # (B, T, N)
        pot = dist.sum(-1) if sw is None else dist @ sw  # (B, T)
        best = pot.argmin(-1)  # (B,)
        indices.append(cand[rows, best])
        closest = dist[rows, best]
    return torch.stack(indices, 1)


def _lloyd(x: Tensor, centers: Tensor, valid: Tensor, n_iter: int,
           sample_weight: Tensor | None) -> Tensor:
    """Hard assignment of x (N, D) to the nearest valid centre of each model, after up to
    ``n_iter`` Lloyd updates of centers (B, K, D). Returns labels (N, B).

    Distances for the assignment are computed in float32 (labels only; a near-tie may go
    either way, which does not matter for an initialisation).
    """
    n, d = x.shape
    b, k, _ = centers.shape
    x32 = x.float()
    sw = torch.ones(n, dtype=x.dtype, device=x.device) if sample_weight is None else sample_weight
    offsets = (torch.arange(b, device=x.device) * k).unsqueeze(0)  # (1, B)
    weighted = (x * sw.unsqueeze(-1)).repeat_interleave(b, 0)  # (N*B, D)
    sw_rep = sw.repeat_interleave(b)
    labels = None
    for it in range(n_iter + 1):
        c32 = centers.reshape(b * k, d).float()
        half_sq = 0.5 * c32.square().sum(-1)
        half_sq = half_sq.masked_fill(~valid.reshape(-1), math.inf)
        # argmin_k |x - c_k|^2 = argmin_k (|c_k|^2 / 2 - x.c_k)
        score = torch.addmm(half_sq, x32, c32.T, alpha=-1.0).view(n, b, k)
        new_labels = score.argmin(-1)  # (N, B)
        del score
        if it == n_iter or (labels is not None and torch.equal(new_labels, labels)):
            return new_labels
        labels = new_labels
        flat = (labels + offsets).reshape(-1)
        sums = torch.zeros(b * k, d, dtype=x.dtype, device=x.device)
        sums.index_add_(0, flat, weighted)
        counts = torch.zeros(b * k, dtype=x.dtype, device=x.device)
        counts.index_add_(0, flat, sw_rep)
        filled = counts > 0
        new_centers = centers.reshape(b * k, d).clone()
        new_centers[filled] = sums[filled] / counts[filled].unsqueeze(-1)
        centers = new_centers.view(b, k, d)
    return labels


def _init_state(x: Tensor, n_components: Sequence[int], init: str, generator: torch.Generator,
                reg_covar: float, sample_weight: Tensor | None) -> _EMState:
    """Initial parameters for one model per entry of ``n_components`` (padded to the largest)."""
    n, d = x.shape
    b, k = len(n_components), max(n_components)
    sizes = torch.as_tensor(list(n_components), device=x.device)
    valid = torch.arange(k, device=x.device).unsqueeze(0) < sizes.unsqueeze(1)  # (B, K)
    if init == "random":
        u = torch.rand(n, b, k, dtype=x.dtype, device=x.device, generator=generator)
        u = u * valid
        resp = u / u.sum(-1, keepdim=True)
    elif init in ("kmeans++", "kmeans"):
        idx = _kmeans_plusplus(x, b, k, generator, sample_weight)  # (B, K)
        centers = x[idx]  # (B, K, D)
        if init == "kmeans++":
            # seeds as means, equal weights, and an isotropic covariance of the size a cell of
            # a K-way partition of the data would have: the first E-step then assigns the
            # points to the seeds (scikit-learn's "k-means++" start uses reg_covar * I)
            size = valid.sum(-1).to(x.dtype)  # (B,)
            var = (x.var(0, unbiased=False).mean() / size.pow(2.0 / d)).clamp_min(reg_covar)
            eye = torch.eye(d, dtype=x.dtype, device=x.device)
            cov = (var.view(b, 1, 1, 1) * eye).expand(b, k, d, d).clone()
            cov.diagonal(dim1=-2, dim2=-1).add_(reg_covar)
            log_weights = (-size.log()).view(b, 1).expand(b, k).masked_fill(~valid, -math.inf)
            return _EMState(log_weights.contiguous(), centers, cov, valid)
        labels = _lloyd(x, centers, valid, _LLOYD_ITERATIONS, sample_weight)
        resp = torch.zeros(n, b, k, dtype=x.dtype, device=x.device)
        resp.scatter_(2, labels.unsqueeze(-1), 1.0)
    else:
        raise ValueError(f"init={init!r} is not known: use 'kmeans++', 'kmeans', 'random' or "
                         f"'params'.")
    log_weights, means, cov = _m_step(_Features(x, sample_weight), resp, valid, reg_covar)
    if init == "kmeans":
        # a centre that won no point (duplicate data) keeps its seed point and the data spread
        counts = resp.sum(0)  # (B, K)
        empty = (counts == 0) & valid
        if bool(empty.any()):
            spread = torch.diag_embed(x.var(0, unbiased=False) + reg_covar)
            means[empty] = centers[empty]
            cov[empty] = spread
            log_weights = torch.where(empty, torch.full_like(log_weights, math.log(1.0 / n)),
                                      log_weights)
            log_weights = log_weights - torch.logsumexp(log_weights, -1, keepdim=True)
    return _EMState(log_weights, means, cov, valid)

