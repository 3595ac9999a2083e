"""Tests of torchmosaic.gmm against scipy, scikit-learn and gmr (never against itself)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from gmr import GMM
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture as SkGaussianMixture

from torchmosaic.gmm import (
    GaussianMixture,
    GaussianMixtureRegression,
    autocorrelation_time,
    effective_sample_size,
    mixture_log_prob,
    select_n_components,
)
from torchmosaic.gmm.em import _EMState, _run_em

# small tensors: one intra-op thread (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("one_thread")

# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def sample_np(rng, weights, means, covs, n):
    labels = rng.choice(len(weights), size=n, p=weights)
    z = rng.normal(size=(n, means.shape[1], 1))
    return means[labels] + (np.linalg.cholesky(covs)[labels] @ z)[..., 0]


def scipy_log_prob(x, weights, means, covs):
    comps = np.stack([multivariate_normal(means[k], covs[k]).logpdf(x)
                      for k in range(len(weights))], -1)
    comps = comps.reshape(*np.shape(x)[:-1], len(weights))
    return np.logaddexp.reduce(comps + np.log(weights), axis=-1)


def rel_err(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def t64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


def sklearn_from(weights, means, covs, **kwargs) -> SkGaussianMixture:
    return SkGaussianMixture(len(weights), covariance_type="full", weights_init=weights,
                             means_init=means, precisions_init=np.linalg.inv(covs), **kwargs)


@pytest.fixture(scope="module")
def blobs(random_gmm):
    """600 points from a well separated 4-component mixture in 3-D, plus an initial guess."""
    rng = np.random.default_rng(0)
    w, m, c = random_gmm(4, 3, rng, spread=4.0)
    x = sample_np(rng, w, m, c, 600)
    init_means = x[rng.choice(len(x), 4, replace=False)]
    init_covs = np.repeat(np.cov(x.T)[None] * 0.3, 4, 0)
    init_weights = np.full(4, 0.25)
    return x, (w, m, c), (init_weights, init_means, init_covs)


# ------------------------------------------------------------------------------------------
# densities
# ------------------------------------------------------------------------------------------


def test_log_prob_matches_scipy(random_gmm):
    rng = np.random.default_rng(1)
    w, m, c = random_gmm(5, 3, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    x = rng.normal(scale=6.0, size=(7, 11, 3))  # batch dims and far-away points
    ours = g.log_prob(t64(x)).detach().numpy()
    assert ours.shape == (7, 11)
    np.testing.assert_allclose(ours, scipy_log_prob(x, w, m, c), rtol=1e-10, atol=1e-10)
    # component log-densities and the stored parameters themselves
    comp = g.component_log_prob(t64(x[0])).detach().numpy()
    np.testing.assert_allclose(comp[:, 2], multivariate_normal(m[2], c[2]).logpdf(x[0]),
                               rtol=1e-10)
    np.testing.assert_allclose(g.weights.detach().numpy(), w, rtol=1e-12)
    np.testing.assert_allclose(g.covariances.detach().numpy(), c, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose((g.scale_tril @ g.scale_tril.mT).detach().numpy(), c,
                               rtol=1e-12, atol=1e-14)


def test_log_prob_float32_and_device_follow_parameters(random_gmm):
    rng = np.random.default_rng(2)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c)).to(torch.float32)
    x = rng.normal(size=(50, 2))
    out = g.log_prob(torch.as_tensor(x, dtype=torch.float32))
    assert out.dtype == torch.float32
    np.testing.assert_allclose(out.detach().numpy(), scipy_log_prob(x, w, m, c), rtol=1e-4)
    # float64 input is moved to the module's dtype
    assert g.log_prob(t64(x)).dtype == torch.float32


def test_density_integrates_to_one_on_a_grid(random_gmm):
    rng = np.random.default_rng(3)
    w, m, c = random_gmm(3, 2, rng, spread=1.5)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    lim, n = 12.0, 801
    axis = torch.linspace(-lim, lim, n, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1)  # (n, n, 2)
    density = g.log_prob(grid).exp()
    step = (2 * lim / (n - 1)) ** 2
    density = density.detach()
    total = float(torch.trapezoid(torch.trapezoid(density, axis), axis))
    assert abs(total - 1.0) < 1e-6
    assert abs(float(density.sum()) * step - 1.0) < 1e-3


def test_bic_aic_match_sklearn_formula(blobs):
    x, _, (w0, m0, c0) = blobs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = sklearn_from(w0, m0, c0, max_iter=5, tol=0.0).fit(x)
    g = GaussianMixture.from_parameters(t64(sk.weights_), t64(sk.means_), t64(sk.covariances_))
    assert g.n_parameters() == sk._n_parameters() == (4 - 1) + 4 * 3 + 4 * 3 * 4 // 2
    assert g.bic(t64(x)) == pytest.approx(sk.bic(x), rel=1e-10)
    assert g.aic(t64(x)) == pytest.approx(sk.aic(x), rel=1e-10)
    assert g.score(t64(x)) == pytest.approx(sk.score(x), rel=1e-10)


# ------------------------------------------------------------------------------------------
# EM against scikit-learn
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_iter", [1, 7, 60])
def test_em_equals_sklearn_from_identical_parameters(blobs, n_iter):
    x, _, (w0, m0, c0) = blobs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = sklearn_from(w0, m0, c0, max_iter=n_iter, tol=0.0).fit(x)
    g = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0))
    with pytest.warns(ConvergenceWarning, match=f"stopped at max_iter={n_iter}"):
        g.fit(t64(x), init="params", max_iter=n_iter, tol=0.0)   # as scikit-learn's warns
    assert rel_err(g.weights.detach(), sk.weights_) < 1e-8
    assert rel_err(g.means.detach(), sk.means_) < 1e-8
    assert rel_err(g.covariances.detach(), sk.covariances_) < 1e-8
    assert g.lower_bound_ == pytest.approx(sk.lower_bound_, rel=1e-10)
    np.testing.assert_allclose(g.lower_bounds_, sk.lower_bounds_, rtol=1e-10)
    assert g.n_iter_ == sk.n_iter_ == n_iter
    assert not g.converged_ and not sk.converged_
    np.testing.assert_allclose(g.log_prob(t64(x)).detach().numpy(), sk.score_samples(x),
                               rtol=1e-8)


def test_em_convergence_semantics_match_sklearn(blobs):
    x, _, (w0, m0, c0) = blobs
    sk = sklearn_from(w0, m0, c0, max_iter=500, tol=1e-3).fit(x)
    g = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0))
    g.fit(t64(x), init="params", max_iter=500, tol=1e-3)
    assert sk.converged_ and g.converged_
    assert g.n_iter_ == sk.n_iter_
    assert g.lower_bound_ == pytest.approx(sk.lower_bound_, rel=1e-10)
    assert rel_err(g.covariances.detach(), sk.covariances_) < 1e-8


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # tol=0
def test_em_reg_covar_and_float32(blobs):
    x, _, (w0, m0, c0) = blobs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = sklearn_from(w0, m0, c0, max_iter=10, tol=0.0, reg_covar=0.05).fit(x)
    g = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0), reg_covar=0.05)
    g.fit(t64(x), init="params", max_iter=10, tol=0.0)
    assert rel_err(g.covariances.detach(), sk.covariances_) < 1e-8
    g32 = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0), reg_covar=0.05)
    g32 = g32.to(torch.float32)
    g32.fit(torch.as_tensor(x, dtype=torch.float32), init="params", max_iter=10, tol=0.0)
    assert g32.raw_means.dtype == torch.float32
    assert rel_err(g32.covariances.detach(), sk.covariances_) < 1e-3


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # tol=0
def test_sample_weight_equals_repeated_rows_in_sklearn(blobs):
    x, _, (w0, m0, c0) = blobs
    counts = np.random.default_rng(4).integers(1, 4, size=len(x))
    repeated = np.repeat(x, counts, axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = sklearn_from(w0, m0, c0, max_iter=8, tol=0.0).fit(repeated)
    g = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0))
    g.fit(t64(x), init="params", max_iter=8, tol=0.0, sample_weight=t64(counts))
    assert rel_err(g.means.detach(), sk.means_) < 1e-8
    assert rel_err(g.covariances.detach(), sk.covariances_) < 1e-8
    assert g.lower_bound_ == pytest.approx(sk.lower_bound_, rel=1e-10)


def test_padded_batched_em_equals_sklearn(blobs):
    """Two models of different size in one padded EM batch, each equal to scikit-learn."""
    x, _, (w0, m0, c0) = blobs
    center = x.mean(0)
    xc = t64(x - center)
    pad_m = np.concatenate([m0[:2], np.zeros((2, 3))])
    pad_c = np.concatenate([c0[:2], np.repeat(np.eye(3)[None], 2, 0)])
    log_w = torch.stack([t64(np.log(w0)),
                         t64(np.log([0.5, 0.5, 1.0, 1.0]))]).clone()
    log_w[1, 2:] = -math.inf
    state = _EMState(log_w, torch.stack([t64(m0 - center), t64(pad_m - center)]),
                     torch.stack([t64(c0), t64(pad_c)]),
                     torch.tensor([[True] * 4, [True, True, False, False]]))
    out = _run_em(xc, state, reg_covar=1e-6, max_iter=300, tol=1e-4, sample_weight=None)
    for b, k in enumerate([4, 2]):
        sk = sklearn_from(np.full(k, 1.0 / k) if b else w0, m0[:k], c0[:k], max_iter=300,
                          tol=1e-4).fit(x)
        assert int(out["n_iter"][b]) == sk.n_iter_
        assert bool(out["converged"][b]) == sk.converged_
        assert rel_err(out["means"][b, :k] + t64(center), sk.means_) < 1e-8
        assert rel_err(out["covariances"][b, :k], sk.covariances_) < 1e-8
        assert rel_err(out["log_weights"][b, :k].exp(), sk.weights_) < 1e-8


@pytest.mark.parametrize("init", ["kmeans++", "kmeans", "random"])
def test_fit_from_scratch_finds_a_good_optimum(blobs, init):
    x, (w, m, c), _ = blobs
    g = GaussianMixture(4, 3).fit(t64(x), init=init, n_init=3, seed=0, max_iter=300)
    sk = SkGaussianMixture(4, n_init=3, random_state=0, max_iter=300).fit(x)
    assert g.converged_
    assert g.lower_bound_ >= sk.lower_bound_ - 1e-3 * abs(sk.lower_bound_)
    # the components found are the true ones (matched by nearest mean)
    found = g.means.detach().numpy()
    dist = np.linalg.norm(found[:, None] - m[None], axis=-1)
    assert np.all(dist.min(0) < 0.5)


def test_fit_gradient_within_one_percent_of_em(random_gmm):
    rng = np.random.default_rng(5)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    x = t64(sample_np(rng, w, m, c, 1500))
    em = GaussianMixture(3, 2).fit(x, seed=1)
    gd = GaussianMixture(3, 2).fit_gradient(x, steps=200, lr=0.05, seed=1)
    ll_em, ll_gd = em.score(x), gd.score(x)
    assert ll_gd >= ll_em - 0.01 * abs(ll_em)
    # mini-batches also train, and the parameters keep their constraints
    mb = GaussianMixture(3, 2).fit_gradient(x, steps=150, lr=0.05, batch_size=256, seed=2)
    assert mb.score(x) >= ll_em - 0.05 * abs(ll_em)
    assert torch.allclose(mb.weights.sum(), torch.tensor(1.0, dtype=torch.float64))


# ------------------------------------------------------------------------------------------
# regression against gmr
# ------------------------------------------------------------------------------------------


def gmr_reference(w, m, c, in_idx, x):
    """gmr's conditional mixture for each row of x: priors, means, covariances, mean, cov."""
    peer = GMM(n_components=len(w), priors=w, means=m, covariances=c)
    out = []
    for row in x:
        cond = peer.condition(in_idx, row)
        mvn = cond.to_mvn()
        out.append((cond.priors, cond.means, cond.covariances, mvn.mean, mvn.covariance))
    return peer, out


@pytest.mark.parametrize("in_idx,out_idx", [([0, 1, 2], [3]), ([2, 0], [1, 3]), ([3], [0, 1, 2])])
def test_gmr_equals_gmr_package(random_gmm, in_idx, out_idx):
    rng = np.random.default_rng(6)
    w, m, c = random_gmm(6, 4, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    x = rng.normal(scale=3.0, size=(9, len(in_idx)))
    peer, ref = gmr_reference(w, m, c, in_idx, x)
    # gmr orders the outputs ascending; compare in that order
    order = np.argsort(out_idx)
    regression = g.condition(in_idx, out_idx)
    for mode in ("total", "paper"):
        res = g.condition(in_idx, out_idx, covariance=mode)(t64(x))
        assert res.weights.shape == (9, 6) and res.means.shape == (9, 6, len(out_idx))
        for i, (priors, means, covs, mean, cov) in enumerate(ref):
            assert rel_err(res.weights[i].detach(), priors) < 1e-8
            assert rel_err(res.means[i][:, order].detach(), means) < 1e-8
            assert rel_err(res.covariances[:, order][:, :, order].detach(), covs) < 1e-8
            assert rel_err(res.mean[i][order].detach(), mean) < 1e-8
            if mode == "total":
                expected = cov
            else:  # eq. 11 from gmr's conditional components
                expected = np.einsum("k,kij->ij", priors ** 2, covs)
            assert rel_err(res.covariance[i][order][:, order].detach(), expected) < 1e-8
    # gmr's batched predict gives the same means, and so does `regress`
    mean, cov = g.regress(t64(x), in_idx, out_idx)
    assert rel_err(mean[:, order].detach(), peer.predict(np.asarray(in_idx), x)) < 1e-8
    assert cov.shape == (9, len(out_idx), len(out_idx))
    # the single-query fast path (no graph, CPU) gives the same numbers as gmr
    with torch.no_grad():
        for i in range(3):
            one = regression(t64(x[i:i + 1]))
            assert one.weights.shape == (1, 6) and one.covariance.shape[0] == 1
            assert rel_err(one.weights[0], ref[i][0]) < 1e-8
            assert rel_err(one.mean[0][order], ref[i][3]) < 1e-8
            assert rel_err(one.covariance[0][order][:, order], ref[i][4]) < 1e-8


def test_gmr_far_narrow_components_and_cache_refresh(random_gmm):
    """Components far from the mean input relative to their width use the exact path; the
    precomputed terms follow in-place changes of the parent's parameters."""
    rng = np.random.default_rng(7)
    w, m, c = random_gmm(4, 3, rng, spread=3.0)
    m[0] = [400.0, -300.0, 5.0]
    c[0] = np.diag([1e-4, 2e-4, 1e-3])
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    regression = g.condition([0, 1], [2])
    x = np.concatenate([m[:1, :2] + rng.normal(scale=0.01, size=(3, 2)),
                        rng.normal(size=(3, 2))])
    _, ref = gmr_reference(w, m, c, [0, 1], x)
    with torch.no_grad():
        res = regression(t64(x))
        single = regression(t64(x[:1]))
    for i in range(len(x)):
        assert rel_err(res.weights[i], ref[i][0]) < 1e-8
        assert rel_err(res.mean[i], ref[i][3]) < 1e-8
    assert rel_err(single.mean[0], ref[0][3]) < 1e-8
    # change the parent in place: the cached terms must be rebuilt
    with torch.no_grad():
        g.raw_means[1] += 1.0
    m2 = m.copy()
    m2[1] += 1.0
    _, ref2 = gmr_reference(w, m2, c, [0, 1], x)
    with torch.no_grad():
        res2 = regression(t64(x))
        single2 = regression(t64(x[3:4]))
    assert rel_err(res2.mean[3], ref2[3][3]) < 1e-8
    assert rel_err(single2.mean[0], ref2[3][3]) < 1e-8


def test_gmr_forward_hooks_still_run(random_gmm):
    rng = np.random.default_rng(16)
    w, m, c = random_gmm(2, 2, rng, spread=3.0)
    regression = GaussianMixture.from_parameters(t64(w), t64(m), t64(c)).condition([0], [1])
    seen = []
    handle = regression.register_forward_hook(lambda mod, args, out: seen.append(out.mean))
    with torch.no_grad():
        out = regression(t64([[0.3]]))
    handle.remove()
    assert len(seen) == 1 and torch.equal(seen[0], out.mean)
    with torch.no_grad():
        regression(t64([[0.3]]))
    assert len(seen) == 1


def test_gmr_is_a_module_that_moves_with_its_parent(random_gmm):
    rng = np.random.default_rng(8)
    w, m, c = random_gmm(3, 3, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    regression = g.condition([0], [1, 2])
    assert isinstance(regression, GaussianMixtureRegression)
    x = rng.normal(size=(4, 1))
    ref = regression(t64(x)).mean.detach().numpy()
    regression.to(torch.float32)
    assert g.raw_means.dtype == torch.float32
    out = regression(torch.as_tensor(x, dtype=torch.float32))
    assert out.mean.dtype == torch.float32
    np.testing.assert_allclose(out.mean.detach().numpy(), ref, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------


def test_gradcheck_log_prob(random_gmm):
    rng = np.random.default_rng(9)
    w, m, c = random_gmm(3, 2, rng, spread=1.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    x = t64(rng.normal(size=(5, 2))).requires_grad_()

    def f(x, logits, means, raw_tril):
        with torch.no_grad():
            g.raw_logits.copy_(logits)
            g.raw_means.copy_(means)
            g.raw_scale_tril.copy_(raw_tril)
        chol = torch.tril(raw_tril, -1) + torch.diag_embed(
            raw_tril.diagonal(dim1=-2, dim2=-1).exp())
        return mixture_log_prob(x, torch.log_softmax(logits, -1), means, chol)

    params = [p.detach().clone().requires_grad_() for p in
              (g.raw_logits, g.raw_means, g.raw_scale_tril)]
    assert torch.autograd.gradcheck(f, (x, *params))
    # the module's own parameters receive gradients
    g.log_prob(x.detach()).sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in g.parameters())
    assert torch.autograd.gradcheck(lambda x: g.log_prob(x), (x,))


def test_gradcheck_gmr_mean_in_query_and_parent(random_gmm):
    rng = np.random.default_rng(10)
    w, m, c = random_gmm(3, 3, rng, spread=1.0)
    base = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    regression = base.condition([0, 2], [1])
    x = t64(rng.normal(size=(4, 2))).requires_grad_()
    raw = [p.detach().clone().requires_grad_() for p in
           (base.raw_logits, base.raw_means, base.raw_scale_tril)]

    def mean_and_cov(x, logits, means, tril):
        params = {"gmm.raw_logits": logits, "gmm.raw_means": means, "gmm.raw_scale_tril": tril}
        out = torch.func.functional_call(regression, params, (x,))
        return out.mean, out.covariance

    assert torch.autograd.gradcheck(mean_and_cov, (x, *raw))
    # through the module itself: grads reach the parent's parameters and the query
    out = regression(x)
    (out.mean.sum() + out.covariance.sum()).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in base.parameters())


# ------------------------------------------------------------------------------------------
# property test
# ------------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(k=st.integers(1, 4), d=st.integers(2, 4), seed=st.integers(0, 2**31 - 1),
       scale=st.floats(0.1, 10.0))
def test_property_random_valid_gmms(random_gmm, k, d, seed, scale):
    rng = np.random.default_rng(seed)
    w, m, c = random_gmm(k, d, rng, spread=scale)
    c = c * scale
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    x = rng.normal(scale=2 * scale, size=(6, d))
    np.testing.assert_allclose(g.log_prob(t64(x)).detach().numpy(),
                               scipy_log_prob(x, w, m, c), rtol=1e-9, atol=1e-9)
    n_in = int(rng.integers(1, d))
    perm = rng.permutation(d)
    in_idx, out_idx = sorted(perm[:n_in].tolist()), sorted(perm[n_in:].tolist())
    _, ref = gmr_reference(w, m, c, in_idx, x[:, in_idx])
    with torch.no_grad():
        res = g.condition(in_idx, out_idx)(t64(x[:, in_idx]))
        one = g.condition(in_idx, out_idx)(t64(x[:1, in_idx]))
    for i in range(len(x)):
        np.testing.assert_allclose(res.weights[i].numpy(), ref[i][0], rtol=1e-7, atol=1e-12)
        assert rel_err(res.mean[i], ref[i][3]) < 1e-8
        assert rel_err(res.covariance[i], ref[i][4]) < 1e-8
    assert rel_err(one.mean[0], ref[0][3]) < 1e-8
    draws = g.sample(5, generator=torch.Generator().manual_seed(seed % 1000))
    assert draws.shape == (5, d) and torch.isfinite(draws).all()


def test_sample_moments(random_gmm):
    rng = np.random.default_rng(11)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    draws = g.sample(200_000, generator=torch.Generator().manual_seed(0)).numpy()
    mean = w @ m
    cov = np.einsum("k,kij->ij", w, c + m[:, :, None] * m[:, None, :]) - np.outer(mean, mean)
    np.testing.assert_allclose(draws.mean(0), mean, atol=0.03)
    np.testing.assert_allclose(np.cov(draws.T), cov, rtol=0.03, atol=0.05)


# ------------------------------------------------------------------------------------------
# model selection
# ------------------------------------------------------------------------------------------


def test_select_n_components_finds_the_true_number():
    rng = np.random.default_rng(15)
    means = np.array([[6.0, 0, 0], [-6, 0, 0], [0, 6, 0], [0, 0, 6]])
    a = rng.normal(size=(4, 3, 3)) * 0.4
    covs = a @ a.transpose(0, 2, 1) + 0.2 * np.eye(3)
    x = sample_np(rng, np.full(4, 0.25), means, covs, 800)
    best, scores = select_n_components(t64(x), range(1, 8), init="kmeans", seed=0)
    assert set(scores) == set(range(1, 8))
    assert best.n_components == 4 == min(scores, key=scores.get)
    # the scores are the BIC of the returned model: -2 sum log p + p log N with scipy's logpdf
    w, m, c = (best.weights.detach().numpy(), best.means.detach().numpy(),
               best.covariances.detach().numpy())
    ll = scipy_log_prob(x, w, m, c).sum()
    assert scores[4] == pytest.approx(-2 * ll + best.n_parameters() * math.log(len(x)),
                                      rel=1e-10)
    # each candidate's BIC is no worse than scikit-learn's fit of the same K with as many
    # starts (up to 0.5%); with one start each, K=3 (two of the four clusters merged: several
    # local optima) lands on either side depending on the start
    _, scores5 = select_n_components(t64(x), range(1, 8), init="kmeans", seed=0, n_init=5)
    for k in (1, 3, 4, 6):
        sk = SkGaussianMixture(k, random_state=0, n_init=5).fit(x)
        assert scores5[k] <= sk.bic(x) + 5e-3 * abs(sk.bic(x))
    # one at a time (not batched), AIC, and n_init > 1 work too
    best_aic, aic = select_n_components(t64(x), [3, 4, 5], criterion="aic", batched=False,
                                        n_init=2)
    assert min(aic, key=aic.get) == best_aic.n_components
    assert aic[4] < aic[3]
    assert aic[4] == pytest.approx(best_aic.aic(t64(x)) if best_aic.n_components == 4
                                   else aic[4], rel=1e-10)


def _autocorrelated_segments(seed: int, *, phi: float = 0.99, n_segments: int = 36,
                             length: int = 400):
    """Segments of a stationary AR(1) process inside one component each of a known 3-component
    mixture: the rows' marginal is exactly the mixture, but ``length`` rows of one segment
    carry only about ``length (1 - phi) / (1 + phi)`` independent samples."""
    rng = np.random.default_rng(seed)
    means = np.array([[0.0, 0.0], [6.0, 1.0], [2.0, 6.0]])
    covs = np.array([[[1.0, 0.5], [0.5, 1.0]], [[1.0, -0.3], [-0.3, 0.6]],
                     [[0.5, 0.0], [0.0, 1.5]]])
    chol = np.linalg.cholesky(covs)
    rows, segment, fold = [], [], []
    for s in range(n_segments):
        c = s % 3
        x = np.empty((length, 2))
        x[0] = means[c] + chol[c] @ rng.normal(size=2)
        innovations = rng.normal(size=(length, 2)) @ chol[c].T * math.sqrt(1 - phi ** 2)
        for t in range(1, length):
            x[t] = means[c] + phi * (x[t - 1] - means[c]) + innovations[t]
        rows.append(x)
        segment += [s] * length
        fold += [(s // 3) % 3] * length  # 3 "repetitions", each holding every component
    return t64(np.concatenate(rows)), np.array(segment), np.array(fold)


def test_autocorrelation_time_matches_ar1_theory():
    # AR(1): tau = (1 + phi) / (1 - phi). On 100,000 samples the estimate's standard error
    # is about sqrt(2 (2M + 1) / N) ~ 6 % of tau at phi = 0.9 (M ~ 5 tau), so 20 % is ~3 sigma
    from scipy.signal import lfilter

    rng = np.random.default_rng(3)
    for phi in (0.0, 0.5, 0.9):
        x = lfilter([1.0], [1.0, -phi], rng.normal(size=(100000, 2)), axis=0)
        tau = autocorrelation_time(t64(x)).numpy()
        np.testing.assert_allclose(tau, (1 + phi) / (1 - phi), rtol=0.2)
    assert float(autocorrelation_time(t64(np.ones(50)))) == 1.0
    # effective sample size: sum of T / tau over the segments, T / tau for one series
    x, segment, _ = _autocorrelated_segments(0, n_segments=6, length=300)
    n_eff = effective_sample_size(x, segment)
    by_hand = sum(300 / float(autocorrelation_time(x[segment == s]).max()) for s in range(6))
    assert n_eff == pytest.approx(by_hand)
    assert 6 <= n_eff < 0.2 * len(x)


@pytest.mark.parametrize("seed", [0, 1])
def test_selection_on_autocorrelated_trajectories(seed):
    x, segment, fold = _autocorrelated_segments(seed)
    chosen = {}
    for criterion in ("bic", "bic_effective", "heldout"):
        best, scores = select_n_components(x, range(1, 11), criterion=criterion,
                                           groups=segment, folds=fold, seed=0)
        assert best.n_components == min(scores, key=scores.get)
        chosen[criterion] = best.n_components
    # plain BIC counts 14,400 rows as independent and overshoots the true 3 ...
    assert chosen["bic"] > 3
    # ... the effective sample size and the held-out segments recover it
    assert chosen["bic_effective"] == 3
    assert chosen["heldout"] == 3
    # heldout's score is -2 x the held-out log-likelihood: check it for K=1, whose fit on a
    # fold's training rows is their mean and (biased) covariance, by scipy
    from scipy.stats import multivariate_normal

    _, scores = select_n_components(x, [1, 2], criterion="heldout", folds=fold, reg_covar=1e-6)
    xn, expected = x.numpy(), 0.0
    for v in np.unique(fold):
        train, test = xn[fold != v], xn[fold == v]
        cov = np.cov(train.T, bias=True) + 1e-6 * np.eye(2)
        expected += -2 * multivariate_normal(train.mean(0), cov).logpdf(test).sum()
    assert scores[1] == pytest.approx(expected, rel=1e-9)
    # the returned model is refitted on all rows: for K=1, the overall mean
    best1, _ = select_n_components(x, [1], criterion="heldout", folds=fold)
    np.testing.assert_allclose(best1.means.detach().numpy()[0], xn.mean(0), atol=1e-9)


def test_grouped_folds_are_group_kfolds():
    from sklearn.model_selection import GroupKFold

    from torchmosaic.gmm.selection import grouped_folds

    rng = np.random.default_rng(4)
    # 23 segments of 20-80 rows (ties included), in shuffled order
    groups = rng.permutation(np.repeat(np.arange(23), rng.integers(20, 81, size=23)))
    folds = grouped_folds(groups).numpy()
    assert sorted(set(folds.tolist())) == list(range(5))          # the default: 5 folds
    for g in np.unique(groups):                                   # every segment whole
        assert len(set(folds[groups == g].tolist())) == 1
    import sklearn
    from packaging.version import Version

    splits = list(GroupKFold(5).split(np.zeros(len(groups)), groups=groups))
    # scikit-learn's greedy balance: the same fold sizes in every release admitted
    assert sorted(np.bincount(folds)) == sorted(len(test) for _, test in splits)
    if Version(sklearn.__version__) >= Version("1.9"):  # 1.7 numbers tied folds otherwise
        for f, (_, test) in enumerate(splits):                    # scikit-learn's test sets
            np.testing.assert_array_equal(np.flatnonzero(folds == f), test)
    # fewer segments than folds: one fold per segment; n_folds sets the number
    few = np.repeat([7, 3, 9], [30, 50, 40])
    few_folds = grouped_folds(few).numpy()
    assert sorted({(g, f) for g, f in zip(few.tolist(), few_folds.tolist())}) == \
        [(3, 0), (7, 2), (9, 1)]                                   # largest first, as sklearn
    assert len(set(grouped_folds(groups, n_folds=3).tolist())) == 3
    with pytest.raises(ValueError, match="n_folds"):
        grouped_folds(groups, n_folds=1)


def test_heldout_with_groups_scores_five_grouped_folds():
    # groups and no folds: the held-out score is that of GroupKFold(5) splits (K=1 by scipy:
    # its fit on the training rows is their mean and biased covariance), not leave-one-out
    from sklearn.model_selection import GroupKFold

    x, segment, _ = _autocorrelated_segments(2, n_segments=12, length=60)
    _, scores = select_n_components(x, [1], criterion="heldout", groups=segment,
                                    reg_covar=1e-6)
    xn, expected = x.numpy(), 0.0
    for train, test in GroupKFold(5).split(xn, groups=segment):
        cov = np.cov(xn[train].T, bias=True) + 1e-6 * np.eye(2)
        expected += -2 * multivariate_normal(xn[train].mean(0), cov).logpdf(xn[test]).sum()
    assert scores[1] == pytest.approx(expected, rel=1e-9)
    # folds= still overrides, and n_folds changes the split
    _, by_fold = select_n_components(x, [1], criterion="heldout", groups=segment,
                                     folds=segment % 2)
    _, three = select_n_components(x, [1], criterion="heldout", groups=segment, n_folds=3)
    assert by_fold[1] != pytest.approx(scores[1]) and three[1] != pytest.approx(scores[1])


@pytest.mark.parametrize("criterion", ["bic", pytest.param("heldout", marks=pytest.mark.slow)])
def test_early_stopping_picks_the_full_sweeps_k_with_fewer_fits(criterion):
    # a clear case: 4 well separated clusters in 3-D, 16 segments of 100 rows
    rng = np.random.default_rng(15)
    means = np.array([[6.0, 0, 0], [-6, 0, 0], [0, 6, 0], [0, 0, 6]])
    a = rng.normal(size=(4, 3, 3)) * 0.4
    covs = a @ a.transpose(0, 2, 1) + 0.2 * np.eye(3)
    x = sample_np(rng, np.full(4, 0.25), means, covs, 1600)
    segment = np.repeat(np.arange(16), 100)
    options = {"criterion": criterion, "groups": segment, "init": "kmeans", "seed": 0}
    full_model, full = select_n_components(t64(x), range(1, 13), patience=None, **options)
    early_model, early = select_n_components(t64(x), range(1, 13), patience=2, **options)
    assert early_model.n_components == full_model.n_components == 4
    assert set(early) < set(full) and max(early) < 12            # it stopped early ...
    assert all(early[k] == pytest.approx(full[k], rel=1e-9) for k in early)  # same fits
    # ... after 2 candidates past the best (in chunks of 2: 4 is best after 3..4, worse 5, 6)
    assert max(early) == 6
    # scikit-learn picks the same K: lowest BIC, or held-out log-likelihood over the
    # same GroupKFold(5) splits (GridSearchCV's scoring with GaussianMixture.score)
    from sklearn.model_selection import GridSearchCV, GroupKFold

    if criterion == "bic":
        sk = {k: SkGaussianMixture(k, random_state=0).fit(x).bic(x) for k in range(1, 13)}
        assert min(sk, key=sk.get) == 4
    else:
        search = GridSearchCV(SkGaussianMixture(random_state=0),
                              {"n_components": list(range(1, 13))}, cv=GroupKFold(5))
        search.fit(x, groups=segment)
        assert search.best_params_["n_components"] == 4


def test_sweep_candidates_start_as_lone_fits(random_gmm):
    # each candidate's fit is that of GaussianMixture(K).fit with the same seed, whichever
    # candidates share its batch or chunk
    rng = np.random.default_rng(8)
    x = t64(sample_np(rng, *random_gmm(3, 2, rng, spread=3.0), 600))
    _, scores = select_n_components(x, [2, 3, 5], patience=None, seed=3)
    for k in (2, 3, 5):
        alone = GaussianMixture(k, 2, dtype=torch.float64).fit(x, seed=3, max_iter=200)
        assert scores[k] == pytest.approx(float(alone.bic(x)), rel=1e-9)


def test_small_em_runs_on_one_thread_and_restores_the_count(random_gmm, monkeypatch):
    # a module-sized problem runs on one thread; the caller's thread count comes back, and
    # the fit is scikit-learn's (same start, same iterations) either way
    from torchmosaic.gmm import em

    rng = np.random.default_rng(2)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    x = sample_np(rng, w, m, c, 500)
    seen = []
    real = em._em_iteration
    monkeypatch.setattr(em, "_em_iteration",
                        lambda *a, **k: seen.append(torch.get_num_threads()) or real(*a, **k))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c)).fit(
            t64(x), init="params", max_iter=30, tol=0.0)
        assert torch.get_num_threads() == 2 and set(seen) == {1}
    finally:
        torch.set_num_threads(before)
    sk = SkGaussianMixture(3, tol=0.0, max_iter=30, weights_init=w, means_init=m,
                           precisions_init=np.linalg.inv(c)).fit(x)
    assert g.lower_bound_ == pytest.approx(sk.lower_bound_, rel=1e-9)


def test_selection_shows_progress(capsys):
    x, segment, _ = _autocorrelated_segments(0, n_segments=6, length=40)
    select_n_components(x, [1, 2], criterion="heldout", groups=segment, progress=True)
    assert "heldout: K x fold" in capsys.readouterr().err
    select_n_components(x, [1, 2], progress=True)
    assert "bic: K" in capsys.readouterr().err
    select_n_components(x, [1, 2])
    assert capsys.readouterr().err == ""


def test_selection_input_errors():
    x, segment, fold = _autocorrelated_segments(0, n_segments=3, length=50)
    with pytest.raises(ValueError, match=r"needs folds"):
        select_n_components(x, [1, 2], criterion="heldout")
    with pytest.raises(ValueError, match=r"at least 2 folds"):
        select_n_components(x, [1, 2], criterion="heldout", folds=np.zeros(len(x)))
    with pytest.raises(ValueError, match=r"groups has 3 entries"):
        select_n_components(x, [1, 2], criterion="bic_effective", groups=[0, 1, 2])
    with pytest.raises(ValueError, match=r"patience must be an integer >= 1"):
        select_n_components(x, [1, 2], patience=0)
    with pytest.raises(ValueError, match=r"n_folds must be an integer >= 2"):
        select_n_components(x, [1, 2], criterion="heldout", groups=segment, n_folds=1)


# ------------------------------------------------------------------------------------------
# state dict
# ------------------------------------------------------------------------------------------


def test_state_dict_round_trip_and_wrong_shape_message(random_gmm, tmp_path):
    rng = np.random.default_rng(12)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    g = GaussianMixture.from_parameters(t64(w), t64(m), t64(c))
    path = tmp_path / "gmm.pt"
    torch.save(g.state_dict(), path)
    h = GaussianMixture(3, 2)
    h.load_state_dict(torch.load(path, weights_only=True))
    x = t64(rng.normal(size=(5, 2)))
    assert torch.equal(h.log_prob(x), g.log_prob(x))
    wrong = GaussianMixture(4, 2)
    with pytest.raises(ValueError, match=r"raw_logits.*\(3,\).*\(4,\).*n_components"):
        wrong.load_state_dict(torch.load(path, weights_only=True))
    with pytest.raises(ValueError, match="n_features"):
        GaussianMixture(3, 5).load_state_dict(g.state_dict())


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------


def test_bad_input_messages(blobs):
    x, _, _ = blobs
    g = GaussianMixture(3, 3)
    bad = x.copy()
    bad[[5, 9, 40], 1] = np.nan
    bad[41, 0] = np.inf
    with pytest.raises(ValueError, match=r"NaN or inf in 4 row.*index \(5,\)"):
        g.fit(t64(bad))
    with pytest.raises(ValueError, match=r"NaN or inf"):
        g.log_prob(t64(bad))
    with pytest.raises(ValueError, match=r"2 samples.*n_components=3.*at least as many"):
        g.fit(t64(x[:2]))
    with pytest.raises(ValueError, match=r"last dimension.*must be 3"):
        g.fit(t64(x[:, :2]))
    with pytest.raises(ValueError, match=r"last dimension"):
        g.log_prob(t64(x[:, :2]))
    fitted = GaussianMixture(2, 3).fit(t64(x))
    with pytest.raises(ValueError, match=r"overlap in \[1\]"):
        fitted.condition([0, 1], [1, 2])
    with pytest.raises(ValueError, match=r"out of range.*0\.\.2"):
        fitted.condition([0, 3], [1])
    with pytest.raises(ValueError, match=r"out of range"):
        fitted.condition([-1], [1])
    with pytest.raises(ValueError, match=r"x_in must have shape"):
        fitted.condition([0, 1], [2])(t64(x[:4]))
    with pytest.raises(ValueError, match=r"NaN or inf"):
        fitted.condition([0, 1], [2])(t64([[np.nan, 0.0], [0.0, 0.0]]))
    with torch.no_grad(), pytest.raises(ValueError, match=r"NaN or inf"):
        fitted.condition([0, 1], [2])(t64([[np.inf, 0.0]]))
    with pytest.raises(ValueError, match=r"init="):
        GaussianMixture(2, 3).fit(t64(x), init="nope")
    with pytest.raises(ValueError, match=r"has none yet"):
        GaussianMixture(2, 3).fit(t64(x), init="params")
    with pytest.raises(ValueError, match=r"sample_weight must have shape"):
        GaussianMixture(2, 3).fit(t64(x), sample_weight=t64(np.ones(3)))
    with pytest.raises(ValueError, match=r"criterion"):
        select_n_components(t64(x), [1, 2], criterion="nope")


def test_from_parameters_validation(random_gmm):
    rng = np.random.default_rng(13)
    w, m, c = random_gmm(3, 2, rng, spread=3.0)
    with pytest.raises(ValueError, match=r"sum to 0\.9.*not 1.*normalise"):
        GaussianMixture.from_parameters(t64(w * 0.9), t64(m), t64(c))
    with pytest.raises(ValueError, match=r"positive"):
        GaussianMixture.from_parameters(t64([1.2, -0.2, 0.0]), t64(m), t64(c))
    not_pd = c.copy()
    not_pd[1] = np.array([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match=r"component\(s\) \[1\] are not positive definite"):
        GaussianMixture.from_parameters(t64(w), t64(m), t64(not_pd))
    asym = c.copy()
    asym[0, 0, 1] += 0.5
    with pytest.raises(ValueError, match=r"not symmetric"):
        GaussianMixture.from_parameters(t64(w), t64(m), t64(asym))
    with pytest.raises(ValueError, match=r"weights must have shape"):
        GaussianMixture.from_parameters(t64(w[:2] / w[:2].sum()), t64(m), t64(c))
    with pytest.raises(ValueError, match=r"covariances must have shape"):
        GaussianMixture.from_parameters(t64(w), t64(m), t64(c[:, :1, :1]))
    # numpy input is accepted and becomes float64
    g = GaussianMixture.from_parameters(w, m, c)
    assert g.raw_means.dtype == torch.float64


# ------------------------------------------------------------------------------------------
# degenerate and badly scaled data
# ------------------------------------------------------------------------------------------


def test_constant_column_and_identical_points_fit_without_nan():
    rng = np.random.default_rng(14)
    x = rng.normal(size=(300, 3))
    x[:, 1] = 2.5  # the stuck-cap phase: a feature that never moves
    g = GaussianMixture(3, 3).fit(t64(x))
    assert all(torch.isfinite(p).all() for p in g.parameters())
    assert torch.isfinite(g.log_prob(t64(x))).all()
    var = g.covariances.detach()[:, 1, 1]
    assert torch.allclose(var, torch.full_like(var, 1e-6), rtol=1e-6)
    same = np.tile([[1.0, -2.0]], (50, 1))
    h = GaussianMixture(2, 2).fit(t64(same))
    assert torch.isfinite(h.log_prob(t64(same))).all()
    assert torch.allclose(h.means.detach(), t64([[1.0, -2.0]]).expand(2, 2))
    regression = h.condition([0], [1])
    assert torch.isfinite(regression(t64([[1.0]])).mean).all()
    with pytest.raises(ValueError, match=r"increase reg_covar or use float64"):
        GaussianMixture(2, 2, reg_covar=0.0).fit(t64(same))


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # tol=0
def test_badly_scaled_feature_gives_correct_results(blobs):
    x, _, (w0, m0, c0) = blobs
    scale = np.array([1.0, 1e4, 1.0])
    xs = x * scale
    ms = m0 * scale
    cs = c0 * scale[:, None] * scale[None, :]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        sk = sklearn_from(w0, ms, cs, max_iter=20, tol=0.0).fit(xs)
    g = GaussianMixture.from_parameters(t64(w0), t64(ms), t64(cs))
    g.fit(t64(xs), init="params", max_iter=20, tol=0.0)
    assert rel_err(g.means.detach(), sk.means_) < 1e-8
    for i in range(4):
        assert rel_err(g.covariances.detach()[i], sk.covariances_[i]) < 1e-8
    np.testing.assert_allclose(g.log_prob(t64(xs)).detach().numpy(), sk.score_samples(xs),
                               rtol=1e-8)
    fresh = GaussianMixture(4, 3).fit(t64(xs), n_init=2)
    assert torch.isfinite(fresh.log_prob(t64(xs))).all()
    res = fresh.condition([0, 2], [1])(t64(xs[:5, [0, 2]]))
    assert torch.isfinite(res.mean).all() and torch.isfinite(res.covariance).all()


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # tol=0
@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(blobs):
    x, _, (w0, m0, c0) = blobs
    g = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0))
    h = GaussianMixture.from_parameters(t64(w0), t64(m0), t64(c0)).cuda()
    g.fit(t64(x), init="params", max_iter=10, tol=0.0)
    h.fit(t64(x).cuda(), init="params", max_iter=10, tol=0.0)
    assert rel_err(h.covariances.detach().cpu(), g.covariances.detach()) < 1e-8
    out = h.condition([0, 1], [2])(t64(x[:5, :2]).cuda())
    assert out.mean.device.type == "cuda"
