"""Gaussian mixture models: EM and gradient fitting, regression (GMR), model selection.

The paper encodes every forward and inverse model as a full-covariance Gaussian mixture over
the joint space of states and actions (sec. 3.2.3, eqs. 1-2) and reads predictions and motor
commands out of it with Gaussian mixture regression (sec. 3.3.1, eqs. 5-12). The paper chooses
the number of components by the Bayesian information criterion (Fig. 9).

Layout (data flows top to bottom):

- :mod:`~torchmosaic.gmm.density`: the Gaussian log-density, the one owner of the formula
  (exact and expanded-quadratic forms, pure tensor functions);
- :mod:`~torchmosaic.gmm.em`: the batched EM engine (E/M steps, initialisation);
- :mod:`~torchmosaic.gmm.mixture`: the `GaussianMixture` module;
- :mod:`~torchmosaic.gmm.regression`: GMR (`GaussianMixtureRegression`, `ConditionalMixture`);
- :mod:`~torchmosaic.gmm.selection`: `select_n_components` and the effective sample size.
"""

# The private names are re-exported so that code written against the old single-file
# module (``from torchmosaic.gmm import _EMState, _run_em``) keeps working.
# ruff: noqa: F401

from torchmosaic.gmm._validation import (
    _CHOLESKY_HINT,
    NotFittedError,
    _as_tensor,
    _check_data,
    _check_indices,
    _cholesky,
    _convergence_warning,
)
from torchmosaic.gmm.density import (
    _BLOCK_BYTES,
    _LOG_2PI,
    _chunk_rows,
    component_log_prob,
    expansion_is_inexact,
    log_normalizer,
    mixture_log_prob,
    precision_factors,
    quadratic_coefficients,
    whitened_log_prob,
)
from torchmosaic.gmm.em import (
    _LLOYD_ITERATIONS,
    _em_iteration,
    _EMState,
    _exact_log_prob,
    _Features,
    _init_state,
    _kmeans_plusplus,
    _lloyd,
    _log_likelihood,
    _log_prob_coefficients,
    _m_step,
    _normalize,
    _params_from_sums,
    _run_em,
    _weighted_mean_loglik,
)
from torchmosaic.gmm.mixture import GaussianMixture
from torchmosaic.gmm.regression import (
    ConditionalMixture,
    GaussianMixtureRegression,
    conditional_terms,
)
from torchmosaic.gmm.selection import (
    CRITERIA,
    _buckets,
    _group_labels,
    _sweep,
    autocorrelation_time,
    effective_sample_size,
    select_n_components,
)

__all__ = [
    "GaussianMixture",
    "GaussianMixtureRegression",
    "ConditionalMixture",
    "conditional_terms",
    "NotFittedError",
    "ConvergenceWarning",
    "select_n_components",
    "autocorrelation_time",
    "effective_sample_size",
    "component_log_prob",
    "mixture_log_prob",
]


def __getattr__(name: str):
    # made on first use: a subclass of scikit-learn's ConvergenceWarning needs scikit-learn,
    # which importing torchmosaic.gmm should not import
    if name == "ConvergenceWarning":
        return _convergence_warning()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
