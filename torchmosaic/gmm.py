"""Gaussian mixture models: EM and gradient fitting, regression (GMR), model selection.

The paper encodes every forward and inverse model as a full-covariance Gaussian mixture over
the joint space of states and actions (sec. 3.2.3, eqs. 1-2) and reads predictions and motor
commands out of it with Gaussian mixture regression (sec. 3.3.1, eqs. 5-12). The paper chooses
the number of components by the Bayesian information criterion (Fig. 9); `select_n_components`
also offers BIC with the effective sample size of autocorrelated segments and held-out
likelihood, because 100 Hz trajectory samples are far from independent.

`GaussianMixture` stores its parameters as unconstrained ``raw_*`` tensors (mixing logits,
means, lower-Cholesky factors whose diagonal is stored as a logarithm), so the same module is
fitted by EM (`fit`, equal to scikit-learn from the same start) or by gradient descent
(`fit_gradient`). Densities are computed in log space with triangular solves against the
Cholesky factors.

The EM loop below works on several independent mixtures at once (a batch of ``B`` models of
at most ``K`` components each, unused components padded with ``-inf`` mixing logits). One
model is ``B = 1``; `select_n_components` and ``n_init > 1`` use larger batches.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.modules import module as _nn_module

from torchmosaic.progress import bar

__all__ = [
    "GaussianMixture",
    "GaussianMixtureRegression",
    "ConditionalMixture",
    "select_n_components",
    "autocorrelation_time",
    "effective_sample_size",
    "component_log_prob",
    "mixture_log_prob",
]

_LOG_2PI = math.log(2.0 * math.pi)
_LLOYD_ITERATIONS = 20
_BLOCK_BYTES = 1 << 21  # row blocks of the E-step stay within L2
_CHOLESKY_HINT = (
    "The covariance matrix of a component is not positive definite (for instance a component "
    "collapsed onto a few identical points): increase reg_covar or use float64 (or reduce "
    "n_components, or rescale the data)."
)


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def _as_tensor(x, dtype: torch.dtype, device: torch.device, name: str = "x") -> Tensor:
    if isinstance(x, Tensor):
        return x.to(device=device, dtype=dtype)
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a tensor or array of numbers; got {type(x).__name__}"
                         f" ({err}).") from err


def _check_data(x: Tensor, n_features: int, name: str = "x") -> None:
    """Raise ValueError for a wrong last dimension or non-finite rows of ``x`` (..., D)."""
    if x.dim() < 1 or x.shape[-1] != n_features:
        raise ValueError(
            f"{name} has shape {tuple(x.shape)}, but the model has n_features={n_features}: "
            f"the last dimension of {name} must be {n_features} (reshape the data, or build the "
            f"model with n_features={x.shape[-1] if x.dim() else 1}).")
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        bad_rows = (~finite.reshape(-1, n_features).all(-1)).nonzero()[:, 0]
        first = int(bad_rows[0])
        index = np.unravel_index(first, tuple(x.shape[:-1])) if x.dim() > 1 else ()
        raise ValueError(
            f"{name} contains NaN or inf in {bad_rows.numel()} row(s); the first one is at index "
            f"{tuple(int(i) for i in index)}. Remove or impute these rows before using the "
            f"Gaussian mixture.")


def _check_indices(in_idx, out_idx, n_features: int) -> tuple[list[int], list[int]]:
    def as_list(idx, what):
        if isinstance(idx, Tensor):
            idx = idx.tolist()
        if isinstance(idx, (int, np.integer)):
            idx = [int(idx)]
        idx = [int(i) for i in idx]
        if not idx:
            raise ValueError(f"{what} is empty: give at least one feature index.")
        bad = [i for i in idx if not 0 <= i < n_features]
        if bad:
            raise ValueError(
                f"{what} contains {bad}, out of range for n_features={n_features}: indices must "
                f"be in 0..{n_features - 1} (negative indices are not accepted).")
        if len(set(idx)) != len(idx):
            raise ValueError(f"{what}={idx} repeats an index: list each feature once.")
        return idx

    ins, outs = as_list(in_idx, "in_idx"), as_list(out_idx, "out_idx")
    overlap = sorted(set(ins) & set(outs))
    if overlap:
        raise ValueError(
            f"in_idx={ins} and out_idx={outs} overlap in {overlap}: a feature is either an input "
            f"(conditioned on) or an output (predicted), not both.")
    return ins, outs


def _cholesky(cov: Tensor) -> Tensor:
    """Lower Cholesky factors of (..., D, D), with a helpful error when one fails."""
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info != 0).any()):
        bad = (info != 0).reshape(-1).nonzero()[:, 0].tolist()
        raise ValueError(f"Cholesky decomposition failed for component(s) {bad[:10]}. "
                         + _CHOLESKY_HINT)
    return chol


# --------------------------------------------------------------------------------------------
# pure tensor functions
# --------------------------------------------------------------------------------------------


def component_log_prob(x: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
    """Log-density of every component at every point.

    Parameters
    ----------
    x : Tensor, shape (..., D)
    means : Tensor, shape (K, D)
    scale_tril : Tensor, shape (K, D, D)
        Lower Cholesky factors of the component covariances.

    Returns
    -------
    Tensor, shape (..., K)
        ``log N(x | mu_k, L_k L_k^T)``, by a batched triangular solve (no explicit inverse).
    """
    n_components, n_features = means.shape
    batch_shape = x.shape[:-1]
    flat = x.reshape(-1, n_features)
    diff = (flat.unsqueeze(0) - means.unsqueeze(1)).transpose(1, 2)  # (K, D, M)
    z = torch.linalg.solve_triangular(scale_tril, diff, upper=False)  # (K, D, M)
    mahalanobis = z.square().sum(1)  # (K, M)
    half_log_det = scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (K,)
    log_prob = -0.5 * (n_features * _LOG_2PI + mahalanobis) - half_log_det.unsqueeze(-1)
    return log_prob.transpose(0, 1).reshape(*batch_shape, n_components)


def mixture_log_prob(x: Tensor, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
    """Log-density of the mixture, eq. 1, in log space.

    Parameters
    ----------
    x : Tensor, shape (..., D)
    log_weights : Tensor, shape (K,)
    means : Tensor, shape (K, D)
    scale_tril : Tensor, shape (K, D, D)

    Returns
    -------
    Tensor, shape (...)
    """
    return torch.logsumexp(component_log_prob(x, means, scale_tril) + log_weights, dim=-1)  # eq. 1


# --------------------------------------------------------------------------------------------
# batched EM (no autograd)
# --------------------------------------------------------------------------------------------


_EYES: dict = {}


def _eye(d: int, like: Tensor) -> Tensor:
    key = (d, like.dtype, like.device)
    if key not in _EYES:
        _EYES[key] = torch.eye(d, dtype=like.dtype, device=like.device)
    return _EYES[key]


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
        cov = self.covariances.reshape(b * k, d, d)
        chol = _cholesky(cov)
        inv_chol = torch.linalg.solve_triangular(chol, _eye(d, cov).expand(b * k, d, d),
                                                 upper=False)
        self.inv_chol = inv_chol  # (BK, D, D), L^-1
        self.precisions = inv_chol.mT @ inv_chol  # (BK, D, D)
        self.log_det_prec_chol = -chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (BK,)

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
        s.log_det_prec_chol = self.log_det_prec_chol.view(b, k)[rows].reshape(-1)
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
        self.off_diagonal = (rows != cols).to(x.dtype)
        # x'Px = sum_i P_ii x_i^2 + 2 sum_{i<j} P_ij x_i x_j, times -1/2
        self.quad_scale = -0.5 - 0.5 * self.off_diagonal


def _log_prob_coefficients(state: _EMState, feats: _Features) -> tuple[Tensor, Tensor]:
    """Coefficients (F, B*K) such that ``features @ coef`` is ``log w_k + log N(x | k)``, and
    the components (flat indices) that must be evaluated exactly instead.

    The Mahalanobis term is expanded as ``x'Px - 2x'P mu + mu'P mu``, so the E-step is one GEMM
    of the features (N, F) with these coefficients instead of building an (N, K, D) tensor.
    Components for which that expansion could lose more than ~1e-9 (absolute) to cancellation
    (far from the data's centre relative to their width) are listed for `_exact_log_prob`.
    """
    b, k, d = state.means.shape
    mu = state.means.reshape(b * k, d)
    prec = state.precisions  # (BK, D, D)
    prec_mu = (prec @ mu.unsqueeze(-1)).squeeze(-1)  # (BK, D)
    const = (state.log_weights.reshape(-1) + state.log_det_prec_chol
             - 0.5 * (d * _LOG_2PI + (prec_mu * mu).sum(-1)))  # (BK,)
    packed = prec[:, feats.rows, feats.cols] * feats.quad_scale  # (BK, P)
    coef = torch.cat([const.unsqueeze(0), prec_mu.T, packed.T], 0)  # (F, BK)
    # cancellation bound sum_ij |x_i| |P_ij| |x_j| <= max_i |x_i|^2 sum_ij |P_ij|, for
    # |x| <~ |mu| + 5 sigma (the points this component explains)
    sigma = state.covariances.reshape(b * k, d, d).diagonal(dim1=-2, dim2=-1).sqrt()
    reach = (mu.abs() + 5.0 * sigma).amax(-1)  # (BK,)
    bound = prec.abs().sum((-2, -1)) * reach.square()
    risky = bound > 1e-9 / torch.finfo(mu.dtype).eps
    if state.padded:
        risky &= state.valid.reshape(-1)
    return coef, risky.nonzero()[:, 0]


def _exact_log_prob(x: Tensor, state: _EMState, idx: Tensor) -> Tensor:
    """``log w_k + log N(x | k)`` from differences ``x - mu_k``, for flat components idx (R,).
    Returns (N, R)."""
    d = x.shape[1]
    mu = state.means.reshape(-1, d)[idx]  # (R, D)
    whiten = state.inv_chol[idx].mT  # (R, D, D): z = (x - mu) @ L^-T
    const = state.log_weights.reshape(-1)[idx] + state.log_det_prec_chol[idx] - 0.5 * d * _LOG_2PI
    if idx.numel() <= 4:  # the usual case: one or two narrow components, no batched matmul
        cols = [((x - mu[r]) @ whiten[r]).square().sum(-1) for r in range(idx.numel())]
        return const - 0.5 * torch.stack(cols, -1)
    z = torch.bmm((x.unsqueeze(0) - mu.unsqueeze(1)), whiten)  # (R, N, D)
    return const - 0.5 * z.square().sum(-1).T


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


def _chunk_rows(n: int, width: int) -> int:
    """Rows per block so that an (rows, width) float64 block stays within ~2 MB (L2): the
    E-step's passes over the responsibilities then run from cache, 3-4x faster than
    streaming the whole (N, B*K) array from memory several times."""
    if n * width * 8 <= 2 * _BLOCK_BYTES:  # small enough: one block, fewer small ops
        return n
    return max(64, min(n, _BLOCK_BYTES // (8 * max(width, 1))))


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
            sample_weight: Tensor | None, progress: bool = False, desc: str = "EM") -> dict:
    """EM for a batch of mixtures with scikit-learn's iteration and convergence semantics.

    Each model stops on its own when its mean log-likelihood changes by less than ``tol``;
    its parameters are then those after that iteration's M-step and its ``lower_bound`` the
    log-likelihood computed in that iteration's E-step (as scikit-learn records them).
    ``x`` must already be centred (the state is in the same coordinates).
    """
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
    prev = torch.full((b,), -math.inf, dtype=x.dtype, device=x.device)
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


# --------------------------------------------------------------------------------------------
# the module
# --------------------------------------------------------------------------------------------


class GaussianMixture(nn.Module):
    """Full-covariance Gaussian mixture over D features with K components (eqs. 1-2).

    Parameters
    ----------
    n_components : int
        K, the number of Gaussian components.
    n_features : int
        D, the dimension of a data point.
    reg_covar : float
        Added to the diagonal of every covariance in each M-step, as in scikit-learn.
    dtype, device
        Where the parameters live. Data passed to any method is moved there.

    Attributes
    ----------
    raw_logits : Parameter, shape (K,)
        Unconstrained mixing logits; ``weights = softmax(raw_logits)``.
    raw_means : Parameter, shape (K, D)
    raw_scale_tril : Parameter, shape (K, D, D)
        Strict lower triangle of the covariance Cholesky factor, with the log of its diagonal on
        the diagonal; the upper triangle is ignored.
    n_iter_, converged_, lower_bound_, lower_bounds_
        Set by `fit`: EM iterations, whether ``tol`` was met, the final mean log-likelihood
        (from the last E-step, as scikit-learn) and its history.
    """

    def __init__(self, n_components: int, n_features: int, *, reg_covar: float = 1e-6,
                 dtype: torch.dtype = torch.float64, device=None):
        super().__init__()
        if int(n_components) < 1 or int(n_features) < 1:
            raise ValueError(f"n_components ({n_components}) and n_features ({n_features}) must "
                             f"be positive integers.")
        if not reg_covar >= 0:
            raise ValueError(f"reg_covar must be >= 0; got {reg_covar}.")
        self.n_components = int(n_components)
        self.n_features = int(n_features)
        self.reg_covar = float(reg_covar)
        k, d = self.n_components, self.n_features
        self.raw_logits = nn.Parameter(torch.zeros(k, dtype=dtype, device=device))
        self.raw_means = nn.Parameter(torch.zeros(k, d, dtype=dtype, device=device))
        self.raw_scale_tril = nn.Parameter(torch.zeros(k, d, d, dtype=dtype, device=device))
        self._has_params = False
        self.n_iter_ = 0
        self.converged_ = False
        self.lower_bound_ = -math.inf
        self.lower_bounds_: list[float] = []

    # ---- construction -------------------------------------------------------------------

    @classmethod
    def from_parameters(cls, weights, means, covariances, *, reg_covar: float = 1e-6
                        ) -> GaussianMixture:
        """Build a mixture from weights (K,), means (K, D) and covariances (K, D, D).

        The dtype and device are those of ``means`` when it is a floating tensor, else float64
        on the CPU. Raises ValueError for wrong shapes, weights that are not positive or do not
        sum to 1, and covariances that are not symmetric positive definite.
        """
        if isinstance(means, Tensor) and means.is_floating_point():
            dtype, device = means.dtype, means.device
        else:
            dtype, device = torch.float64, torch.device("cpu")
        w = _as_tensor(weights, dtype, device, "weights")
        mu = _as_tensor(means, dtype, device, "means")
        cov = _as_tensor(covariances, dtype, device, "covariances")
        if mu.dim() != 2:
            raise ValueError(f"means must have shape (K, D); got {tuple(mu.shape)}.")
        k, d = mu.shape
        if w.shape != (k,):
            raise ValueError(f"weights must have shape (K,) = ({k},) to match means {(k, d)}; "
                             f"got {tuple(w.shape)}.")
        if cov.shape != (k, d, d):
            raise ValueError(f"covariances must have shape (K, D, D) = {(k, d, d)} to match "
                             f"means; got {tuple(cov.shape)}.")
        for name, t in (("weights", w), ("means", mu), ("covariances", cov)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} contains NaN or inf.")
        if bool((w <= 0).any()):
            raise ValueError(f"weights must all be positive; got {w.tolist()}. Drop the "
                             f"components with zero weight.")
        tol = 1e-6 if dtype == torch.float64 else 1e-4
        total = float(w.sum())
        if abs(total - 1.0) > tol:
            raise ValueError(f"weights sum to {total:.10g}, not 1: normalise them "
                             f"(weights / weights.sum()).")
        scale = cov.abs().amax((-2, -1), keepdim=True).clamp_min(torch.finfo(dtype).tiny)
        asym = ((cov - cov.mT).abs() / scale).amax()
        if float(asym) > 1e3 * torch.finfo(dtype).eps:
            raise ValueError(f"covariances are not symmetric (max relative asymmetry "
                             f"{float(asym):.3g}): pass (C + C^T) / 2.")
        chol, info = torch.linalg.cholesky_ex(cov)
        if bool((info != 0).any()):
            bad = (info != 0).nonzero()[:, 0].tolist()
            raise ValueError(f"covariances of component(s) {bad[:10]} are not positive definite."
                             f" Each covariance must be symmetric positive definite: add a small"
                             f" multiple of the identity (reg_covar) or use float64.")
        model = cls(k, d, reg_covar=reg_covar, dtype=dtype, device=device)
        model._set_parameters(w.log(), mu, chol)
        return model

    def _set_parameters(self, log_weights: Tensor, means: Tensor, scale_tril: Tensor) -> None:
        with torch.no_grad():
            self.raw_logits.copy_(log_weights)
            self.raw_means.copy_(means)
            raw = torch.tril(scale_tril, -1) + torch.diag_embed(
                scale_tril.diagonal(dim1=-2, dim2=-1).log())
            self.raw_scale_tril.copy_(raw)
        self._has_params = True

    # ---- parameters ---------------------------------------------------------------------

    @property
    def weights(self) -> Tensor:
        """Mixing weights p_n, shape (K,)."""
        return torch.softmax(self.raw_logits, -1)

    @property
    def log_weights(self) -> Tensor:
        """Log mixing weights, shape (K,)."""
        return torch.log_softmax(self.raw_logits, -1)

    @property
    def means(self) -> Tensor:
        """Component means mu_n, shape (K, D)."""
        return self.raw_means

    @property
    def scale_tril(self) -> Tensor:
        """Lower Cholesky factors L_n of the covariances, shape (K, D, D)."""
        raw = self.raw_scale_tril
        return torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).exp())

    @property
    def covariances(self) -> Tensor:
        """Component covariances Sigma_n = L_n L_n^T, shape (K, D, D)."""
        chol = self.scale_tril
        return chol @ chol.mT

    def n_parameters(self) -> int:
        """Free parameters of a full-covariance mixture: (K-1) + K*D + K*D*(D+1)/2."""
        k, d = self.n_components, self.n_features
        return (k - 1) + k * d + k * d * (d + 1) // 2

    def extra_repr(self) -> str:
        return (f"n_components={self.n_components}, n_features={self.n_features}, "
                f"reg_covar={self.reg_covar:g}")

    # ---- densities ------------------------------------------------------------------------

    def _data(self, x, name: str = "x") -> Tensor:
        p = self.raw_means
        x = _as_tensor(x, p.dtype, p.device, name)
        _check_data(x, self.n_features, name)
        return x

    def component_log_prob(self, x) -> Tensor:
        """log N(x | mu_k, Sigma_k) for every component, (..., D) -> (..., K)."""
        return component_log_prob(self._data(x), self.means, self.scale_tril)

    def log_prob(self, x) -> Tensor:
        """Log-density of the mixture (eq. 1), differentiable.

        Parameters
        ----------
        x : Tensor, shape (..., D)

        Returns
        -------
        Tensor, shape (...)
        """
        return mixture_log_prob(self._data(x), self.log_weights, self.means, self.scale_tril)

    def forward(self, x) -> Tensor:
        """Same as `log_prob`."""
        return self.log_prob(x)

    def responsibilities(self, x) -> Tensor:
        """Posterior probability of each component, (..., D) -> (..., K)."""
        joint = self.component_log_prob(x) + self.log_weights
        return torch.softmax(joint, -1)

    def score(self, x) -> float:
        """Mean log-likelihood of x (N, D)."""
        with torch.no_grad():
            return float(self.log_prob(x).mean())

    def bic(self, x) -> float:
        """Bayesian information criterion on x (N, D): -2 log L + p log N (lower is better)."""
        x = self._data(x)
        n = x.reshape(-1, self.n_features).shape[0]
        with torch.no_grad():
            total = float(self.log_prob(x).sum())
        return -2.0 * total + self.n_parameters() * math.log(n)

    def aic(self, x) -> float:
        """Akaike information criterion on x (N, D): -2 log L + 2 p (lower is better)."""
        with torch.no_grad():
            total = float(self.log_prob(x).sum())
        return -2.0 * total + 2.0 * self.n_parameters()

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw n points, shape (n, D)."""
        with torch.no_grad():
            p = self.raw_means
            comp = torch.multinomial(self.weights, int(n), replacement=True, generator=generator)
            z = torch.randn(int(n), self.n_features, 1, dtype=p.dtype, device=p.device,
                            generator=generator)
            return self.means[comp] + (self.scale_tril[comp] @ z).squeeze(-1)

    # ---- EM -------------------------------------------------------------------------------

    def _prepare_fit(self, x, sample_weight) -> tuple[Tensor, Tensor, Tensor | None]:
        x = self._data(x)
        if x.dim() != 2:
            raise ValueError(f"x must have shape (N, D); got {tuple(x.shape)}.")
        n = x.shape[0]
        if n < self.n_components:
            raise ValueError(f"x has {n} samples but the model has n_components="
                             f"{self.n_components}: EM needs at least as many samples as "
                             f"components (use fewer components or more data).")
        sw = None
        if sample_weight is not None:
            sw = _as_tensor(sample_weight, x.dtype, x.device, "sample_weight")
            if sw.shape != (n,):
                raise ValueError(f"sample_weight must have shape (N,) = ({n},); got "
                                 f"{tuple(sw.shape)}.")
            if not bool(torch.isfinite(sw).all()) or bool((sw < 0).any()) or float(sw.sum()) <= 0:
                raise ValueError("sample_weight must be finite, non-negative and not all zero.")
            sw = sw * (n / sw.sum())
        center = x.mean(0) if sw is None else (sw @ x) / sw.sum()
        return x - center, center, sw

    def fit(self, x, *, max_iter: int = 200, tol: float = 1e-4, init: str = "kmeans++",
            n_init: int = 1, seed: int = 0, sample_weight=None, progress: bool = False
            ) -> GaussianMixture:
        """Fit by expectation-maximisation (scikit-learn's semantics).

        Parameters
        ----------
        x : Tensor, shape (N, D)
        max_iter : int
            Maximum EM iterations per initialisation.
        tol : float
            Stop when the mean log-likelihood changes by less than this.
        init : {"kmeans++", "kmeans", "random", "params"}
            "kmeans++": k-means++ seeds as the means, equal weights and an isotropic covariance
            the size of a K-way partition of the data (the first E-step assigns the points);
            "kmeans": k-means++ then up to 20 Lloyd iterations, parameters from the hard
            assignment; "random": random responsibilities (as scikit-learn's "random");
            "params": start from the module's current parameters (then ``n_init`` must be 1).
        n_init : int
            Independent initialisations, run as one batch; the best final likelihood wins.
        seed : int
        sample_weight : Tensor, shape (N,), optional
            Non-negative weights of the samples.
        progress : bool
            Show a progress bar.

        Returns
        -------
        self
        """
        xc, center, sw = self._prepare_fit(x, sample_weight)
        if int(max_iter) < 0 or int(n_init) < 1:
            raise ValueError(f"max_iter must be >= 0 and n_init >= 1; got {max_iter}, {n_init}.")
        if init == "params":
            if not self._has_params:
                raise ValueError("init='params' starts EM from the module's parameters, but this "
                                 "module has none yet: build it with from_parameters, fit it, or "
                                 "load a state dict first (or use init='kmeans++').")
            if n_init != 1:
                raise ValueError("init='params' starts from the current parameters: use "
                                 "n_init=1.")
            with torch.no_grad():
                mu = (self.means - center).unsqueeze(0)
                state = _EMState(self.log_weights.detach().unsqueeze(0), mu.detach(),
                                 self.covariances.detach().unsqueeze(0),
                                 torch.ones(1, self.n_components, dtype=torch.bool,
                                            device=xc.device))
        else:
            gen = torch.Generator(device=xc.device).manual_seed(int(seed))
            with torch.no_grad():
                state = _init_state(xc, [self.n_components] * int(n_init), init, gen,
                                    self.reg_covar, sw)
        with torch.no_grad():
            if int(max_iter) == 0:
                self._set_from_state(state.log_weights[0], state.means[0] + center,
                                     state.covariances[0])
                self.n_iter_, self.converged_ = 0, False
                return self
            result = _run_em(xc, state, reg_covar=self.reg_covar, max_iter=int(max_iter),
                             tol=float(tol), sample_weight=sw, progress=progress)
            best = int(torch.argmax(result["lower_bound"]))
            self._set_from_state(result["log_weights"][best], result["means"][best] + center,
                                 result["covariances"][best])
        self.n_iter_ = int(result["n_iter"][best])
        self.converged_ = bool(result["converged"][best])
        self.lower_bound_ = float(result["lower_bound"][best])
        self.lower_bounds_ = result["history"][best]
        return self

    def _set_from_state(self, log_weights: Tensor, means: Tensor, covariances: Tensor) -> None:
        self._set_parameters(log_weights, means, _cholesky(covariances))

    # ---- gradient ---------------------------------------------------------------------------

    def fit_gradient(self, x, *, steps: int, lr: float, optimizer: str = "adam",
                     batch_size: int | None = None, seed: int = 0, init: str = "auto",
                     progress: bool = False) -> GaussianMixture:
        """Maximise the mean log-likelihood by gradient descent on the raw parameters.

        Parameters
        ----------
        x : Tensor, shape (N, D)
        steps : int
            Optimiser steps.
        lr : float
            Learning rate.
        optimizer : {"adam", "sgd", "lbfgs"}
        batch_size : int, optional
            Mini-batch size (random rows each step); full batch when None.
        seed : int
        init : {"auto", "params", "kmeans++", "kmeans", "random"}
            Starting point; "auto" keeps the current parameters when the module has any (from
            `fit`, `from_parameters` or a loaded state dict) and uses "kmeans++" otherwise.

        Returns
        -------
        self
        """
        xc, center, _ = self._prepare_fit(x, None)
        data = xc + center
        if init == "auto":
            init = "params" if self._has_params else "kmeans++"
        if init != "params":
            self.fit(data, max_iter=0, init=init, seed=seed)
        names = {"adam": torch.optim.Adam, "sgd": torch.optim.SGD, "lbfgs": torch.optim.LBFGS}
        if optimizer not in names:
            raise ValueError(f"optimizer={optimizer!r} is not known: use one of {list(names)}.")
        params = [self.raw_logits, self.raw_means, self.raw_scale_tril]
        opt = names[optimizer](params, lr=lr)
        gen = torch.Generator(device=data.device).manual_seed(int(seed))
        n = data.shape[0]
        pbar = bar(int(steps), enabled=progress, desc="gradient fit")
        try:
            for _ in range(int(steps)):
                if batch_size is not None and batch_size < n:
                    rows = torch.randint(0, n, (int(batch_size),), generator=gen,
                                         device=data.device)
                    batch = data[rows]
                else:
                    batch = data

                def closure(batch=batch):
                    opt.zero_grad()
                    loss = -mixture_log_prob(batch, self.log_weights, self.means,
                                             self.scale_tril).mean()
                    loss.backward()
                    return loss

                loss = opt.step(closure)
                pbar.update(1)
                pbar.set_postfix(loglik=f"{-float(loss.detach()):.5g}")
        finally:
            pbar.close()
        self._has_params = True
        with torch.no_grad():
            self.lower_bound_ = float(self.log_prob(data).mean())
        return self

    # ---- regression -----------------------------------------------------------------------

    def condition(self, in_idx, out_idx, *, covariance: str = "total"
                  ) -> GaussianMixtureRegression:
        """Gaussian mixture regression of ``x[out_idx]`` given ``x[in_idx]`` (eqs. 6-12)."""
        return GaussianMixtureRegression(self, in_idx, out_idx, covariance=covariance)

    def regress(self, x_in, in_idx, out_idx, *, covariance: str = "total"
                ) -> tuple[Tensor, Tensor]:
        """Conditional mean (N, Dout) (eq. 10) and covariance (N, Dout, Dout) given x_in."""
        result = self.condition(in_idx, out_idx, covariance=covariance)(x_in)
        return result.mean, result.covariance

    # ---- state dict -------------------------------------------------------------------------

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        expected = {"raw_logits": (self.n_components,),
                    "raw_means": (self.n_components, self.n_features),
                    "raw_scale_tril": (self.n_components, self.n_features, self.n_features)}
        for name, shape in expected.items():
            key = prefix + name
            if key in state_dict and tuple(state_dict[key].shape) != shape:
                got_means = state_dict.get(prefix + "raw_means")
                hint = ""
                if got_means is not None and got_means.dim() == 2:
                    hint = (f" The checkpoint holds n_components={got_means.shape[0]}, "
                            f"n_features={got_means.shape[1]}.")
                raise ValueError(
                    f"Cannot load GaussianMixture state: '{key}' has shape "
                    f"{tuple(state_dict[key].shape)} but this module expects {shape} "
                    f"(n_components={self.n_components}, n_features={self.n_features})."
                    f"{hint} Construct GaussianMixture with matching n_components and "
                    f"n_features before loading.")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
        self._has_params = True


# --------------------------------------------------------------------------------------------
# Gaussian mixture regression
# --------------------------------------------------------------------------------------------


def _module_hooks_active() -> bool:
    """Whether any global nn.Module hook is registered (torch keeps them module-level)."""
    m = _nn_module
    return bool(m._global_forward_hooks or m._global_forward_pre_hooks
                or m._global_backward_hooks or m._global_backward_pre_hooks)


class ConditionalMixture:
    """The conditional mixture p(x_out | x_in) for N queries, returned by
    `GaussianMixtureRegression`.

    Attributes
    ----------
    weights : Tensor, shape (N, K)
        beta_n(q), eq. 12.
    means : Tensor, shape (N, K, Dout)
        Conditional component means, eq. 8.
    covariances : Tensor, shape (K, Dout, Dout)
        Conditional component covariances, eq. 9 (independent of the query).
    mean : Tensor, shape (N, Dout)
        Mixture mean, eq. 10.
    covariance : Tensor, shape (N, Dout, Dout)
        "total": the exact covariance of the conditional mixture (law of total variance,
        sum beta (Sigma_k + (m_k - m)(m_k - m)^T)); "paper": eq. 11, sum beta^2 Sigma_k.
    """

    __slots__ = ("weights", "means", "covariances", "mean", "covariance")

    def __init__(self, weights, means, covariances, mean, covariance):
        self.weights = weights
        self.means = means
        self.covariances = covariances
        self.mean = mean
        self.covariance = covariance

    def __iter__(self):
        return iter((self.mean, self.covariance))

    def __repr__(self) -> str:
        n, k = self.weights.shape
        return f"ConditionalMixture(N={n}, K={k}, Dout={self.mean.shape[-1]})"


class GaussianMixtureRegression(nn.Module):
    """Gaussian mixture regression (GMR, eqs. 6-12) of ``out_idx`` features given ``in_idx``.

    Built by `GaussianMixture.condition`. Everything that does not depend on the query (the
    Cholesky factors of Sigma_qq, the regression matrices Sigma_sq Sigma_qq^-1 and the
    conditional covariances, eq. 9) is computed once and cached until the parent's parameters
    change. When gradients are needed (autograd enabled and the parent's parameters require
    grad), it is recomputed from the parent in the graph so the result is differentiable in
    both the query and the parent's parameters. Call under ``torch.no_grad()`` (or with the
    parent's parameters frozen) for the cached fast path.

    Parameters
    ----------
    gmm : GaussianMixture
    in_idx, out_idx : sequence of int
        Disjoint feature indices of the inputs q and the outputs.
    covariance : {"total", "paper"}
        Which mixture covariance `forward` reports (see `ConditionalMixture`).
    """

    def __init__(self, gmm: GaussianMixture, in_idx, out_idx, *, covariance: str = "total"):
        super().__init__()
        if covariance not in ("total", "paper"):
            raise ValueError(f"covariance={covariance!r} is not known: use 'total' (law of total "
                             f"variance) or 'paper' (eq. 11).")
        ins, outs = _check_indices(in_idx, out_idx, gmm.n_features)
        self.gmm = gmm
        self.in_idx = ins
        self.out_idx = outs
        self.covariance_mode = covariance
        self._single_shape = (1, len(ins))
        self._sizes = (gmm.n_components, len(ins), len(outs))
        self._cache: dict | None = None
        self._cache_key = None

    @property
    def n_inputs(self) -> int:
        return len(self.in_idx)

    @property
    def n_outputs(self) -> int:
        return len(self.out_idx)

    def extra_repr(self) -> str:
        return f"in_idx={self.in_idx}, out_idx={self.out_idx}, covariance={self.covariance_mode!r}"

    def _precompute(self) -> dict:
        """Query-independent terms from the parent's current parameters (differentiable).

        In coordinates shifted by ``c`` (the mixture's mean input, which keeps the products
        small) the log of ``p_n N(q | mu_q,n, Sigma_qq,n)`` (eq. 12) is a quadratic and the
        conditional means (eq. 8) are affine in q. A batch of queries therefore needs two
        GEMMs: ``q @ W + b`` for the linear parts of both, and the packed products
        ``q_i q_j (i <= j)`` against the quadratic coefficients. Components whose expansion
        could lose more than ~1e-9 to cancellation (far from ``c`` relative to their width)
        are listed in ``exact`` and evaluated from differences ``q - mu_q,n`` instead.
        """
        gmm = self.gmm
        dev = gmm.raw_means.device
        ins = torch.as_tensor(self.in_idx, device=dev)
        outs = torch.as_tensor(self.out_idx, device=dev)
        cov = gmm.covariances  # (K, D, D)
        mu = gmm.means
        k, din, dout = gmm.n_components, len(self.in_idx), len(self.out_idx)
        cov_qq = cov[:, ins][:, :, ins]  # eq. 7, (K, Din, Din)
        cov_sq = cov[:, outs][:, :, ins]  # (K, Dout, Din)
        cov_ss = cov[:, outs][:, :, outs]  # (K, Dout, Dout)
        chol_qq = _cholesky(cov_qq)
        eye = torch.eye(din, dtype=cov.dtype, device=dev)
        inv_chol = torch.linalg.solve_triangular(chol_qq, eye.expand_as(cov_qq), upper=False)
        prec = inv_chol.mT @ inv_chol  # (K, Din, Din), Sigma_qq^-1
        regression = torch.cholesky_solve(cov_sq.mT, chol_qq).mT  # (K, Dout, Din)
        cond_cov = cov_ss - regression @ cov_sq.mT  # eq. 9
        cond_cov = 0.5 * (cond_cov + cond_cov.mT)
        log_norm = (gmm.log_weights - chol_qq.diagonal(dim1=-2, dim2=-1).log().sum(-1)
                    - 0.5 * din * _LOG_2PI)  # (K,)
        mu_q, mu_s = mu[:, ins], mu[:, outs]
        center = gmm.weights.detach() @ mu_q.detach()  # (Din,)
        shifted = mu_q - center  # (K, Din)
        prec_mu = (prec @ shifted.unsqueeze(-1)).squeeze(-1)  # (K, Din)
        const = log_norm - 0.5 * (prec_mu * shifted).sum(-1)  # (K,)
        rows, cols = torch.triu_indices(din, din, device=dev)
        quad = prec[:, rows, cols] * torch.where(rows == cols, -0.5, -1.0).to(cov.dtype)
        reg_t = regression.mT  # (K, Din, Dout)
        linear = torch.cat([prec_mu.T, reg_t.permute(1, 0, 2).reshape(din, k * dout)], 1)
        offset = torch.cat([const, (mu_s - (shifted.unsqueeze(1) @ reg_t).squeeze(1))
                            .reshape(k * dout)])
        with torch.no_grad():
            eps = torch.finfo(cov.dtype).eps
            sigma = cov_qq.diagonal(dim1=-2, dim2=-1).sqrt()
            magnitude = shifted.abs() + 5.0 * sigma
            bound = (magnitude.unsqueeze(-1) * prec.abs() * magnitude.unsqueeze(-2)).sum((-2, -1))
            exact = (bound * eps > 1e-9).nonzero()[:, 0]
        # batched path: features [1, q, q_i q_j] against (1 + Din + P, K) for eq. 12 and
        # [1, q] against (1 + Din, K*Dout) for eq. 8
        beta_coef = torch.cat([const.unsqueeze(0), prec_mu.T, quad.T], 0)
        means_coef = torch.cat([offset[k:].unsqueeze(0), linear[:, k:]], 0)
        return {"center": center, "linear": linear, "offset": offset,
                "beta_coef": beta_coef, "means_coef": means_coef,
                "quad": quad.T.contiguous(), "rows": rows, "cols": cols, "exact": exact,
                "quad_full": -0.5 * prec.detach(),
                "mu_q": mu_q, "inv_chol": inv_chol, "log_norm": log_norm,
                "cond_cov": cond_cov, "cond_cov_flat": cond_cov.reshape(k, dout * dout)}

    def _raw(self) -> tuple[Tensor, Tensor, Tensor]:
        # plain dict lookups: nn.Module.__getattr__ costs ~0.5 us a call on the hot path
        params = self._modules["gmm"]._parameters
        return params["raw_logits"], params["raw_means"], params["raw_scale_tril"]

    def _key(self, raw: tuple[Tensor, Tensor, Tensor]):
        a, b, c = raw  # a dtype or device change moves the data, so data_ptr covers it
        return (a._version, b._version, c._version, a.data_ptr(), b.data_ptr(), c.data_ptr())

    def _cached(self, raw: tuple[Tensor, Tensor, Tensor] | None = None) -> dict:
        key = self._key(self._raw() if raw is None else raw)
        if self._cache is None or self._cache_key != key:
            with torch.no_grad():
                terms = self._precompute()
            if terms["center"].device.type == "cpu":
                arrays = {name: t.numpy() for name, t in terms.items()}
                # the quadratic of eq. 12 as -1/2 q' P q: the full matrices, stacked (Din, K*Din)
                quad = terms["quad_full"]
                arrays["single_weight"] = np.concatenate(
                    [arrays["linear"], quad.permute(1, 0, 2).reshape(quad.shape[1], -1).numpy()],
                    1)
                arrays["single_offset"] = np.concatenate(
                    [arrays["offset"], np.zeros(quad.shape[0] * quad.shape[1])])
                arrays["ones"] = np.ones(quad.shape[0])
                terms["np"] = arrays
            self._cache, self._cache_key = terms, key
        return self._cache

    def forward(self, x_in) -> ConditionalMixture:
        """Condition on N queries.

        Parameters
        ----------
        x_in : Tensor, shape (N, Din)
            Query points q (eq. 6: the features listed in ``in_idx``, in that order).

        Returns
        -------
        ConditionalMixture
            weights (N, K), means (N, K, Dout), covariances (K, Dout, Dout), mean (N, Dout),
            covariance (N, Dout, Dout).
        """
        raw = self._raw()
        p = raw[1]
        grad = torch.is_grad_enabled()
        needs_graph = grad and (raw[0].requires_grad or p.requires_grad or raw[2].requires_grad)
        if (not needs_graph and type(x_in) is Tensor and x_in.shape == self._single_shape
                and x_in.is_cpu and p.is_cpu and x_in.dtype == p.dtype
                and not (grad and x_in.requires_grad)):
            result = self._single_query(x_in, raw)
            if result is not None:
                return result
        x = _as_tensor(x_in, p.dtype, p.device, "x_in")
        if x.dim() != 2 or x.shape[-1] != self.n_inputs:
            raise ValueError(f"x_in must have shape (N, Din) = (N, {self.n_inputs}) for "
                             f"in_idx={self.in_idx}; got {tuple(x.shape)}.")
        _check_data(x, self.n_inputs, "x_in")
        terms = self._precompute() if needs_graph else self._cached()
        return self._evaluate(x, terms)

    def _evaluate(self, x: Tensor, t: dict) -> ConditionalMixture:
        n = x.shape[0]
        k, din, dout = self._sizes
        # in place where no graph is recorded, and in row blocks that stay in cache
        inplace = not (torch.is_grad_enabled() and (x.requires_grad or t["log_norm"].requires_grad))
        if not inplace:
            beta, means, mean, cov = self._block(x, t, None, None)
            return ConditionalMixture(beta, means, t["cond_cov"], mean, cov)
        beta = torch.empty(n, k, dtype=x.dtype, device=x.device)
        means = torch.empty(n, k, dout, dtype=x.dtype, device=x.device)
        mean = torch.empty(n, dout, dtype=x.dtype, device=x.device)
        cov = torch.empty(n, dout, dout, dtype=x.dtype, device=x.device)
        step = _chunk_rows(n, 4 * k * (1 + dout))
        for start in range(0, n, step):
            stop = min(n, start + step)
            _, _, mean[start:stop], cov[start:stop] = self._block(
                x[start:stop], t, beta[start:stop], means[start:stop])
        return ConditionalMixture(beta, means, t["cond_cov"], mean, cov)

    def _block(self, x: Tensor, t: dict, beta_out: Tensor | None, means_out: Tensor | None
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Eqs. 8-12 for the queries x (M, Din); writes into beta_out (M, K) and means_out
        (M, K, Dout) (and works in place) when they are given."""
        n = x.shape[0]
        k, din, dout = self._sizes
        inplace = beta_out is not None
        xc = x - t["center"]  # (M, Din)
        feats = torch.cat([torch.ones_like(xc[:, :1]), xc, xc[:, t["rows"]] * xc[:, t["cols"]]],
                          1)  # (M, 1 + Din + Din(Din+1)/2)
        if inplace:
            log_beta = torch.mm(feats, t["beta_coef"], out=beta_out)  # log of eq. 12 numerator
            means = torch.mm(feats[:, :1 + din], t["means_coef"],
                             out=means_out.view(n, k * dout)).view(n, k, dout)  # eq. 8
        else:
            log_beta = feats @ t["beta_coef"]  # (M, K)
            means = (feats[:, :1 + din] @ t["means_coef"]).view(n, k, dout)  # eq. 8
        exact = t["exact"]
        if exact.numel():
            diff = x.unsqueeze(1) - t["mu_q"][exact]  # (M, R, Din)
            z = torch.einsum("nri,rji->nrj", diff, t["inv_chol"][exact])
            values = t["log_norm"][exact] - 0.5 * z.square().sum(-1)
            log_beta = (log_beta.index_copy_(1, exact, values) if inplace
                        else log_beta.index_copy(1, exact, values))
        top = log_beta.detach().amax(-1, keepdim=True)
        floor = math.log(torch.finfo(x.dtype).tiny) + 1.0  # exp is slow on underflow
        if inplace:
            beta = log_beta.sub_(top).clamp_min_(floor).exp_()
            beta = beta.div_(beta.sum(-1, keepdim=True))  # eq. 12, (M, K)
        else:
            beta = (log_beta - top).clamp_min(floor).exp()
            beta = beta / beta.sum(-1, keepdim=True)  # eq. 12, (M, K)
        if dout == 1:
            mean = (beta * means.squeeze(-1)).sum(-1, keepdim=True)  # eq. 10, (M, 1)
        else:
            mean = torch.bmm(beta.unsqueeze(1), means).squeeze(1)  # eq. 10, (M, Dout)
        if self.covariance_mode == "paper":
            cov = (beta.square() @ t["cond_cov_flat"]).view(n, dout, dout)  # eq. 11
        else:
            # law of total variance: sum_k beta_k (Sigma_k + (m_k - m)(m_k - m)^T)
            dev = means - mean.unsqueeze(1)  # (M, K, Dout)
            within = (beta @ t["cond_cov_flat"]).view(n, dout, dout)
            if dout == 1 and inplace:
                spread = dev.squeeze(-1).square_().mul_(beta).sum(-1).view(n, 1, 1)
            elif dout == 1:
                spread = (dev.squeeze(-1).square() * beta).sum(-1).view(n, 1, 1)
            else:
                spread = torch.bmm((dev * beta.unsqueeze(-1)).mT, dev)
            cov = within.add_(spread) if inplace else within + spread
        return beta, means, mean, cov

    def __call__(self, *args, **kwargs):
        # nn.Module.__call__ costs a few microseconds of hook bookkeeping, a tenth of a single
        # query's time; go straight to forward when no hook of any kind is registered
        if (self._forward_hooks or self._forward_pre_hooks or self._backward_hooks
                or self._backward_pre_hooks or _module_hooks_active()):
            return super().__call__(*args, **kwargs)
        return self.forward(*args, **kwargs)

    def _single_query(self, x_in: Tensor, raw) -> ConditionalMixture | None:
        """The same computation for one CPU query, in numpy (per-op overhead dominates, so the
        query passes through two small dot products: ``q @ [linear | Q]`` then
        ``(Q q) . q`` for the quadratic of eq. 12). Returns None (use the general path) when
        the query is not finite."""
        t = self._cached(raw)
        c = t["np"]
        k, din, dout = self._sizes
        q = (x_in.detach() if x_in.requires_grad else x_in).numpy()[0]
        if not all(map(math.isfinite, q.tolist())):
            return None
        xc = q - c["center"]
        lin = np.dot(xc, c["single_weight"])
        lin += c["single_offset"]
        log_beta = lin[:k]
        log_beta += np.dot(lin[k + k * dout:].reshape(k, din), xc)  # eq. 12 numerator
        exact = c["exact"]
        if exact.size:
            z = np.einsum("ri,rji->rj", q - c["mu_q"][exact], c["inv_chol"][exact])
            log_beta[exact] = c["log_norm"][exact] - 0.5 * (z * z).sum(-1)
        top = log_beta.max()
        if not math.isfinite(top):
            return None
        beta = np.exp(log_beta - top)
        beta /= np.dot(beta, c["ones"])  # eq. 12 (a dot is cheaper than .sum() here)
        means = lin[k:k + k * dout].reshape(k, dout)  # eq. 8
        mean = np.dot(beta, means)  # eq. 10, (Dout,)
        if self.covariance_mode == "paper":
            cov = np.dot(beta * beta, c["cond_cov_flat"])  # eq. 11
        else:
            dev = means - mean
            if dout == 1:
                cov = np.dot(beta, c["cond_cov_flat"] + dev * dev)
            else:
                cov = np.dot(beta, c["cond_cov_flat"]) + np.dot(dev.T * beta, dev).reshape(-1)
        return ConditionalMixture(torch.from_numpy(beta.reshape(1, k)),
                                  torch.from_numpy(means.reshape(1, k, dout)), t["cond_cov"],
                                  torch.from_numpy(mean.reshape(1, dout)),
                                  torch.from_numpy(cov.reshape(1, dout, dout)))


# --------------------------------------------------------------------------------------------
# model selection
# --------------------------------------------------------------------------------------------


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


def _sweep(xc: Tensor, cands: list[int], *, init: str, gen: torch.Generator, reg_covar: float,
           max_iter: int, tol: float, n_init: int, sw: Tensor | None, progress: bool,
           batched: bool, evaluate: Tensor | None = None) -> dict[int, dict]:
    """EM for every candidate size on the centred rows ``xc`` (N, D), in padded batches.

    Returns, per K, the best of its ``n_init`` restarts: parameters (centred coordinates),
    ``n_iter``, ``converged``, ``lower_bound``, ``history``, ``total`` (the weighted
    log-likelihood of ``xc``) and, when ``evaluate`` (M, D) is given, ``evaluate_total``
    (the log-likelihood of those rows).
    """
    groups = _buckets(cands, 512) if batched else [[k] for k in cands]
    fits: dict[int, dict] = {}
    for group in groups:
        sizes = [k for k in group for _ in range(int(n_init))]
        with torch.no_grad():
            state = _init_state(xc, sizes, init, gen, reg_covar, sw)
            result = _run_em(xc, state, reg_covar=reg_covar, max_iter=int(max_iter),
                             tol=float(tol), sample_weight=sw, progress=progress,
                             desc=f"EM K={group[-1]}..{group[0]}")
            # log-likelihood of the final parameters (one more batched E-step)
            final = _EMState(result["log_weights"], result["means"], result["covariances"],
                             state.valid)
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
    gen = torch.Generator(device=xc.device).manual_seed(int(seed))
    options = {"init": init, "gen": gen, "reg_covar": reg_covar, "max_iter": max_iter,
               "tol": tol, "n_init": n_init, "progress": progress, "batched": batched}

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
            for k in kept:
                scores[k] += -2.0 * fits[k]["evaluate_total"]
        best_k = min(scores, key=scores.get)
        refit = _sweep(xc, [best_k], sw=sw, **options)[best_k]
        return model_from(best_k, refit), scores

    fits = _sweep(xc, cands, sw=sw, **options)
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
