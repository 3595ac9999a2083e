"""The Gaussian log-density, in one place: every other module of the package calls these.

Two forms of the same ``log w_k + log N(x | mu_k, Sigma_k)``:

- the exact form, from differences ``x - mu_k`` whitened by the Cholesky factor
  (`component_log_prob` by a triangular solve; `whitened_log_prob` with a precomputed
  ``L^-1`` for the few components a hot loop evaluates this way);
- the expanded quadratic form (`quadratic_coefficients`): ``x'Px - 2x'P mu + mu'P mu`` as
  coefficients against per-point features ``[1, x, x_i x_j (i <= j)]``, so that a batch of
  points against a batch of components is one GEMM, without an (N, K, D) tensor. EM's
  E-step and GMR's eq. 12 use it; it is 3-10x faster than the exact form at the paper's
  sizes. It loses precision to cancellation for a component far from the origin relative
  to its width, which `expansion_is_inexact` detects; those components use the exact form.

Both forms are tested against each other and against scipy (tests/gmm/test_gmm.py).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchmosaic.gmm._validation import _cholesky

_LOG_2PI = math.log(2.0 * math.pi)
_BLOCK_BYTES = 1 << 21  # row blocks of the E-step stay within L2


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


def log_normalizer(log_weights: Tensor, scale_tril: Tensor) -> Tensor:
    """``log w_k - log |L_k| - D/2 log(2 pi)``, the constant of each weighted component.

    Parameters
    ----------
    log_weights : Tensor, shape (K,)
    scale_tril : Tensor, shape (K, D, D)

    Returns
    -------
    Tensor, shape (K,)
    """
    d = scale_tril.shape[-1]
    return (log_weights - scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)
            - 0.5 * d * _LOG_2PI)


def precision_factors(cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Cholesky factor ``L``, its inverse ``L^-1`` and the precision ``Sigma^-1 = L^-T L^-1``.

    Parameters
    ----------
    cov : Tensor, shape (K, D, D)

    Returns
    -------
    chol, inv_chol, precision : Tensor, each shape (K, D, D)
        A failed factorisation raises ValueError saying what to change.
    """
    chol = _cholesky(cov)
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    inv_chol = torch.linalg.solve_triangular(chol, eye.expand_as(cov), upper=False)
    return chol, inv_chol, inv_chol.mT @ inv_chol


def whitened_log_prob(x: Tensor, means: Tensor, inv_chol: Tensor, log_norm: Tensor) -> Tensor:
    """The exact form ``log_norm_r - |L_r^-1 (x - mu_r)|^2 / 2`` for R components.

    Parameters
    ----------
    x : Tensor, shape (M, D)
    means : Tensor, shape (R, D)
    inv_chol : Tensor, shape (R, D, D)
        ``L_r^-1`` (from `precision_factors`).
    log_norm : Tensor, shape (R,)
        From `log_normalizer`.

    Returns
    -------
    Tensor, shape (M, R)
    """
    whiten = inv_chol.mT  # (R, D, D): z = (x - mu) @ L^-T
    if means.shape[0] <= 4:  # the usual case: one or two narrow components, no batched matmul
        cols = [((x - means[r]) @ whiten[r]).square().sum(-1) for r in range(means.shape[0])]
        return log_norm - 0.5 * torch.stack(cols, -1)
    z = torch.bmm(x.unsqueeze(0) - means.unsqueeze(1), whiten)  # (R, M, D)
    return log_norm - 0.5 * z.square().sum(-1).T


def quadratic_coefficients(log_norm: Tensor, means: Tensor, precision: Tensor, rows: Tensor,
                           cols: Tensor) -> Tensor:
    """Coefficients of the expanded quadratic form of ``log_norm_k + log N(x | mu_k, P_k^-1)``
    up to the normaliser already in ``log_norm``.

    ``features @ coef`` with ``features = [1, x, x_i x_j for (i, j) in zip(rows, cols)]``
    (the upper triangle, ``i <= j``) gives
    ``log_norm_k - (x - mu_k)' P_k (x - mu_k) / 2`` for every point and component.

    Parameters
    ----------
    log_norm : Tensor, shape (K,)
    means : Tensor, shape (K, D)
    precision : Tensor, shape (K, D, D)
    rows, cols : Tensor of int, shape (D (D + 1) / 2,)
        ``torch.triu_indices(D, D)``.

    Returns
    -------
    Tensor, shape (1 + D + D (D + 1) / 2, K)
        Rows: the constant, the linear coefficients ``P mu``, the packed quadratic ones.
    """
    prec_mu = (precision @ means.unsqueeze(-1)).squeeze(-1)  # (K, D)
    const = log_norm - 0.5 * (prec_mu * means).sum(-1)  # (K,)
    # x'Px = sum_i P_ii x_i^2 + 2 sum_{i<j} P_ij x_i x_j, times -1/2
    scale = torch.where(rows == cols, -0.5, -1.0).to(precision.dtype)
    packed = precision[:, rows, cols] * scale  # (K, P)
    return torch.cat([const.unsqueeze(0), prec_mu.T, packed.T], 0)


def expansion_is_inexact(means: Tensor, variances: Tensor, precision: Tensor) -> Tensor:
    """Components whose expanded quadratic form could lose more than ~1e-9 (absolute).

    The terms of the expansion are bounded by ``sum_ij m_i |P_ij| m_j`` with
    ``m = |mu| + 5 sigma``, the reach of the points this component explains; rounding
    loses about ``eps`` times that.

    Parameters
    ----------
    means : Tensor, shape (K, D)
        In the coordinates the features are built in.
    variances : Tensor, shape (K, D)
        The covariance diagonals.
    precision : Tensor, shape (K, D, D)

    Returns
    -------
    Tensor of bool, shape (K,)
    """
    eps = torch.finfo(means.dtype).eps
    reach = means.abs() + 5.0 * variances.sqrt()  # (K, D)
    bound = (reach.unsqueeze(-1) * precision.abs() * reach.unsqueeze(-2)).sum((-2, -1))
    return bound * eps > 1e-9


def _chunk_rows(n: int, width: int) -> int:
    """Rows per block so that an (rows, width) float64 block stays within ~2 MB (L2): the
    E-step's passes over the responsibilities then run from cache, 3-4x faster than
    streaming the whole (N, B*K) array from memory several times."""
    if n * width * 8 <= 2 * _BLOCK_BYTES:  # small enough: one block, fewer small ops
        return n
    return max(64, min(n, _BLOCK_BYTES // (8 * max(width, 1))))
