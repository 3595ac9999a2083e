"""Properties that the peers' own test suites check, tested on torchmosaic against the peers.

- scikit-learn ``sklearn/mixture/tests/test_gaussian_mixture.py``: warm starts converge
  (``test_convergence_detected_with_warm_start``, ``test_warm_start``), EM that stops at
  ``max_iter`` warns (``test_gaussian_mixture_fit_convergence_warning``), more starts are
  never worse (``test_multiple_init``, ``test_init``), ``sample`` validates
  ``n_samples`` (``test_sample``), an unfitted model raises ``NotFittedError``
  (``test_gaussian_mixture_fit_predict`` / ``check_is_fitted``), degenerate data with no
  regularisation fails clearly (``test_regularisation``);
- gmr ``gmr/tests/test_gmm.py`` and ``test_mvn.py``: conditioning on one sample given as a flat
  array (``test_conditional_distribution``, ``test_condition``).

tslearn's properties: tests/test_dtw_peer_properties.py.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gmr import GMM
from sklearn.exceptions import ConvergenceWarning
from sklearn.exceptions import NotFittedError as SkNotFittedError
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from torchmosaic.gmm import GaussianMixture, NotFittedError, select_n_components

pytestmark = pytest.mark.usefixtures("one_thread")


def t64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def blobs(seed: int = 0, n: int = 400):
    rng = np.random.default_rng(seed)
    means = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.0], [-5.0, 4.0, 3.0]])
    labels = rng.integers(0, 3, n)
    x = means[labels] + rng.normal(size=(n, 3)) * np.array([1.0, 0.5, 0.8])
    return x


def start_parameters(x, k, seed=1):
    rng = np.random.default_rng(seed)
    means = x[rng.choice(len(x), k, replace=False)]
    covs = np.repeat(np.cov(x.T)[None] * 0.5, k, 0)
    return np.full(k, 1.0 / k), means, covs


# ------------------------------------------------------------------------------------------
# scikit-learn: warm starts
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("max_iter", [1, 2, 50])
def test_warm_start_converges_and_follows_sklearn(max_iter):
    """Repeated warm fits of max_iter iterations: the same lower bounds, convergence flags
    and iteration counts as scikit-learn's warm_start=True from the same parameters."""
    x = blobs()
    w, m, c = start_parameters(x, 3)
    ours = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    peer = SkGaussianMixture(3, covariance_type="full", tol=1e-3, max_iter=max_iter,
                             warm_start=True, weights_init=w, means_init=m,
                             precisions_init=np.linalg.inv(c))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for _ in range(100):
            peer.fit(x)
            ours.fit(t64(x), init="params", max_iter=max_iter, tol=1e-3)
            assert ours.lower_bound_ == pytest.approx(peer.lower_bound_, rel=1e-10, abs=1e-12)
            assert ours.converged_ == peer.converged_
            assert ours.n_iter_ == peer.n_iter_
            if peer.converged_:
                break
    assert ours.converged_ and ours.n_iter_ <= max_iter


def test_warm_start_after_a_cold_fit_keeps_the_previous_bound():
    """sklearn's test_warm_start: after a converged fit, a warm fit on the same data converges
    at once (its first change is measured against the previous bound)."""
    x = t64(blobs(2))
    g = GaussianMixture(3, 3).fit(x, tol=1e-6, max_iter=1000)
    assert g.converged_
    g.fit(x, init="params", max_iter=1, tol=1e-6)
    assert g.converged_ and g.n_iter_ == 1
    # a fresh start from the same parameters restarts the test (-inf), as sklearn without
    # warm_start: one iteration is then never "converged"
    h = GaussianMixture.from_parameters(g.weights.detach(), g.means.detach(),
                                        g.covariances.detach())
    with pytest.warns(ConvergenceWarning):     # scikit-learn's fit warns here too
        h.fit(x, init="params", max_iter=1, tol=1e-6)
    assert not h.converged_


def _warned(fit) -> bool:
    """Whether ``fit()`` emitted a ConvergenceWarning (scikit-learn's class: ours is one)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit()
    return any(issubclass(w.category, ConvergenceWarning) for w in caught)


@pytest.mark.parametrize("max_iter", [1, 2, 50])
def test_convergence_warning_exactly_when_sklearn_warns(max_iter):
    """sklearn's test_gaussian_mixture_fit_convergence_warning and its warm starts: from the
    same parameters, each fit warns exactly when scikit-learn's does, and only then."""
    x = blobs(1)
    w, m, c = start_parameters(x, 3)
    ours = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    peer = SkGaussianMixture(3, covariance_type="full", tol=1e-3, max_iter=max_iter,
                             warm_start=True, weights_init=w, means_init=m,
                             precisions_init=np.linalg.inv(c))
    warned = []
    for _ in range(100):
        sk_warned = _warned(lambda: peer.fit(x))
        our_warned = _warned(lambda: ours.fit(t64(x), init="params", max_iter=max_iter,
                                              tol=1e-3))
        assert our_warned == sk_warned == (not peer.converged_)
        warned.append(our_warned)
        if peer.converged_:
            break
    assert warned[-1] is False and (warned[0] is True or max_iter == 50)


def test_convergence_warning_class_and_message():
    """A subclass of scikit-learn's ConvergenceWarning, exported from torchmosaic.gmm, once
    per fit (not per start), naming the start kept; none for max_iter=0 (scikit-learn: the
    caller asked for the initialisation only) or a converged fit."""
    from torchmosaic.gmm import ConvergenceWarning as Ours

    assert issubclass(Ours, ConvergenceWarning) and Ours.__module__ == "torchmosaic.gmm"
    x = t64(blobs(3))
    with pytest.warns(Ours, match=r"GaussianMixture\(n_components=3\)\.fit did not converge: "
                                  r"EM stopped at max_iter=1 .* \(start \d, the best of "
                                  r"n_init=4: after one iteration\); starts \[0, 1, 2, 3\]"
                      ) as record:
        GaussianMixture(3, 3).fit(x, max_iter=1, n_init=4)
    assert len(record) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", Ours)
        GaussianMixture(3, 3).fit(x, max_iter=0, n_init=4)
        assert GaussianMixture(3, 3).fit(x, max_iter=1000, n_init=2).converged_
        select_n_components(x, [1, 2, 3], max_iter=1000, n_init=2)


def test_select_n_components_warns_once_naming_each_k():
    """The batched sweep fits every K (and every start) together: one warning per call,
    naming each K whose kept start stopped at max_iter (every K, after one iteration)."""
    x = t64(blobs(4))
    with pytest.warns(ConvergenceWarning) as record:
        select_n_components(x, [1, 2, 4], max_iter=1, n_init=3)
    assert len(record) == 1
    message = str(record[0].message)
    assert all(f"the best start of K={k}:" in message for k in (1, 2, 4)), message
    with pytest.warns(ConvergenceWarning, match="K=2 without fold 1") as record:
        select_n_components(x, [1, 2], max_iter=1, criterion="heldout",
                            folds=np.arange(len(x)) % 2)
    assert len(record) == 1


def test_more_starts_are_never_worse_like_sklearn():
    """sklearn's test_multiple_init (n_init=5 scores at least n_init=1's, same seed) and
    test_init (after one iteration, n_init=10's lower bound is at least n_init=1's, 15
    seeds): n_init's first start is the n_init=1 start. Also for select_n_components."""
    rng = np.random.RandomState(0)
    x = t64(rng.randn(50, 5))
    for init in ("kmeans++", "kmeans", "random"):
        one = GaussianMixture(2, 5).fit(x, init=init, seed=0).score(x)
        five = GaussianMixture(2, 5).fit(x, init=init, n_init=5, seed=0).score(x)
        assert five >= one, init
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for seed in range(15):
            x = t64(np.random.RandomState(seed).rand(50, 2) * 10)
            for init in ("kmeans++", "random"):
                one = GaussianMixture(3, 2).fit(x, init=init, max_iter=1, seed=seed)
                ten = GaussianMixture(3, 2).fit(x, init=init, max_iter=1, n_init=10, seed=seed)
                assert ten.lower_bound_ >= one.lower_bound_, (seed, init)
                sweep = [select_n_components(x, [3], init=init, max_iter=1, n_init=n,
                                             seed=seed)[0].lower_bound_ for n in (1, 10)]
                assert sweep[1] >= sweep[0] == one.lower_bound_, (seed, init)


# ------------------------------------------------------------------------------------------
# scikit-learn: sample
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, -1])
def test_sample_needs_at_least_one_point_like_sklearn(n):
    x = blobs()
    peer = SkGaussianMixture(3, random_state=0).fit(x)
    with pytest.raises(ValueError):
        peer.sample(n)
    g = GaussianMixture(3, 3).fit(t64(x))
    with pytest.raises(ValueError, match=r"integer n >= 1.*n=" + str(n)):
        g.sample(n)
    with pytest.raises(ValueError, match=r"integer n >= 1"):
        g.sample(2.5)
    assert g.sample(1).shape == (1, 3)


# ------------------------------------------------------------------------------------------
# scikit-learn: unfitted models
# ------------------------------------------------------------------------------------------


def test_unfitted_model_raises_not_fitted_like_sklearn():
    x = blobs()
    with pytest.raises(SkNotFittedError):
        SkGaussianMixture(3).score_samples(x)
    g = GaussianMixture(3, 3)
    assert not g.is_fitted
    calls = {
        "sample": lambda: g.sample(5),
        "log_prob": lambda: g.log_prob(t64(x)),
        "forward": lambda: g(t64(x)),
        "component_log_prob": lambda: g.component_log_prob(t64(x)),
        "responsibilities": lambda: g.responsibilities(t64(x)),
        "score": lambda: g.score(t64(x)),
        "bic": lambda: g.bic(t64(x)),
        "aic": lambda: g.aic(t64(x)),
        "condition": lambda: g.condition([0, 1], [2]),
        "regress": lambda: g.regress(t64(x[:, :2]), [0, 1], [2]),
    }
    for name, call in calls.items():
        with pytest.raises(NotFittedError, match=r"no parameters yet.*fit\(x\)") as info:
            call()
        assert (name if name != "forward" else "log_prob") in str(info.value)
    # NotFittedError is a ValueError and an AttributeError, as scikit-learn's
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)


def test_every_way_of_giving_parameters_makes_the_model_fitted():
    x = t64(blobs())
    fitted = GaussianMixture(3, 3).fit(x)
    ways = {
        "fit": fitted,
        "fit_gradient": GaussianMixture(3, 3).fit_gradient(x, steps=3, lr=0.01),
        "from_parameters": GaussianMixture.from_parameters(
            fitted.weights.detach(), fitted.means.detach(), fitted.covariances.detach()),
        "select_n_components": select_n_components(x, [2, 3])[0],
    }
    loaded = GaussianMixture(3, 3)
    loaded.load_state_dict(fitted.state_dict())
    ways["load_state_dict"] = loaded
    zero_iter = GaussianMixture(3, 3).fit(x, max_iter=0)
    ways["fit(max_iter=0)"] = zero_iter
    for name, g in ways.items():
        assert g.is_fitted, name
        assert torch.isfinite(g.log_prob(x)).all(), name
        assert g.sample(3).shape == (3, 3), name
        assert g.condition([0], [1, 2])(x[:2, :1]).mean.shape == (2, 2), name
    # the loaded model computes the fitted one's densities
    assert torch.equal(loaded.log_prob(x), fitted.log_prob(x))


# ------------------------------------------------------------------------------------------
# scikit-learn / gmr: singular covariances without regularisation
# ------------------------------------------------------------------------------------------


def test_singular_covariance_with_reg_covar_zero_names_the_fix():
    """Collinear data and reg_covar=0: scikit-learn raises ValueError ('... increase
    reg_covar'); gmr would use pseudo-inverses. We raise a ValueError that names reg_covar=0
    and says to set it > 0."""
    rng = np.random.default_rng(4)
    t = rng.normal(size=(200, 1))
    x = np.hstack([t, 2.0 * t, -t])  # rank 1 in 3-D
    with pytest.raises(ValueError, match="reg_covar"):
        SkGaussianMixture(2, reg_covar=0, random_state=0).fit(x)
    for init in ("kmeans++", "kmeans", "random"):
        with pytest.raises(ValueError, match=r"reg_covar=0: set reg_covar > 0"):
            GaussianMixture(2, 3, reg_covar=0.0).fit(t64(x), init=init)
    with pytest.raises(ValueError, match=r"reg_covar=0: set reg_covar > 0"):
        select_n_components(t64(x), [1, 2], reg_covar=0.0)
    # with the default reg_covar the same data fits
    assert torch.isfinite(GaussianMixture(2, 3).fit(t64(x)).log_prob(t64(x))).all()
    # from_parameters with a singular covariance says what to add
    cov = np.repeat(np.cov(x.T)[None], 2, 0)
    with pytest.raises(ValueError, match=r"not positive definite.*reg_covar"):
        GaussianMixture.from_parameters(t64([0.5, 0.5]), t64(x[:2]), t64(cov))


# ------------------------------------------------------------------------------------------
# gmr: one query as a flat array
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("in_idx,out_idx", [([0], [1, 2]), ([0, 2], [1])])
def test_gmr_accepts_one_flat_query_like_gmr(in_idx, out_idx):
    rng = np.random.default_rng(5)
    x = blobs(5)
    g = GaussianMixture(3, 3).fit(t64(x))
    w, m, c = (t.detach().numpy() for t in (g.weights, g.means, g.covariances))
    peer = GMM(n_components=3, priors=w, means=m, covariances=c)
    query = rng.normal(size=len(in_idx)) * 3.0
    cond = peer.condition(np.array(in_idx), query)  # gmr: one sample as a flat array
    order = np.argsort(out_idx)  # gmr orders the outputs ascending
    regression = g.condition(in_idx, out_idx)
    for q in (t64(query), query, query.tolist()):
        for grad in (False, True):
            with torch.set_grad_enabled(grad):
                res = regression(q)
            assert res.weights.shape == (3,) and res.mean.shape == (len(out_idx),)
            assert res.covariance.shape == (len(out_idx), len(out_idx))
            np.testing.assert_allclose(res.weights.detach(), cond.priors, rtol=1e-9)
            np.testing.assert_allclose(res.means.detach()[:, order], cond.means, rtol=1e-9)
            np.testing.assert_allclose(res.mean.detach()[order],
                                       peer.predict(np.array(in_idx), query[None])[0],
                                       rtol=1e-9)
    mean, cov = g.regress(t64(query), in_idx, out_idx)
    assert mean.shape == (len(out_idx),) and cov.shape == (len(out_idx), len(out_idx))
    batched = regression(t64(query[None]))
    assert torch.allclose(mean, batched.mean[0], rtol=1e-12)
    assert torch.allclose(cov, batched.covariance[0], rtol=1e-12)
    with pytest.raises(ValueError, match=r"x_in must have shape"):
        regression(t64(np.zeros(len(in_idx) + 1)))


def test_gradient_fit_from_params_needs_parameters():
    with pytest.raises(NotFittedError, match=r"fit_gradient\(init='params'\)"):
        GaussianMixture(2, 3).fit_gradient(t64(blobs()), steps=2, lr=0.01, init="params")
