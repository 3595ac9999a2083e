"""Any state and action dimensions: the task's rows, the models, the mixer (forward() and
step()) against gmr/scipy, fitting, checkpoints, and the online snapshot's staleness."""

from __future__ import annotations

import copy
import inspect
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from gmr import GMM as RefGMM
from scipy.stats import multivariate_normal

from tests.conftest import make_random_gmm, online_backends
from tests.mosaic.test_mosaic import physical_gmm
from torchmosaic.checkpoint import CheckpointError, load_controllers, save_checkpoint
from torchmosaic.config import MixerConfig, ModelConfig
from torchmosaic.data import BOTTLE
from torchmosaic.gmm.quadratic import (
    CompiledQuery,
    QuadraticFeatures,
    feature_map,
    mixture_columns,
    n_quadratic_features,
    quadratic_features,
)
from torchmosaic.mosaic import (
    ForwardModel,
    InternalModel,
    InverseModel,
    MosaicMixer,
    Sequences,
    action_rmse,
    rollout,
)
from torchmosaic.mosaic.online import interp_float
from torchmosaic.pipeline import fit_modules, make_mixer
from torchmosaic.task import Task

DIMS = list(itertools.product((1, 2, 3), (1, 2, 6)))
F64 = torch.float64


@pytest.fixture(autouse=True)
def _float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    yield
    torch.set_default_dtype(previous)


# ---------------------------------------------------------------------------------------
# hand-built models of any size, and their physical GMMs for the references
# ---------------------------------------------------------------------------------------

def random_modules(d_s: int, d_a: int, seed: int, sizes=((3, 4), (5, 2), (2, 3)),
                   differences: bool = True, inputs="state_gate") -> list[InternalModel]:
    """``inputs``: the inverse models' conditioning, one for all or one per module."""
    g = torch.Generator().manual_seed(seed)
    inputs = [inputs] * len(sizes) if isinstance(inputs, str) else list(inputs)
    modules = []
    nf, ni = 2 * d_s + d_a, 2 * d_s + 2 * d_a
    for j, (kf, ki) in enumerate(sizes):
        fwd = ForwardModel(make_random_gmm(kf, nf, g), differences=differences, d_s=d_s,
                           loc=torch.randn(nf, generator=g) * 0.1,
                           scale=torch.rand(nf, generator=g) + 0.5)
        inv = InverseModel(make_random_gmm(ki, ni, g), differences=differences, d_s=d_s,
                           loc=torch.randn(ni, generator=g) * 0.1,
                           scale=torch.rand(ni, generator=g) + 0.5, inputs=inputs[j])
        reference = torch.randn(12 + 4 * j, d_s + d_a, generator=g).cumsum(0) * 0.1
        modules.append(InternalModel(fwd, inv, reference, name=f"m{j}"))
    return modules


def scipy_log_density(model, x: np.ndarray, cols=None) -> np.ndarray:
    """log p(x[cols]) of a model in physical units by scipy (marginal for a subset)."""
    w, mu, cov = physical_gmm(model)
    cols = list(range(mu.shape[1])) if cols is None else list(cols)
    comps = np.stack([np.log(w[k]) + np.atleast_1d(
        multivariate_normal(mu[k, cols], cov[k][np.ix_(cols, cols)]).logpdf(x))
        for k in range(len(w))], -1)
    peak = comps.max(-1, keepdims=True)
    return (peak + np.log(np.exp(comps - peak).sum(-1, keepdims=True)))[..., 0]


def gmr_commands(model: InverseModel, x_in: np.ndarray) -> np.ndarray:
    """The GMR mean of a_t given (s_t, s*_{t+1}, a_{t-1}) on the physical GMM.

    ``inputs="all"``: gmr's predict (the paper's GMR). ``"state"``: a_{t-1} plus gmr's
    predict of the increment a_t - a_{t-1} given the states, on the physical GMM of
    (s_t, s*_{t+1}, a_{t-1}, a_t - a_{t-1}). ``"state_gate"``: the weights from scipy's
    densities of the states' marginal, each component's mean on every input by numpy.
    ``"chain"``: channel by channel on the physical GMM, the first as ``"state_gate"`` on
    the states and its own a_{t-1} only, each later one by gmr's predict given the states
    and the channels before it at t.
    """
    w, mu, cov = physical_gmm(model)
    ins, outs = list(model.INPUTS), list(model.OUTPUTS)
    if model.inputs == "chain":
        d_s, d_a = model.d_s, model.d_a
        states, x = list(range(2 * d_s)), x_in
        first_law = states + [2 * d_s]
        log_beta = np.stack([np.log(w[k]) + np.atleast_1d(multivariate_normal(
            mu[k, states], cov[k][np.ix_(states, states)]).logpdf(x[:, states]))
            for k in range(len(w))], -1)
        beta = np.exp(log_beta - log_beta.max(-1, keepdims=True))
        beta /= beta.sum(-1, keepdims=True)
        first = np.stack([mu[k, outs[0]] + (x[:, first_law] - mu[k, first_law]) @ np.linalg.solve(
            cov[k][np.ix_(first_law, first_law)], cov[k][first_law, outs[0]])
            for k in range(len(w))], 1)
        x = np.concatenate([x, (beta * first).sum(1, keepdims=True)], 1)
        ref = RefGMM(n_components=len(w), priors=w, means=mu, covariances=cov)
        for j in range(1, d_a):
            given = states + outs[:j]
            rest = [c for c in range(mu.shape[1]) if c not in given]
            predicted = ref.predict(np.array(given), x[:, states + list(range(len(ins), len(ins) + j))])
            x = np.concatenate([x, predicted[:, [rest.index(outs[j])]]], 1)
        return x[:, len(ins):]
    if model.inputs == "all":
        ref = RefGMM(n_components=len(w), priors=w, means=mu, covariances=cov)
        return ref.predict(np.array(ins), x_in)
    if model.inputs == "state":
        prev = [model.base.tolist()[c] for c in outs]        # a_{t-1} columns
        t = np.eye(mu.shape[1])
        t[outs, prev] = -1.0                                  # a_t -> a_t - a_{t-1}
        ref = RefGMM(n_components=len(w), priors=w, means=mu @ t.T,
                     covariances=t @ cov @ t.T)
        states = list(model.GATE)
        # gmr predicts every other feature, (a_{t-1}, a_t - a_{t-1}): keep the increment
        increment = ref.predict(np.array(states), x_in[:, states])[:, -len(outs):]
        return x_in[:, prev] + increment
    gate = list(model.GATE)
    log_beta = np.stack([np.log(w[k]) + np.atleast_1d(multivariate_normal(
        mu[k, gate], cov[k][np.ix_(gate, gate)]).logpdf(x_in[:, gate]))
        for k in range(len(w))], -1)                                    # (N, K)
    beta = np.exp(log_beta - log_beta.max(-1, keepdims=True))
    beta /= beta.sum(-1, keepdims=True)
    means = np.stack([mu[k, outs] + (x_in - mu[k, ins]) @ np.linalg.solve(
        cov[k][np.ix_(ins, ins)], cov[k][np.ix_(ins, outs)])
        for k in range(len(w))], 1)                                     # (N, K, d_a)
    return (beta[..., None] * means).sum(1)


def queries(d_s: int, d_a: int, b: int, t: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(b, t, d_s, generator=g) * 0.5
    sp = s - 0.05 * torch.rand(b, t, d_s, generator=g)
    ap = torch.randn(b, t, d_a, generator=g)
    sn = s + 0.05 * torch.randn(b, t, d_s, generator=g)
    return s, sp, ap, sn


# ---------------------------------------------------------------------------------------
# the task: rows and series
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("d_s, d_a", DIMS)
def test_rows_against_a_direct_construction(d_s, d_a):
    task = Task.generic(d_s, d_a)
    g = torch.Generator().manual_seed(d_s * 10 + d_a)
    episodes = [(torch.randn(n, d_s, generator=g), torch.randn(n, d_a, generator=g))
                for n in (5, 9)]
    forward, inverse = [], []
    for s, a in episodes:
        s, a = s.numpy(), a.numpy()
        for t in range(1, len(s)):
            forward.append(np.concatenate([s[t], s[t - 1], a[t - 1]]))
        for t in range(1, len(s) - 1):
            inverse.append(np.concatenate([s[t], s[t + 1], a[t - 1], a[t]]))
    np.testing.assert_array_equal(task.forward_rows(episodes).numpy(), np.array(forward))
    np.testing.assert_array_equal(task.inverse_rows(episodes).numpy(), np.array(inverse))
    assert task.forward_rows(episodes).shape[1] == task.forward_width == 2 * d_s + d_a
    assert task.inverse_rows(episodes).shape[1] == task.inverse_width == 2 * d_s + 2 * d_a
    scale = torch.rand(d_s + d_a, generator=g) + 0.5
    for series, (s, a) in zip(task.series(episodes, scale), episodes):
        np.testing.assert_allclose(series.numpy(), np.hstack([s, a]) / scale.numpy(),
                                   rtol=1e-15)
    cols = task.forward_columns()
    row = task.forward_rows(episodes)[0]
    s, a = episodes[0]
    assert torch.equal(row[cols["s_t"]], s[1]) and torch.equal(row[cols["a_prev"]], a[0])


def test_bottle_demoset_rows_are_the_paper_columns():
    """DemoSet.forward_data / inverse_data / series through the bottle task: the columns
    written out by hand (angle, torque, grip)."""
    from torchmosaic.data.preprocess import DemoSet, Segment

    g = torch.Generator().manual_seed(0)
    segments = []
    for i, n in enumerate((7, 11)):
        a, tq, f = (torch.randn(n, generator=g) for _ in range(3))
        segments.append(Segment(f"b1c1_{i + 1}", "b1c1", "b1", "c1", 1, i + 1, 1,
                                torch.arange(n) / 100.0, a, tq, f))
    demos = DemoSet(segments)
    assert demos.task is BOTTLE
    fwd = torch.cat([torch.stack([s.angle[1:], s.angle[:-1], s.torque[:-1], s.grip[:-1]], -1)
                     for s in segments])
    inv = torch.cat([torch.stack([s.angle[1:-1], s.angle[2:], s.torque[:-2], s.grip[:-2],
                                  s.torque[1:-1], s.grip[1:-1]], -1) for s in segments])
    assert torch.equal(demos.forward_data(), fwd)
    assert torch.equal(demos.inverse_data(), inv)
    scale = torch.tensor([2 * math.pi, 1.0, 500.0])
    for series, s in zip(demos.series(), segments):
        assert torch.equal(series, torch.stack([s.angle, s.torque, s.grip], -1) / scale)


def test_task_rejects_bad_channels():
    with pytest.raises(ValueError, match="at least one"):
        Task("t", (), ("a",))
    with pytest.raises(ValueError, match="unique"):
        Task("t", ("x",), ("x",))
    with pytest.raises(ValueError, match="scale"):
        Task("t", ("x",), ("a",), scale=(1.0, -1.0))
    with pytest.raises(ValueError, match=r"shape \(T, 2\)"):
        Task.generic(2, 1).forward_rows([(torch.zeros(5, 3), torch.zeros(5, 1))])
    assert Task.from_spec(BOTTLE.spec()) == BOTTLE


# ---------------------------------------------------------------------------------------
# the quadratic-form helper
# ---------------------------------------------------------------------------------------

def test_feature_map_and_quadratic_features():
    rng = np.random.default_rng(0)
    d, n = 3, 5
    a, b = rng.normal(size=(d, n)), rng.normal(size=d)
    x = rng.normal(size=(20, n))
    t = feature_map(a, b)
    assert t.shape == (n_quadratic_features(d), n_quadratic_features(n)) == (10, 21)
    np.testing.assert_allclose(quadratic_features(x) @ t.T, quadratic_features(x @ a.T + b),
                               rtol=1e-12, atol=1e-12)
    rows, cols = np.triu_indices(n)
    np.testing.assert_array_equal(quadratic_features(x)[:, 1 + n:], x[:, rows] * x[:, cols])
    features = QuadraticFeatures(n)
    features.x[:] = x[3]
    np.testing.assert_allclose(features(), quadratic_features(x[3]), rtol=0, atol=0)


@pytest.mark.parametrize("stacked, shared", [(False, 0), (True, 0), (True, 2)])
def test_compiled_query_against_scipy(stacked, shared):
    """Mixture log-densities in coordinates z = a x + b, compiled and re-expressed in x, for
    several mixtures at once (one narrow component far out on the exact route, and a query
    where one mixture's sum underflows), against scipy; with affine values per component,
    the blend of each mixture's posterior mean of them. ``stacked``: each mixture at its own
    query (features with one row per group, the online step's chained channels), the first
    ``shared`` variables the same in both."""
    from dataclasses import replace

    from scipy.special import logsumexp

    rng = np.random.default_rng(1)
    d, n, m = 3, 5, 2
    a, b = rng.normal(size=(d, n)), rng.normal(size=d)
    mixtures = []
    for k, offset in ((4, 0.0), (3, 40.0)):
        means = rng.normal(size=(k, d)) + offset
        factor = rng.normal(size=(k, d, d)) * 0.5
        cov = factor @ np.swapaxes(factor, -1, -2) + 0.5 * np.eye(d)
        slope, bias = rng.normal(size=(k, n, m)), rng.normal(size=(k, m))
        mixtures.append([np.log(rng.dirichlet(np.ones(k))), means, cov, slope, bias])
    mixtures[0][1][0] = [300.0, -200.0, 100.0]          # far and narrow: the exact route
    mixtures[0][2][0] = np.diag([1e-4, 2e-4, 1e-3])
    # stacked: the far mixture second (its exact component reads row 1), each mixture at
    # its own query
    order = [1, 0] if stacked else [0, 1]
    far, underflowing = order.index(0), order.index(1)
    mixtures = [mixtures[i] for i in order]
    groups = []
    for log_w, means, cov, slope, bias in mixtures:
        columns, center = mixture_columns(*(torch.from_numpy(v) for v in (log_w, means, cov)))
        values = np.zeros((n_quadratic_features(n), len(log_w), m))
        values[0], values[1:1 + n] = bias, slope.transpose(1, 0, 2)   # x @ slope_k + bias_k
        groups.append(replace(columns.reexpress(a, b - center),
                              values=values.reshape(-1, len(log_w) * m), n_values=m))
    assert groups[far].exact is not None and groups[far].exact[0].tolist() == [0]
    query = CompiledQuery(groups, QuadraticFeatures(n, rows=2, shared=shared) if stacked
                          else None)
    x = np.zeros((7, 2, n))            # the query of each mixture, (near, far) in that order
    x[:, 1] = np.concatenate([rng.normal(size=(6, n)),
                              np.linalg.lstsq(a, mixtures[far][1][0] - b, rcond=None)[0][None]])
    x[:, 0] = x[:, 1]
    if stacked:
        x[:, 0, shared:] += rng.normal(size=(7, n - shared)) * 0.5
    weights = np.array([0.3, 0.7])
    for rows in x:
        rows = rows if far else rows[::-1]                             # (G, n) in group order
        if stacked:
            query.features.shared_x[:] = rows[0, :shared]
            query.x[:] = rows[:, shared:]
        else:
            query.x[:] = rows[0]
        query.evaluate()
        raw_sums = np.dot(query.terms, query.indicator)
        logs = [np.array([log_w[j] + multivariate_normal(means[j], cov[j]).logpdf(a @ at + b)
                          for j in range(len(log_w))])
                for (log_w, means, cov, _, _), at in zip(mixtures, rows)]
        ref = [logsumexp(v) for v in logs]
        np.testing.assert_allclose(query.log_sums(), ref, rtol=1e-11, atol=1e-9)
        means_ref = np.stack([np.exp(v - r) @ (np.einsum("i,kio->ko", at, slope) + bias)
                              for v, r, at, (*_, slope, bias) in zip(logs, ref, rows, mixtures)])
        np.testing.assert_allclose(query.group_means(), means_ref, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(query.blend(weights), weights @ means_ref, rtol=1e-9,
                                   atol=1e-10)
    # the last query: the near mixture's sum underflowed, redone; the far one's exact
    # component is the one that counts
    assert raw_sums[underflowing] == 0.0


def test_interp_float_is_numpy_interp():
    """The step's desired=progress lookup (d_s = 1) gives numpy.interp's float exactly: at
    random points, at every knot, outside the table, and on one-knot tables."""
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(1, 12))
        xp = np.cumsum(rng.random(n) + 1e-3) - 3.0 * rng.random()
        fp = rng.normal(size=n) * 10.0 ** rng.uniform(-4, 4)
        points = np.concatenate([rng.uniform(xp[0] - 1.0, xp[-1] + 1.0, 10), xp])
        got = [interp_float(float(x), xp.tolist(), fp.tolist()) for x in points]
        np.testing.assert_array_equal(got, [np.interp(x, xp, fp) for x in points])
    with pytest.raises(ValueError, match="xp is empty"):
        interp_float(0.0, [], [])


# ---------------------------------------------------------------------------------------
# models and mixer against the references, any dims
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("inputs", ["chain", "state", "state_gate", "all"])
@pytest.mark.parametrize("d_s, d_a", DIMS)
def test_models_against_scipy_and_gmr(d_s, d_a, inputs):
    module = random_modules(d_s, d_a, seed=d_s + 7 * d_a, inputs=inputs)[0]
    s, sp, ap, sn = (v[0] for v in queries(d_s, d_a, 1, 15, seed=1))
    fwd, inv = module.forward_model, module.inverse_model
    x = torch.cat([s, sp, ap], -1).numpy()
    np.testing.assert_allclose(fwd.log_likelihood(s, sp, ap).detach().numpy(),
                               scipy_log_density(fwd, x), rtol=1e-10, atol=1e-10)
    conditional = scipy_log_density(fwd, x) - scipy_log_density(fwd, x[:, d_s:],
                                                                range(d_s, x.shape[1]))
    np.testing.assert_allclose(fwd.conditional_log_likelihood(s, sp, ap).detach().numpy(),
                               conditional, rtol=1e-9, atol=1e-9)
    w, mu, cov = physical_gmm(fwd)
    ref = RefGMM(n_components=len(w), priors=w, means=mu, covariances=cov)
    mean, covariance = fwd.predict(sp, ap)
    np.testing.assert_allclose(mean.detach().numpy(),
                               ref.predict(np.arange(d_s, 2 * d_s + d_a), x[:, d_s:]),
                               rtol=1e-8, atol=1e-10)
    assert mean.shape == (15, d_s) and covariance.shape == (15, d_s, d_s)
    x_in = torch.cat([s, sn, ap], -1).numpy()
    np.testing.assert_allclose(inv.command(s, sn, ap).detach().numpy(), gmr_commands(inv, x_in),
                               rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("d_s, d_a", DIMS)
@pytest.mark.parametrize("responsibility, inputs", [
    ("joint", "state"), ("conditional", "state"), ("joint", "state_gate"), ("joint", "all"),
    ("joint", "chain"), ("conditional", "chain"),
    # modules conditioned differently: two chain (the step's chained query has two groups,
    # modules 1 and 2), or one
    pytest.param("joint", ("state_gate", "chain", "chain"), id="joint-mixed_two_chain"),
    pytest.param("conditional", ("chain", "all", "state"), id="conditional-mixed_one_chain")])
def test_eq14_against_gmr_and_step_equals_forward(d_s, d_a, responsibility, inputs,
                                                  monkeypatch):
    """With no filter, the blend is eq. 14: sum_j lambda_j E_gmr[a_t | s_t, s*_{t+1}, a_{t-1}]
    with lambda_j the scipy densities of eq. 13 (joint) or their conditionals; the online
    step gives the same numbers (for each inverse conditioning, also mixed)."""
    modules = random_modules(d_s, d_a, seed=3 * d_s + d_a, inputs=inputs)
    offset = [0.2 * (k + 1) for k in range(d_a)]      # every action channel its own offset
    mixer = MosaicMixer(modules, smoothing=0.0, responsibility=responsibility,
                        action_offset=offset)
    s, sp, ap, sn = queries(d_s, d_a, 1, 12, seed=d_s * d_a)
    x_fwd = torch.cat([s, sp, ap], -1)[0].numpy()
    x_inv = torch.cat([s, sn, ap], -1)[0].numpy()
    logs = []
    for m in modules:
        log_joint = scipy_log_density(m.forward_model, x_fwd)
        if responsibility == "conditional":
            log_joint = log_joint - scipy_log_density(m.forward_model, x_fwd[:, d_s:],
                                                      range(d_s, x_fwd.shape[1]))
        logs.append(log_joint)
    logs = np.stack(logs, -1)
    lam = np.exp(logs - logs.max(-1, keepdims=True))
    lam /= lam.sum(-1, keepdims=True)
    commands = np.stack([gmr_commands(m.inverse_model, x_inv) for m in modules], 1)  # (T,K,da)
    expected = (lam[..., None] * commands).sum(1)
    expected += np.asarray(offset)
    with torch.no_grad():
        out = mixer(s, sp, ap, sn)
    np.testing.assert_allclose(out.raw_responsibilities[0].numpy(), lam, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(out.actions[0].numpy(), expected, rtol=1e-8, atol=1e-9)
    assert out.actions.shape == (1, 12, d_a) and out.module_actions.shape == (1, 12, 3, d_a)
    for _ in online_backends(monkeypatch, mixer):        # the compiled step and numpy's
        mixer.reset()
        for t in range(12):
            state = (float(s[0, t, 0]), float(sp[0, t, 0])) if d_s == 1 else \
                (s[0, t].numpy(), sp[0, t].numpy())
            action, resp = mixer.step(*state, ap[0, t].tolist(), sn[0, t])
            np.testing.assert_allclose(action.numpy(), expected[t], rtol=1e-8, atol=1e-9)
            np.testing.assert_allclose(resp.numpy(), lam[t], rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("d_s, d_a", DIMS)
@pytest.mark.parametrize("desired", ["reference", "progress", "constant", "given"])
@pytest.mark.parametrize("options", [
    {"filter_domain": "log_likelihood", "smoothing": 0.7},
    {"filter_domain": "responsibility", "smoothing": 0.6, "responsibility": "conditional",
     "hard_switch": True},
])
def test_step_equals_forward(d_s, d_a, desired, options, monkeypatch):
    modules = random_modules(d_s, d_a, seed=5 * d_s + d_a)
    mixer = MosaicMixer(modules, desired="progress" if desired == "given" else desired,
                        desired_velocity=0.7, action_offset=[0.1 - 0.05 * k for k in range(d_a)],
                        **options)
    s, sp, ap, sn = queries(d_s, d_a, 2, 25, seed=11)          # longer than every reference
    given = sn if desired == "given" else None
    with torch.no_grad():
        out = mixer(s, sp, ap, given)
    for _ in online_backends(monkeypatch, mixer):        # the compiled step and numpy's
        for b in range(2):
            mixer.reset()
            for t in range(25):
                action, resp = mixer.step(s[b, t], sp[b, t], ap[b, t],
                                          None if given is None else given[b, t])
                np.testing.assert_allclose(action.numpy(), out.actions[b, t].numpy(),
                                           rtol=1e-9, atol=1e-10)
                np.testing.assert_allclose(resp.numpy(), out.responsibilities[b, t].numpy(),
                                           atol=1e-11)


@pytest.mark.parametrize("d_s", [1, 2, 3])
def test_desired_next_state_rules(d_s):
    """reference: the responsibility-weighted reference increments by time; constant:
    desired_velocity * dt on every channel; progress (d_s > 1): the increment at the
    reference sample nearest to s_t."""
    modules = random_modules(d_s, 2, seed=d_s)
    s, sp, ap, _ = queries(d_s, 2, 1, 30, seed=2)
    increments = []
    for m in modules:
        ref = m.reference[:, :d_s].numpy()
        inc = np.vstack([np.diff(ref, axis=0), np.diff(ref, axis=0)[-1:]])
        increments.append(inc)
    reference = MosaicMixer(modules, desired="reference", smoothing=0.5)
    with torch.no_grad():
        out = reference(s, sp, ap)
    lam = out.responsibilities[0].numpy()
    by_time = np.stack([inc[np.minimum(np.arange(30), len(inc) - 1)] for inc in increments], 1)
    np.testing.assert_allclose(out.s_next_desired[0].numpy(),
                               s[0].numpy() + (lam[..., None] * by_time).sum(1), atol=1e-12)
    constant = MosaicMixer(modules, desired="constant", desired_velocity=2.0, dt=0.01)
    with torch.no_grad():
        torch.testing.assert_close(constant(s, sp, ap).s_next_desired, s + 0.02)
    if d_s > 1:
        progress = MosaicMixer(modules, desired="progress", smoothing=0.5)
        with torch.no_grad():
            out = progress(s, sp, ap)
        lam = out.responsibilities[0].numpy()
        nearest = []
        for m, inc in zip(modules, increments):
            ref = m.reference[:, :d_s].numpy()
            dist = ((s[0].numpy()[:, None, :] - ref[None]) ** 2).sum(-1)
            nearest.append(inc[dist.argmin(-1)])
        nearest = np.stack(nearest, 1)
        np.testing.assert_allclose(out.s_next_desired[0].numpy(),
                                   s[0].numpy() + (lam[..., None] * nearest).sum(1), atol=1e-12)


def test_states_without_the_trailing_axis_when_d_s_is_one():
    modules = random_modules(1, 2, seed=4)
    mixer = MosaicMixer(modules, smoothing=0.5)
    s, sp, ap, sn = queries(1, 2, 2, 10, seed=4)
    with torch.no_grad():
        full = mixer(s, sp, ap, sn)
        flat = mixer(s[..., 0], sp[..., 0], ap, sn[..., 0])
    assert torch.equal(full.actions, flat.actions)
    assert flat.s_next_desired.shape == (2, 10) and full.s_next_desired.shape == (2, 10, 1)
    mixer.reset()
    a1 = mixer.step(float(s[0, 0, 0]), float(sp[0, 0, 0]), ap[0, 0].tolist())[0]
    mixer.reset()
    a2 = mixer.step(s[0, 0], sp[0, 0].numpy(), ap[0, 0])[0]
    assert torch.equal(a1, a2)
    wide = MosaicMixer(random_modules(3, 2, seed=4))
    with pytest.raises(ValueError, match="s_t must have 3 value"):
        wide.step(0.0, np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="a_prev must have 2 value"):
        wide.step(np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"s_t must have shape \(2, 10, 3\)"):
        wide(s, sp, ap)


def test_modules_of_different_dims_are_rejected():
    with pytest.raises(ValueError, match="same"):
        MosaicMixer(random_modules(1, 2, 0)[:1] + random_modules(2, 2, 0)[:1])
    with pytest.raises(ValueError, match="d_s=1"):
        MosaicMixer(random_modules(2, 2, 0), task=BOTTLE)


# ---------------------------------------------------------------------------------------
# the online snapshot follows parameter changes
# ---------------------------------------------------------------------------------------

@pytest.mark.usefixtures("online_backend")
def test_step_uses_parameters_loaded_after_reset():
    """load_state_dict after reset(): the next step uses the loaded parameters (the old code
    kept the snapshot of reset() until the next reset)."""
    s, sp, ap, sn = queries(1, 2, 1, 3, seed=9)
    target = MosaicMixer(random_modules(1, 2, seed=20), smoothing=0.0)
    mixer = MosaicMixer(random_modules(1, 2, seed=21), smoothing=0.0)
    mixer.reset()
    before = mixer.step(s[0, 0], sp[0, 0], ap[0, 0], sn[0, 0])[0]
    mixer.load_state_dict(target.state_dict())
    after = mixer.step(s[0, 0], sp[0, 0], ap[0, 0], sn[0, 0])[0]
    with torch.no_grad():
        expected = target(s[:, :1], sp[:, :1], ap[:, :1], sn[:, :1]).actions[0, 0]
    torch.testing.assert_close(after, expected, rtol=1e-9, atol=1e-10)
    assert not torch.allclose(before, after)
    # a load into one part only (the first inverse model) is seen as well
    other = MosaicMixer(random_modules(1, 2, seed=22), smoothing=0.0)
    mixer.internal_models[0].inverse_model.load_state_dict(
        other.internal_models[0].inverse_model.state_dict())
    with torch.no_grad():
        expected = mixer(s[:, :1], sp[:, :1], ap[:, :1], sn[:, :1]).actions[0, 0]
    torch.testing.assert_close(mixer.step(s[0, 0], sp[0, 0], ap[0, 0], sn[0, 0])[0], expected,
                               rtol=1e-9, atol=1e-10)


@pytest.mark.usefixtures("online_backend")
def test_step_follows_in_place_and_optimizer_changes():
    s, sp, ap, sn = queries(2, 2, 1, 4, seed=3)
    mixer = MosaicMixer(random_modules(2, 2, seed=30), smoothing=0.0)
    mixer.reset()
    mixer.step(s[0, 0], sp[0, 0], ap[0, 0], sn[0, 0])
    with torch.no_grad():
        mixer.internal_models[1].inverse_model.gmm.raw_means.add_(0.3)
        mixer.internal_models[0].forward_model.loc.mul_(1.5)
        expected = mixer(s, sp, ap, sn).actions[0, 1]
    torch.testing.assert_close(mixer.step(s[0, 1], sp[0, 1], ap[0, 1], sn[0, 1])[0], expected,
                               rtol=1e-9, atol=1e-10)
    optimizer = torch.optim.SGD(mixer.parameters(), lr=0.1)
    loss = mixer(s, sp, ap, sn).actions.pow(2).sum()
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        expected = mixer(s, sp, ap, sn).actions[0, 2]
    torch.testing.assert_close(mixer.step(s[0, 2], sp[0, 2], ap[0, 2], sn[0, 2])[0], expected,
                               rtol=1e-9, atol=1e-10)


def test_python_defaults_are_the_apps():
    """MosaicMixer()'s defaults equal MixerConfig's (conf/mixer/default.yaml holds none:
    tests/test_config.py), and its period dt is the app's 1 / data.rate."""
    from torchmosaic.tasks.bottle.config import DataConfig

    signature = inspect.signature(MosaicMixer.__init__).parameters
    conf = yaml.safe_load((Path(__file__).resolve().parents[2] / "conf" / "mixer" / "default.yaml")
                          .read_text())
    assert conf is None
    for key, value in vars(MixerConfig()).items():
        assert signature[key].default == value, key
    assert signature["dt"].default == 1.0 / DataConfig().rate


# ---------------------------------------------------------------------------------------
# fitting from plain episodes, and checkpoints
# ---------------------------------------------------------------------------------------

def synthetic_episodes(d_s: int, d_a: int, n: int, seed: int):
    """Two strategies on the same plant: actions drift toward +1 or -1 on every channel;
    the state integrates the actions through a fixed gain, s_{t+1} = s_t + 0.05 G a_t."""
    rng = np.random.default_rng(seed)
    gain = np.eye(d_s, d_a) + 0.3 * np.random.default_rng(99).normal(size=(d_s, d_a))
    episodes, labels = [], []
    for i in range(n):
        label = i % 2
        target = 1.0 if label == 0 else -1.0
        a = np.zeros((60, d_a))
        s = np.zeros((60, d_s))
        a[0] = rng.normal(size=d_a) * 0.1
        for t in range(1, 60):
            a[t] = a[t - 1] + 0.1 * (target - a[t - 1]) + 0.02 * rng.normal(size=d_a)
            s[t] = s[t - 1] + 0.05 * gain @ a[t - 1] + 0.002 * rng.normal(size=d_s)
        episodes.append((torch.from_numpy(s), torch.from_numpy(a)))
        labels.append(label)
    return episodes, torch.tensor(labels)


@pytest.mark.parametrize("d_s, d_a", DIMS)
def test_fit_modules_on_synthetic_data(d_s, d_a):
    task = Task.generic(d_s, d_a, name="synthetic")
    episodes, labels = synthetic_episodes(d_s, d_a, 10, seed=d_s * 7 + d_a)
    train = list(range(8))
    model = ModelConfig(forward_candidates=[1, 2], inverse_candidates=[1, 2],
                        single_candidates=[1, 2], max_iter=50)
    modules, fits = fit_modules(episodes, labels, task, model, train_indices=train)
    assert len(modules) == 2 and [f["segments"] for f in fits] == [4, 4]
    for m in modules:
        assert (m.d_s, m.d_a) == (d_s, d_a)
        assert m.reference.shape[1] == d_s + d_a and m.reference.shape[0] > 0
    (single,), _ = fit_modules(episodes, None, task, model, train_indices=train,
                                    single=True)
    mosaic = make_mixer(modules, task, episodes=[episodes[i] for i in train])
    assert mosaic.task is task and mosaic.action_scale.shape == (d_a,)
    held = Sequences.from_episodes(episodes[8:])
    with torch.no_grad():
        out = mosaic(held.s_t, held.s_prev, held.a_prev, held.s_next)
    mean = (out.responsibilities * held.mask[..., None]).sum(1) / held.mask.sum(1)[:, None]
    assert torch.equal(mean.argmax(-1), labels[8:])
    rmse = action_rmse(mosaic, held, mode="teacher")[0]
    assert np.isfinite(rmse) and rmse < 0.5          # normalized by the action std
    one = make_mixer([single], task, action_scale=mosaic.action_scale)
    assert single.name == "single" and np.isfinite(action_rmse(one, held, mode="teacher")[0])
    generated = rollout(mosaic, held)
    assert generated.shape == held.a_t.shape and torch.isfinite(generated).all()
    from torchmosaic.pipeline import evaluate_heldout

    result = evaluate_heldout({"mosaic": mosaic, "single": one}, held, labels[8:])
    assert result["rmse"]["mosaic"] == pytest.approx(rmse, rel=1e-12)
    per_channel = action_rmse(mosaic, held, mode="teacher", normalized=False)[1]
    assert [result[f"rmse_a{j}"]["mosaic"] for j in range(d_a)] == pytest.approx(per_channel)
    assert result["module_accuracy"]["mosaic"] == 1.0 and "mosaic" in result["rmse_oracle"]


@pytest.mark.parametrize("d_s, d_a", [(1, 2), (3, 6)])
def test_checkpoint_round_trip_any_dims(tmp_path, d_s, d_a):
    task = (BOTTLE if (d_s, d_a) == (1, 2) else
            Task("wrench", ("x", "y", "z"), ("fx", "fy", "fz", "mx", "my", "mz"),
                 ("m",) * 3, ("N",) * 3 + ("N·m",) * 3))
    mosaic = MosaicMixer(random_modules(d_s, d_a, 40), task=task, smoothing=0.6,
                         action_scale=torch.rand(d_a) + 0.5)
    single = MosaicMixer(random_modules(d_s, d_a, 41, sizes=((2, 2),)), task=task)
    path = save_checkpoint(tmp_path / "c.pt", mosaic=mosaic, single=single)
    loaded = load_controllers(path)["mosaic"]
    assert loaded.task == task and (loaded.d_s, loaded.d_a) == (d_s, d_a)
    s, sp, ap, sn = queries(d_s, d_a, 1, 8, seed=1)
    with torch.no_grad():
        torch.testing.assert_close(loaded(s, sp, ap).actions, mosaic(s, sp, ap).actions,
                                   rtol=0, atol=0)
    mosaic.reset()
    for t in range(8):
        torch.testing.assert_close(loaded.step(s[0, t], sp[0, t], ap[0, t])[0],
                                   mosaic.step(s[0, t], sp[0, t], ap[0, t])[0], rtol=0, atol=0)


def test_bottle_checkpoint_without_dims_loads_and_a_wrong_spec_fails(tmp_path):
    """A checkpoint written before tasks (no task, d_s, d_a in its spec) is the bottle's; a
    spec whose dims disagree with its tensors fails with CheckpointError."""
    mosaic = MosaicMixer(random_modules(1, 2, 50), task=BOTTLE, smoothing=0.6)
    single = MosaicMixer(random_modules(1, 2, 51, sizes=((2, 2),)), task=BOTTLE)
    path = save_checkpoint(tmp_path / "new.pt", mosaic=mosaic, single=single)
    raw = torch.load(path, weights_only=True)
    for entry in raw["controllers"].values():
        del entry["spec"]["task"]
        for module in entry["spec"]["modules"]:
            del module["d_s"], module["d_a"]
    torch.save(raw, tmp_path / "old.pt")
    loaded = load_controllers(tmp_path / "old.pt")["mosaic"]
    assert loaded.task == BOTTLE
    older = copy.deepcopy(raw)          # before the action offset: the bottle's torque alone
    for entry in older["controllers"].values():
        entry["spec"].pop("action_offset", None)
        entry["spec"]["compensation_torque"] = 0.3
    torch.save(older, tmp_path / "older.pt")
    assert load_controllers(tmp_path / "older.pt")["mosaic"].action_offset == [0.3, 0.0]
    s, sp, ap, sn = queries(1, 2, 1, 6, seed=2)
    with torch.no_grad():
        torch.testing.assert_close(loaded(s, sp, ap).actions, mosaic(s, sp, ap).actions,
                                   rtol=0, atol=0)
    for entry in raw["controllers"].values():
        for module in entry["spec"]["modules"]:
            module["d_s"], module["d_a"] = 2, 1          # 5 forward features: the file has 4
    torch.save(raw, tmp_path / "wrong.pt")
    with pytest.raises(CheckpointError, match="disagree"):
        load_controllers(tmp_path / "wrong.pt")


def test_episode_profiles_figure_has_a_row_per_channel():
    from torchmosaic.figures import episode_profiles_figure

    task = Task("wrench", ("x", "y", "z"), ("fx", "fy"), ("m",) * 3, ("N", "N"))
    episodes, labels = synthetic_episodes(3, 2, 4, seed=0)
    fig = episode_profiles_figure(episodes, labels, task)
    axes = fig.get_axes()
    assert len(axes) == 5 * 2
    assert [a.get_ylabel() for a in axes[::2]] == ["fx (N)", "fy (N)", "x (m)", "y (m)", "z (m)"]
    lines = axes[2 * 2 + 1].get_lines()          # state x, cluster 2: episodes 1 and 3
    np.testing.assert_array_equal(lines[1].get_ydata(), episodes[3][0][:, 0].numpy())


def test_fine_tune_any_dims_lowers_the_loss():
    from torchmosaic.mosaic import fine_tune

    task = Task.generic(3, 6)
    episodes, labels = synthetic_episodes(3, 6, 6, seed=1)
    model = ModelConfig(forward_candidates=[1], inverse_candidates=[1], single_candidates=[1],
                        max_iter=30)
    modules, _ = fit_modules(episodes, labels, task, model)
    mixer = make_mixer(modules, task, MixerConfig(smoothing=0.5), episodes=episodes)
    sequences = Sequences.from_episodes(episodes)
    losses = fine_tune(mixer, sequences, steps=8, lr=1e-3, batch_size=6)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


def test_discover_modules_finds_the_two_strategies():
    from torchmosaic.cluster import adjusted_rand_index
    from torchmosaic.config import ClusterConfig
    from torchmosaic.pipeline import discover_modules

    task = Task.generic(2, 2)
    episodes, labels = synthetic_episodes(2, 2, 8, seed=3)
    distances, threshold, clustering = discover_modules(
        episodes, task, ClusterConfig(), groups=labels)
    assert distances.shape == (8, 8) and threshold > 0
    assert adjusted_rand_index(clustering.labels, labels) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="groups"):
        discover_modules(episodes, task, ClusterConfig())


def test_task_api_shows_progress_and_uses_grouped_folds(capsys):
    # progress=True: the selection sweeps' bars on stderr (the DTW matrix's for discovery);
    # without repetitions, heldout holds out model.heldout_folds grouped folds of episodes
    from torchmosaic.config import ClusterConfig
    from torchmosaic.pipeline import discover_modules

    task = Task.generic(3, 6)
    episodes, labels = synthetic_episodes(3, 6, 12, seed=5)
    model = ModelConfig(selection="heldout", forward_candidates=[1, 2], inverse_candidates=[1],
                        single_candidates=[1], max_iter=20)
    capsys.readouterr()
    discover_modules(episodes, task, ClusterConfig(), groups=labels, progress=True)
    assert "pairwise" in capsys.readouterr().err
    fit_modules(episodes, labels, task, model, single=True, progress=True)
    err = capsys.readouterr().err
    assert "heldout: K x fold" in err and "EM K=" in err
    # 12 episodes in 5 grouped folds: the one candidate is fitted 5 times, not 12
    assert "heldout: K x fold:   0%|          | 0/5 [" in err and "0/12 [" not in err
    fit_modules(episodes, labels, task, model, single=True)
    assert capsys.readouterr().err == ""
