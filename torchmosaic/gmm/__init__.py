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

# ruff: noqa: F401  (the modules' public names, importable from the package too)

from torchmosaic.gmm._validation import NotFittedError
from torchmosaic.gmm.density import (
    component_log_prob,
    expansion_is_inexact,
    log_normalizer,
    mixture_log_prob,
    precision_factors,
    quadratic_coefficients,
    whitened_log_prob,
)
from torchmosaic.gmm.mixture import GaussianMixture
from torchmosaic.gmm.regression import (
    ConditionalMixture,
    GaussianMixtureRegression,
    conditional_terms,
)
from torchmosaic.gmm.selection import (
    CRITERIA,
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
        from torchmosaic.gmm._validation import _convergence_warning

        return _convergence_warning()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
