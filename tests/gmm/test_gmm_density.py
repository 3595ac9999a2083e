"""The two forms of the Gaussian log-density in torchmosaic.gmm.density, against scipy and
against each other (the exact form and the expanded quadratic form used by EM and GMR)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from torchmosaic.gmm.density import (
    component_log_prob,
    expansion_is_inexact,
    log_normalizer,
    precision_factors,
    quadratic_coefficients,
    whitened_log_prob,
)
from torchmosaic.gmm.em import _EMState, _Features, _log_likelihood


def random_components(rng, k, d, spread=3.0):
    means = rng.normal(scale=spread, size=(k, d))
    a = rng.normal(size=(k, d, d))
    covs = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(d)
    weights = rng.dirichlet(np.ones(k))
    return weights, means, covs


def scipy_components(x, weights, means, covs):
    return np.stack([np.log(weights[k]) + multivariate_normal(means[k], covs[k]).logpdf(x)
                     for k in range(len(weights))], -1)


@pytest.mark.parametrize("d", [1, 2, 4, 6])
def test_exact_and_expanded_forms_match_scipy(d):
    rng = np.random.default_rng(d)
    w, m, c = random_components(rng, 5, d)
    x = rng.normal(scale=3.0, size=(50, d))
    ref = scipy_components(x, w, m, c)
    cov = torch.from_numpy(c)
    chol, inv_chol, prec = precision_factors(cov)
    log_norm = log_normalizer(torch.from_numpy(np.log(w)), chol)
    mu, xt = torch.from_numpy(m), torch.from_numpy(x)
    exact = component_log_prob(xt, mu, chol) + torch.from_numpy(np.log(w))
    whitened = whitened_log_prob(xt, mu, inv_chol, log_norm)
    rows, cols = torch.triu_indices(d, d)
    feats = torch.cat([torch.ones(len(x), 1, dtype=xt.dtype), xt, xt[:, rows] * xt[:, cols]], 1)
    expanded = feats @ quadratic_coefficients(log_norm, mu, prec, rows, cols)
    for got in (exact, whitened, expanded):
        np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10, atol=1e-9)
    # the batched whitening (more than 4 components) gives the same as the per-component loop
    many = whitened_log_prob(xt, mu[[0, 1, 2, 3, 4, 0]], inv_chol[[0, 1, 2, 3, 4, 0]],
                             log_norm[[0, 1, 2, 3, 4, 0]])
    np.testing.assert_allclose(many.numpy(), ref[:, [0, 1, 2, 3, 4, 0]], rtol=1e-10, atol=1e-9)


def test_inexact_expansion_is_detected_and_em_uses_the_exact_form():
    """A narrow component far from the origin: the expansion would lose digits, is flagged,
    and the EM E-step (which routes it to the exact form) still matches scipy."""
    rng = np.random.default_rng(3)
    w, m, c = random_components(rng, 3, 2)
    m[0] = [3e3, -2e3]
    c[0] = np.diag([1e-4, 3e-4])
    cov = torch.from_numpy(c)
    _, inv_chol, prec = precision_factors(cov)
    flags = expansion_is_inexact(torch.from_numpy(m), cov.diagonal(dim1=-2, dim2=-1), prec)
    assert flags.tolist() == [True, False, False]
    x = np.concatenate([m[0] + rng.normal(scale=0.01, size=(20, 2)),
                        rng.normal(scale=3.0, size=(20, 2))])
    state = _EMState(torch.from_numpy(np.log(w))[None], torch.from_numpy(m)[None], cov[None],
                     torch.ones(1, 3, dtype=torch.bool))
    got = _log_likelihood(_Features(torch.from_numpy(x), None), state)[:, 0]
    ref = np.logaddexp.reduce(scipy_components(x, w, m, c), axis=-1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10, atol=1e-8)


def test_em_e_step_equals_the_module_log_prob():
    """The E-step's expanded form (EM engine) and the module's exact form (solve_triangular)
    give the same per-point log-likelihood."""
    from torchmosaic.gmm import GaussianMixture

    rng = np.random.default_rng(8)
    w, m, c = random_components(rng, 6, 4)
    g = GaussianMixture.from_parameters(torch.from_numpy(w), torch.from_numpy(m),
                                        torch.from_numpy(c))
    x = torch.from_numpy(rng.normal(scale=3.0, size=(300, 4)))
    state = _EMState(g.log_weights.detach()[None], g.means.detach()[None],
                     g.covariances.detach()[None], torch.ones(1, 6, dtype=torch.bool))
    e_step = _log_likelihood(_Features(x, None), state)[:, 0]
    np.testing.assert_allclose(e_step.numpy(), g.log_prob(x).detach().numpy(), rtol=1e-11)


@pytest.mark.parametrize("gate_idx", [None, [0, 4]])
def test_gmr_single_query_equals_batched_torch_path_and_gmr(gate_idx):
    """GMR's two evaluations of the same precomputed terms: the compiled single query and
    the batched torch path (with and without a graph), both against gmr, for eq. 12 on all
    inputs and on a gate; one component takes the exact (non-expanded) route and one query
    lies so far from every component that the compiled query's sum underflows."""
    from gmr import GMM, MVN

    from torchmosaic.gmm import GaussianMixture

    rng = np.random.default_rng(9)
    w, m, c = random_components(rng, 5, 5)
    m[0] *= 200.0  # one component on the exact (non-expanded) route
    c[0] *= 1e-4
    g = GaussianMixture.from_parameters(torch.from_numpy(w), torch.from_numpy(m),
                                        torch.from_numpy(c))
    in_idx, out_idx = [0, 3, 4], [1, 2]
    regression = g.condition(in_idx, out_idx, gate_idx=gate_idx)
    assert regression._cached()["exact"].tolist() == [0]
    queries = np.concatenate([m[:1, in_idx] + 1e-3, rng.normal(scale=2.0, size=(6, 3)),
                              [[1e3, -1e3, 5e2]]])
    gate = in_idx if gate_idx is None else gate_idx
    marginal = GMM(n_components=5, priors=w, means=m[:, gate],
                   covariances=c[:, gate][:, :, gate])
    with torch.no_grad():
        batched = regression(torch.from_numpy(queries))
    graph = regression(torch.from_numpy(queries).requires_grad_())
    scale = np.abs(batched.means.numpy()).max()          # the size of eq. 8's terms
    for i, q in enumerate(queries):
        with torch.no_grad():
            single = regression(torch.from_numpy(q[None]))
        for name in ("weights", "means", "mean", "covariance"):
            for other in (batched, graph):
                np.testing.assert_allclose(getattr(single, name)[0].numpy(),
                                           getattr(other, name)[i].detach().numpy(),
                                           rtol=1e-10, atol=1e-14 * scale)
        priors = marginal.to_responsibilities(q[[in_idx.index(j) for j in gate]][None])[0]
        means = np.stack([MVN(mean=m[k], covariance=c[k]).condition(in_idx, q).mean
                          for k in range(5)])
        np.testing.assert_allclose(single.weights[0].numpy(), priors, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(single.means[0].numpy(), means, rtol=1e-10,
                                   atol=1e-14 * scale)
        np.testing.assert_allclose(single.mean[0].numpy(), priors @ means, rtol=1e-8,
                                   atol=1e-14 * scale)
