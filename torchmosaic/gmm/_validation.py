"""Input checks shared by the Gaussian-mixture modules (shapes, finiteness, indices, Cholesky)."""

from __future__ import annotations

import contextlib
import functools

import numpy as np
import torch
from torch import Tensor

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


class CovarianceError(ValueError):
    """A component covariance is not positive definite (its Cholesky factorisation failed)."""


def _cholesky(cov: Tensor) -> Tensor:
    """Lower Cholesky factors of (..., D, D), with a helpful error when one fails."""
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info != 0).any()):
        bad = (info != 0).reshape(-1).nonzero()[:, 0].tolist()
        raise CovarianceError(f"Cholesky decomposition failed for component(s) {bad[:10]}. "
                              + _CHOLESKY_HINT)
    return chol


@contextlib.contextmanager
def _naming_reg_covar(reg_covar: float):
    """Re-raise a `CovarianceError` from EM with the model's ``reg_covar`` named.

    With ``reg_covar=0`` a component that collapses onto fewer than D+1 distinct points (or a
    degenerate feature) has a singular covariance. gmr falls back to pseudo-inverses there;
    a singular Gaussian has no density, so here the fix is to regularise."""
    try:
        yield
    except CovarianceError as err:
        if reg_covar == 0:
            hint = (" This model has reg_covar=0: set reg_covar > 0 (scikit-learn's default "
                    "is 1e-6) so that every covariance is positive definite.")
        else:
            hint = f" This model has reg_covar={reg_covar:g}."
        raise CovarianceError(str(err) + hint) from err


class NotFittedError(ValueError, AttributeError):
    """A `GaussianMixture` was used before it had parameters (scikit-learn's NotFittedError is
    also a ValueError and an AttributeError subclass)."""


@functools.cache
def _convergence_warning() -> type[UserWarning]:
    """``torchmosaic.gmm.ConvergenceWarning``, made on first use.

    A subclass of scikit-learn's ``ConvergenceWarning`` where scikit-learn is installed (a
    filter or ``pytest.warns`` written for scikit-learn's EM catches ours too), else of
    ``UserWarning`` (as scikit-learn's is). Made on first use so that importing the package
    does not import scikit-learn, which is not a dependency."""
    try:
        from sklearn.exceptions import ConvergenceWarning as base
    except ImportError:
        base = UserWarning
    return type("ConvergenceWarning", (base,), {
        "__module__": "torchmosaic.gmm",
        "__doc__": "EM stopped at ``max_iter`` before the mean log-likelihood changed by less "
                   "than ``tol`` (scikit-learn's ConvergenceWarning, when it is installed)."})
