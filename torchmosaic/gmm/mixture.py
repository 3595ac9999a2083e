"""The `GaussianMixture` module: a full-covariance Gaussian mixture (eqs. 1-2).

Its parameters are unconstrained ``raw_*`` tensors (mixing logits, means, lower-Cholesky
factors whose diagonal is stored as a logarithm), so the same module is fitted by EM (`fit`,
equal to scikit-learn from the same start; the engine is :mod:`torchmosaic.gmm.em`) or by
gradient descent (`fit_gradient`). Densities come from :mod:`torchmosaic.gmm.density`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from torchmosaic.gmm._validation import (
    NotFittedError,
    _as_tensor,
    _check_data,
    _cholesky,
    _naming_reg_covar,
)
from torchmosaic.gmm.density import component_log_prob, mixture_log_prob
from torchmosaic.gmm.em import (
    _EMState,
    _init_state,
    _run_em,
    _run_starts,
    _start_generators,
    _warn_not_converged,
)
from torchmosaic.gmm.regression import GaussianMixtureRegression
from torchmosaic.progress import bar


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

    Notes
    -----
    A new module has no parameters yet: `log_prob`, `sample`, `score`, `condition` and the
    other evaluations raise `NotFittedError` until `fit`, `fit_gradient`,
    `from_parameters` or `load_state_dict` gives it some (scikit-learn's behaviour; the
    zero-initialised ``raw_*`` tensors are placeholders, not a model).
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

    @property
    def is_fitted(self) -> bool:
        """Whether the module has parameters (from `fit`, `fit_gradient`, `from_parameters`
        or `load_state_dict`)."""
        return self._has_params

    def _check_fitted(self, what: str) -> None:
        if not self._has_params:
            raise NotFittedError(
                f"This GaussianMixture(n_components={self.n_components}, n_features="
                f"{self.n_features}) has no parameters yet, so {what} has nothing to use: call "
                f"fit(x) (or fit_gradient), build it with GaussianMixture.from_parameters, or "
                f"load a state dict first.")

    def _data(self, x, name: str = "x") -> Tensor:
        p = self.raw_means
        x = _as_tensor(x, p.dtype, p.device, name)
        _check_data(x, self.n_features, name)
        return x

    def component_log_prob(self, x) -> Tensor:
        """log N(x | mu_k, Sigma_k) for every component, (..., D) -> (..., K)."""
        x = self._data(x)  # bad input is reported first, fitted or not
        self._check_fitted("component_log_prob")
        return component_log_prob(x, self.means, self.scale_tril)

    def log_prob(self, x) -> Tensor:
        """Log-density of the mixture (eq. 1), differentiable.

        Parameters
        ----------
        x : Tensor, shape (..., D)

        Returns
        -------
        Tensor, shape (...)
        """
        x = self._data(x)  # bad input is reported first, fitted or not
        self._check_fitted("log_prob")
        return mixture_log_prob(x, self.log_weights, self.means, self.scale_tril)

    def forward(self, x) -> Tensor:
        """Same as `log_prob`."""
        return self.log_prob(x)

    def responsibilities(self, x) -> Tensor:
        """Posterior probability of each component, (..., D) -> (..., K)."""
        self._check_fitted("responsibilities")
        joint = self.component_log_prob(x) + self.log_weights
        return torch.softmax(joint, -1)

    def score(self, x) -> float:
        """Mean log-likelihood of x (N, D)."""
        self._check_fitted("score")
        with torch.no_grad():
            return float(self.log_prob(x).mean())

    def bic(self, x) -> float:
        """Bayesian information criterion on x (N, D): -2 log L + p log N (lower is better)."""
        self._check_fitted("bic")
        x = self._data(x)
        n = x.reshape(-1, self.n_features).shape[0]
        with torch.no_grad():
            total = float(self.log_prob(x).sum())
        return -2.0 * total + self.n_parameters() * math.log(n)

    def aic(self, x) -> float:
        """Akaike information criterion on x (N, D): -2 log L + 2 p (lower is better)."""
        self._check_fitted("aic")
        with torch.no_grad():
            total = float(self.log_prob(x).sum())
        return -2.0 * total + 2.0 * self.n_parameters()

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draw n points, shape (n, D).

        ``n`` must be an integer >= 1 (scikit-learn raises ValueError for ``n_samples < 1``
        too; an empty draw is almost always a bug upstream)."""
        self._check_fitted("sample")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ValueError(f"sample(n) needs an integer n >= 1 (the number of points to "
                             f"draw); got n={n!r}.")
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
            As scikit-learn's ``warm_start``, the convergence test of the first iteration
            compares against the module's previous ``lower_bound_`` (``-inf`` after
            `from_parameters` or `load_state_dict`), so repeated ``max_iter=1`` warm fits
            converge once the log-likelihood stops moving.
        n_init : int
            Independent initialisations; the best final likelihood wins. The first is the
            ``n_init=1`` start of the same ``seed``, so more starts are never worse than one;
            the others run together as one batch.
        seed : int
        sample_weight : Tensor, shape (N,), optional
            Non-negative weights of the samples.
        progress : bool
            Show a progress bar.

        Returns
        -------
        self

        Warns
        -----
        ConvergenceWarning
            When ``max_iter > 0`` and the start kept stopped at ``max_iter`` without
            meeting ``tol`` (scikit-learn's warning; ``converged_`` is then False).
        """
        xc, center, sw = self._prepare_fit(x, sample_weight)
        if int(max_iter) < 0 or int(n_init) < 1:
            raise ValueError(f"max_iter must be >= 0 and n_init >= 1; got {max_iter}, {n_init}.")
        previous_bound = -math.inf
        if init == "params":
            previous_bound = self.lower_bound_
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
            generators = _start_generators(seed, xc.device)
            if int(max_iter) == 0:   # the first start's initialisation, as with n_init=1
                with torch.no_grad(), _naming_reg_covar(self.reg_covar):
                    state = _init_state(xc, [self.n_components], init, generators[0],
                                        self.reg_covar, sw)
        with torch.no_grad():
            if int(max_iter) == 0:
                self._set_from_state(state.log_weights[0], state.means[0] + center,
                                     state.covariances[0])
                self.n_iter_, self.converged_ = 0, False
                self.lower_bound_, self.lower_bounds_ = previous_bound, []
                return self
            options = {"reg_covar": self.reg_covar, "max_iter": int(max_iter),
                       "tol": float(tol), "sample_weight": sw, "progress": progress}
            with _naming_reg_covar(self.reg_covar):
                if init == "params":
                    result = _run_em(xc, state, previous_bound=previous_bound, **options)
                else:
                    result = _run_starts(xc, [self.n_components], int(n_init), init,
                                         generators, **options)
            best = int(torch.argmax(result["lower_bound"]))
            self._set_from_state(result["log_weights"][best], result["means"][best] + center,
                                 result["covariances"][best])
        self.n_iter_ = int(result["n_iter"][best])
        self.converged_ = bool(result["converged"][best])
        self.lower_bound_ = float(result["lower_bound"][best])
        self.lower_bounds_ = result["history"][best]
        if not self.converged_:
            failed = (~result["converged"]).nonzero()[:, 0].tolist()
            several = int(n_init) > 1
            _warn_not_converged(
                f"GaussianMixture(n_components={self.n_components}).fit",
                [(f"start {best}, the best of n_init={n_init}" if several else "its start",
                  self.lower_bounds_)], int(max_iter), float(tol), stacklevel=3,
                note=f"; starts {failed} stopped at max_iter" if several else "")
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
        if init == "params":
            self._check_fitted("fit_gradient(init='params')")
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

    def condition(self, in_idx, out_idx, *, covariance: str = "total", gate_idx=None
                  ) -> GaussianMixtureRegression:
        """Gaussian mixture regression of ``x[out_idx]`` given ``x[in_idx]`` (eqs. 6-12).

        ``gate_idx`` (a subset of ``in_idx``) computes eq. 12's weights from those features
        alone; see :class:`~torchmosaic.gmm.regression.GaussianMixtureRegression`.
        """
        self._check_fitted("condition")
        return GaussianMixtureRegression(self, in_idx, out_idx, covariance=covariance,
                                         gate_idx=gate_idx)

    def regress(self, x_in, in_idx, out_idx, *, covariance: str = "total"
                ) -> tuple[Tensor, Tensor]:
        """Conditional mean (N, Dout) (eq. 10) and covariance (N, Dout, Dout) given x_in.

        ``x_in`` of shape (Din,) is one query; the results are then (Dout,) and (Dout, Dout).
        """
        self._check_fitted("regress")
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
        self.lower_bound_ = -math.inf  # the bound of the parameters it replaced

