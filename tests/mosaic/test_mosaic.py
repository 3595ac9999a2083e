"""MosaicMixer, ForwardModel, InverseModel against scipy/gmr references on hand-built GMMs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gmr import GMM as RefGMM
from scipy.stats import multivariate_normal

from tests.conftest import make_random_gmm, online_backends
from torchmosaic.gmm import GaussianMixture
from torchmosaic.mosaic import (
    ForwardModel,
    InternalModel,
    InverseModel,
    MosaicMixer,
    Sequences,
    action_rmse,
    fine_tune,
    fit_forward_model,
    fit_internal_model,
    fit_inverse_model,
    rollout,
)
from torchmosaic.task import Task


def _sequences_of(segments) -> Sequences:
    """Sequences of bottle-like segments (1-D ``angle``, ``torque``, ``grip``)."""
    return Sequences.from_episodes([(torch.as_tensor(seg.angle, dtype=torch.float64),
                                     torch.stack([torch.as_tensor(seg.torque, dtype=torch.float64),
                                                  torch.as_tensor(seg.grip, dtype=torch.float64)],
                                                 -1)) for seg in segments])


@pytest.fixture(autouse=True)
def _float64():
    """Hand-built models and data in float64 (restored after each test)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def scipy_mixture_pdf_log(model, x: np.ndarray) -> np.ndarray:
    """log p(x) of a ForwardModel in physical units, by scipy."""
    w, mu, cov = physical_gmm(model)
    comps = np.stack([np.log(w[k]) + np.atleast_1d(multivariate_normal(mu[k], cov[k]).logpdf(x))
                      for k in range(len(w))], axis=-1)
    peak = comps.max(-1, keepdims=True)
    return (np.log(np.exp(comps - peak).sum(-1, keepdims=True)) + peak)[..., 0]


def physical_gmm(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's GMM mapped back to raw physical features: x = A^{-1} (z - b)."""
    a, b = model.affine_parameters()
    inv = np.linalg.inv(a)
    w = model.gmm.weights.detach().numpy()
    mu = (model.gmm.means.detach().numpy() - b) @ inv.T
    cov = inv @ model.gmm.covariances.detach().numpy() @ inv.T
    return w, mu, cov


def random_models(seed: int, sizes=((3, 4), (5, 2), (2, 3)), differences: bool = True,
                  reference: bool = True, inputs: str = "state_gate"):
    g = torch.Generator().manual_seed(seed + 100)
    modules = []
    for j, (kf, ki) in enumerate(sizes):
        f64 = torch.float64
        fwd = ForwardModel(make_random_gmm(kf, 4, seed + 10 * j), differences=differences,
                           loc=torch.randn(4, generator=g, dtype=f64) * 0.1,
                           scale=torch.rand(4, generator=g, dtype=f64) + 0.5)
        inv = InverseModel(make_random_gmm(ki, 6, seed + 10 * j + 5), differences=differences,
                           loc=torch.randn(6, generator=g, dtype=f64) * 0.1,
                           scale=torch.rand(6, generator=g, dtype=f64) + 0.5, inputs=inputs)
        ref = (torch.randn(15 + 5 * j, 3, generator=g, dtype=f64).cumsum(0) * 0.1
               if reference else None)
        modules.append(InternalModel(fwd, inv, ref, name=f"m{j}"))
    return modules


# ---------------------------------------------------------------------------------------
# hand-built two-module cases with known responsibilities
# ---------------------------------------------------------------------------------------

def two_module_mixer(**options) -> MosaicMixer:
    options = {"filter_domain": "responsibility", "desired": "reference", **options}
    """Module 0 anticipates 'cap stuck' (s_t = s_prev), module 1 'cap turns' (+0.5 rad)."""
    cov = torch.eye(4) * 0.01
    stuck = GaussianMixture.from_parameters(torch.ones(1), torch.tensor([[0.0, 0.0, 1.0, 5.0]]),
                                            cov[None])
    turning = GaussianMixture.from_parameters(
        torch.tensor([0.5, 0.5]), torch.tensor([[0.5, 0.0, 1.0, 5.0], [0.6, 0.1, 1.0, 5.0]]),
        torch.stack([cov, cov * 2]))
    inverse = [GaussianMixture.from_parameters(torch.ones(1), torch.tensor([[0.0] * 4 + [a, g]]),
                                               torch.eye(6)[None] * 0.1)
               for a, g in ((2.0, 10.0), (0.5, 4.0))]
    modules = [InternalModel(ForwardModel(f, differences=False), InverseModel(i, differences=False))
               for f, i in zip((stuck, turning), inverse)]
    return MosaicMixer(modules, **options)


def expected_responsibilities(mixer: MosaicMixer, x: np.ndarray) -> np.ndarray:
    logs = np.stack([scipy_mixture_pdf_log(m.forward_model, x)
                     for m in mixer.internal_models], -1)
    p = np.exp(logs - logs.max(-1, keepdims=True))
    return p / p.sum(-1, keepdims=True)


@pytest.mark.parametrize("query, winner", [((0.0, 0.0, 1.0, 5.0), 0), ((0.52, 0.02, 1.0, 5.0), 1)])
def test_two_modules_known_responsibilities(query, winner):
    mixer = two_module_mixer(smoothing=0.0)
    x = np.array([query])
    expected = expected_responsibilities(mixer, x)[0]
    s, sp, tau, grip = (torch.tensor([[v]]) for v in query)
    out = mixer(s, sp, torch.cat([tau, grip], -1)[..., None, :].reshape(1, 1, 2),
                torch.tensor([[0.0]]))
    got = out.raw_responsibilities[0, 0].detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-14)
    assert got.argmax() == winner and got[winner] > 0.99
    assert abs(got.sum() - 1.0) < 1e-12
    # the online step agrees
    mixer.reset()
    _, r = mixer.step(query[0], query[1], (query[2], query[3]), 0.0)
    np.testing.assert_allclose(r.detach().numpy(), expected, rtol=1e-10, atol=1e-14)


def test_responsibilities_sum_to_one_and_match_scipy():
    modules = random_models(0, differences=False)
    mixer = MosaicMixer(modules, smoothing=0.0)
    x = np.random.default_rng(0).normal(size=(50, 4))
    xt = torch.from_numpy(x)
    out = mixer(xt[None, :, 0], xt[None, :, 1], xt[None, :, 2:], xt[None, :, 0])
    resp = out.raw_responsibilities[0].detach().numpy()
    np.testing.assert_allclose(resp.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(resp, expected_responsibilities(mixer, x), rtol=1e-9, atol=1e-12)


def test_conditional_responsibility_is_joint_over_input_marginal():
    modules = random_models(1)
    mixer = MosaicMixer(modules, smoothing=0.0, responsibility="conditional")
    x = np.random.default_rng(1).normal(size=(20, 4))
    logs = []
    for m in modules:
        w, mu, cov = physical_gmm(m.forward_model)
        joint = np.log(sum(w[k] * multivariate_normal(mu[k], cov[k]).pdf(x)
                           for k in range(len(w))))
        marg = np.log(sum(w[k] * multivariate_normal(mu[k, 1:], cov[k, 1:, 1:]).pdf(x[:, 1:])
                          for k in range(len(w))))
        logs.append(joint - marg)
    logs = np.stack(logs, -1)
    expected = np.exp(logs - logs.max(-1, keepdims=True))
    expected /= expected.sum(-1, keepdims=True)
    xt = torch.from_numpy(x)
    out = mixer(xt[None, :, 0], xt[None, :, 1], xt[None, :, 2:], xt[None, :, 0])
    np.testing.assert_allclose(out.log_likelihoods[0].detach().numpy(), logs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.raw_responsibilities[0].detach().numpy(), expected, rtol=1e-8,
                               atol=1e-12)


def test_low_pass_filter_is_first_order():
    alpha = 0.8
    mixer = two_module_mixer(smoothing=alpha)
    stuck, turning = (0.0, 0.0, 1.0, 5.0), (0.52, 0.02, 1.0, 5.0)
    queries = [stuck] * 5 + [turning] * 40
    x = torch.tensor(queries)[None]
    out = mixer(x[..., 0], x[..., 1], x[..., 2:], x[..., 0])
    raw = expected_responsibilities(mixer, np.array(queries))
    # y_0 = x_0, y_t = alpha y_{t-1} + (1 - alpha) x_t
    y = [raw[0]]
    for t in range(1, len(queries)):
        y.append(alpha * y[-1] + (1 - alpha) * raw[t])
    np.testing.assert_allclose(out.responsibilities[0].detach().numpy(), np.array(y), atol=1e-12)
    # the step response of a first-order low-pass: the error decays as alpha^n
    err = np.abs(out.responsibilities[0, 5:, 1].detach().numpy() - raw[-1, 1])
    ratios = err[1:] / err[:-1]
    np.testing.assert_allclose(ratios[:20], alpha, rtol=1e-6)
    np.testing.assert_allclose(out.responsibilities[0].sum(-1).detach().numpy(), 1.0, atol=1e-12)


def test_low_pass_on_log_likelihoods_is_first_order():
    """filter_domain="log_likelihood": softmax of the exponentially smoothed scipy
    log-densities; the raw responsibilities stay eq. 13."""
    alpha = 0.9
    mixer = two_module_mixer(smoothing=alpha, filter_domain="log_likelihood")
    stuck, turning = (0.0, 0.0, 1.0, 5.0), (0.52, 0.02, 1.0, 5.0)
    queries = [stuck] * 5 + [turning] * 40
    x = torch.tensor(queries)[None]
    out = mixer(x[..., 0], x[..., 1], x[..., 2:], x[..., 0])
    logs = np.stack([scipy_mixture_pdf_log(m.forward_model, np.array(queries))
                     for m in mixer.internal_models], -1)                  # (T, 2)
    smoothed = [logs[0]]
    for t in range(1, len(queries)):
        smoothed.append(alpha * smoothed[-1] + (1 - alpha) * logs[t])
    smoothed = np.array(smoothed)
    expected = np.exp(smoothed - smoothed.max(-1, keepdims=True))
    expected /= expected.sum(-1, keepdims=True)
    np.testing.assert_allclose(out.responsibilities[0].detach().numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(out.raw_responsibilities[0].detach().numpy(),
                               expected_responsibilities(mixer, np.array(queries)), atol=1e-12)
    # evidence accumulates: after the switch the filtered log-odds move as alpha^n
    gap = smoothed[:, 1] - smoothed[:, 0]
    final = logs[-1, 1] - logs[-1, 0]
    np.testing.assert_allclose((gap[6:25] - final) / (gap[5:24] - final), alpha, rtol=1e-9)


def test_log_likelihood_floor_bounds_one_outlier():
    """One step far below the best module moves the filtered log-odds by at most
    (1 - alpha) * LOG_LIKELIHOOD_FLOOR, and a step where every module is -inf gives no NaN."""
    from torchmosaic.mosaic import LOG_LIKELIHOOD_FLOOR

    alpha = 0.9
    mixer = two_module_mixer(smoothing=alpha, filter_domain="log_likelihood")
    log_lik = torch.zeros(1, 12, 2)
    log_lik[0, 3, 1] = -1e9
    log_lik[0, 6] = -torch.inf
    resp = mixer.filtered_responsibilities(log_lik)
    gap = (1 - alpha) * LOG_LIKELIHOOD_FLOOR * alpha ** torch.arange(3.0)
    expected = torch.sigmoid(-gap)                       # module 1 at steps 3, 4, 5
    torch.testing.assert_close(resp[0, 3:6, 1], expected, rtol=1e-9, atol=1e-300)
    assert torch.isfinite(resp).all()
    torch.testing.assert_close(resp.sum(-1), torch.ones(1, 12))
    with pytest.raises(ValueError, match="filter_domain"):
        MosaicMixer(list(mixer.internal_models), filter_domain="evidence")
    # a spec saved before the option existed rebuilds the paper's filter
    spec = mixer.spec()
    assert spec["filter_domain"] == "log_likelihood"
    del spec["filter_domain"]
    assert MosaicMixer.from_spec(spec).filter_domain == "responsibility"


def test_blended_command_is_eq14_with_gmr_and_compensation():
    modules = random_models(2, differences=True, inputs="all")    # the paper's GMR, as gmr's
    mixer = MosaicMixer(modules, smoothing=0.0, action_offset=[0.25, 0.0])
    rng = np.random.default_rng(2)
    q = rng.normal(size=(7, 4))                       # s_t, s*_{t+1}, tau_prev, grip_prev
    s_prev = rng.normal(size=7)
    commands = []
    for m in modules:
        w, mu, cov = physical_gmm(m.inverse_model)
        ref = RefGMM(n_components=len(w), priors=w, means=mu, covariances=cov)
        commands.append(ref.predict(np.arange(4), q))
        ours = m.inverse_model.command(*(torch.from_numpy(c) for c in (q[:, 0], q[:, 1])),
                                       torch.from_numpy(q[:, 2:])).detach().numpy()
        np.testing.assert_allclose(ours, commands[-1], rtol=1e-8, atol=1e-10)
    commands = np.stack(commands, 1)                  # (N, K, 2)
    x_fwd = np.stack([q[:, 0], s_prev, q[:, 2], q[:, 3]], -1)
    logs = []
    for m in modules:
        w, mu, cov = physical_gmm(m.forward_model)
        logs.append(np.log(sum(w[k] * multivariate_normal(mu[k], cov[k]).pdf(x_fwd)
                               for k in range(len(w)))))
    logs = np.stack(logs, -1)
    lam = np.exp(logs - logs.max(-1, keepdims=True))
    lam /= lam.sum(-1, keepdims=True)
    expected = (lam[..., None] * commands).sum(1) + np.array([0.25, 0.0])
    t = {k: torch.from_numpy(v) for k, v in
         {"s": q[:, 0], "sp": s_prev, "a": q[:, 2:], "sn": q[:, 1]}.items()}
    out = mixer(t["s"][None], t["sp"][None], t["a"][None], t["sn"][None])
    np.testing.assert_allclose(out.actions[0].detach().numpy(), expected, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out.module_actions[0].detach().numpy(), commands, rtol=1e-8,
                               atol=1e-10)


def test_forward_model_likelihood_and_prediction_against_references():
    model = random_models(3)[0].forward_model
    w, mu, cov = physical_gmm(model)
    x = np.random.default_rng(3).normal(size=(30, 4))
    ref = np.log(sum(w[k] * multivariate_normal(mu[k], cov[k]).pdf(x) for k in range(len(w))))
    xt = torch.from_numpy(x)
    ours = model.log_likelihood(xt[:, 0], xt[:, 1], xt[:, 2:]).detach().numpy()
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-10)
    gmr = RefGMM(n_components=len(w), priors=w, means=mu, covariances=cov)
    mean, var = model.predict(xt[:, 1], xt[:, 2:])
    np.testing.assert_allclose(mean.detach().numpy(), gmr.predict(np.array([1, 2, 3]),
                                                                  x[:, 1:])[:, 0], rtol=1e-8,
                               atol=1e-10)
    assert (var > 0).all()


# ---------------------------------------------------------------------------------------
# online step == batched forward
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("responsibility", ["joint", "conditional"])
@pytest.mark.parametrize("hard_switch", [False, True])
@pytest.mark.parametrize("desired_given", [True, False])
@pytest.mark.parametrize("filter_domain", ["responsibility", "log_likelihood"])
@pytest.mark.usefixtures("online_backend")
def test_step_equals_batched_forward(responsibility, hard_switch, desired_given, filter_domain):
    modules = random_models(4)
    mixer = MosaicMixer(modules, smoothing=0.7, responsibility=responsibility,
                        hard_switch=hard_switch, action_offset=[0.1, -2.0],
                        filter_domain=filter_domain)
    g = torch.Generator().manual_seed(4)
    b, t = 3, 40                                       # longer than every reference
    s = torch.randn(b, t, generator=g)
    sp = s - 0.05 * torch.rand(b, t, generator=g)
    ap = torch.randn(b, t, 2, generator=g)
    sn = s + 0.05 if desired_given else None
    with torch.no_grad():
        out = mixer(s, sp, ap, sn)
    for i in range(b):
        mixer.reset()
        assert mixer.desired_state is None
        for n in range(t):
            action, resp = mixer.step(s[i, n], float(sp[i, n]), ap[i, n],
                                      None if sn is None else sn[i, n])
            np.testing.assert_allclose(action.detach().numpy(), out.actions[i, n].detach().numpy(), rtol=1e-9,
                                       atol=1e-10)
            # the s*_{t+1} the step fed its inverse models, as the batched path used it
            np.testing.assert_allclose(mixer.desired_state.numpy(),
                                       out.s_next_desired[i, n].reshape(1).numpy(),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(resp.detach().numpy(), out.responsibilities[i, n].detach().numpy(),
                                       atol=1e-11)
    if hard_switch:
        assert set(out.responsibilities.unique().tolist()) <= {0.0, 1.0}


@pytest.mark.parametrize("argument,channel", [("s_t", 0), ("s_prev", 0), ("a_prev", 1),
                                              ("s_next_desired", 0)])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("filter_domain", ["responsibility", "log_likelihood"])
def test_step_rejects_non_finite_input_and_keeps_its_state(argument, channel, bad,
                                                           filter_domain, monkeypatch):
    """A NaN or inf in any argument raises a ValueError naming it and the channel, before
    the state changes: skipping the sample, the steps after it equal the batched torch path
    (and a mixer that never saw it) on the finite samples alone."""
    task = Task("rig", ("cap_angle",), ("torque", "grip"))
    mixer = MosaicMixer(random_models(6), smoothing=0.7, filter_domain=filter_domain,
                        desired="reference", task=task)
    clean = mixer.with_options()
    g = torch.Generator().manual_seed(6)
    t = 12
    s = torch.randn(1, t, generator=g)
    sp = s - 0.05 * torch.rand(1, t, generator=g)
    ap = torch.randn(1, t, 2, generator=g)
    sn = s + 0.05 if argument == "s_next_desired" else None
    with torch.no_grad():
        reference = mixer(s, sp, ap, sn)
    for _ in online_backends(monkeypatch, mixer, clean):  # the compiled step and numpy's
        mixer.reset()
        clean.reset()
        name = task.state_names[channel] if argument != "a_prev" else task.action_names[channel]
        for n in range(t):
            args = {"s_t": float(s[0, n]), "s_prev": float(sp[0, n]), "a_prev": ap[0, n].clone(),
                    "s_next_desired": None if sn is None else float(sn[0, n])}
            if n in (0, 5):                                  # the first step, and one mid-way
                poisoned = dict(args)
                if argument == "a_prev":
                    poisoned["a_prev"] = args["a_prev"].clone()
                    poisoned["a_prev"][channel] = bad
                else:
                    poisoned[argument] = bad
                with pytest.raises(ValueError, match=rf"step: {argument} channel {channel} "
                                                     rf"\('{name}'\) is -?(nan|inf).*unchanged"):
                    mixer.step(**poisoned)
                assert mixer.desired_state is None      # no plan from a rejected step
            action, resp = mixer.step(**args)
            action_clean, resp_clean = clean.step(**args)
            assert torch.equal(action, action_clean) and torch.equal(resp, resp_clean)
            np.testing.assert_allclose(action.numpy(), reference.actions[0, n].numpy(),
                                       rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(resp.numpy(), reference.responsibilities[0, n].numpy(),
                                       atol=1e-11)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.usefixtures("online_backend")
def test_step_rejects_input_whose_square_overflows():
    """Finite, but too large for the quadratic features: rejected too, by channel."""
    mixer = MosaicMixer(random_models(6), smoothing=0.7, desired="constant")
    mixer.reset()
    with pytest.raises(ValueError, match=r"a_prev channel 0 \('a0'\) is 1e\+200, too large"):
        mixer.step(0.1, 0.0, (1e200, 0.0))
    action, _ = mixer.step(0.1, 0.0, (1.0, 0.0))
    assert torch.isfinite(action).all()


def test_rollout_feeds_back_its_own_actions():
    """rollout() (online step path) equals the batched torch path run on growing prefixes
    whose previous actions are the generated ones."""
    mixer = MosaicMixer(random_models(11), smoothing=0.6, action_offset=[0.02, 0.5])

    class Seg:
        pass

    g = torch.Generator().manual_seed(11)
    segments = []
    for n in (9, 12):
        seg = Seg()
        seg.angle = torch.rand(n, generator=g).cumsum(0) * 0.1
        seg.torque = torch.randn(n, generator=g)
        seg.grip = torch.randn(n, generator=g)
        segments.append(seg)
    seq = _sequences_of(segments)
    generated = rollout(mixer, seq)
    for b, n in enumerate(seq.mask.sum(1).tolist()):
        a_prev = seq.a_prev[b:b + 1, :n].clone()
        for t in range(n):
            with torch.no_grad():
                out = mixer(seq.s_t[b:b + 1, :t + 1], seq.s_prev[b:b + 1, :t + 1],
                            a_prev[:, :t + 1], seq.s_next[b:b + 1, :t + 1])
            if t + 1 < n:
                a_prev[0, t + 1] = out.actions[0, t]
            torch.testing.assert_close(generated[b, t], out.actions[0, t], rtol=1e-9,
                                       atol=1e-10)
        assert (generated[b, n:] == 0).all()
    rmse, per_channel = action_rmse(mixer, seq, mode="rollout")
    err = (generated - seq.a_t)[seq.mask] / mixer.action_scale
    assert rmse == pytest.approx(float(err.pow(2).mean().sqrt()))
    assert len(per_channel) == 2
    with pytest.raises(ValueError, match="mode"):
        action_rmse(mixer, seq, mode="free")


def test_default_desired_follows_reference_velocity():
    modules = random_models(5)
    mixer = MosaicMixer(modules, smoothing=0.0, desired="reference")
    s = torch.zeros(1, 30)
    a = torch.zeros(1, 30, 2)
    out = mixer(s, s, a)
    cols = []
    for m in modules:
        angle = m.reference[:, 0].numpy()
        step = np.diff(angle)                       # increment from sample n to n + 1
        cols.append([step[min(n, len(step) - 1)] for n in range(30)])
    expected = (out.responsibilities[0].detach().numpy() * np.array(cols).T).sum(-1)
    np.testing.assert_allclose(out.s_next_desired[0].detach().numpy(), expected, atol=1e-12)
    mixer_constant = MosaicMixer(modules, desired="constant", desired_velocity=2.0, dt=0.01)
    out = mixer_constant(s + 1.0, s, a)
    torch.testing.assert_close(out.s_next_desired, s + 1.02)


def test_progress_desired_follows_the_reference_by_angle():
    """desired="progress": each module's reference increment at the reference angle the cap
    has reached (numpy.interp on the monotone reference), none below the onset, and the
    online step gives the same commands as the batched path."""
    from torchmosaic.mosaic import PROGRESS_ONSET

    modules = random_models(6)
    for m in modules:  # references that stay put, then move: the demonstrations' shape
        n = m.reference.shape[0]
        angle = torch.cat([torch.zeros(n // 3), torch.linspace(0.0, 1.5, n - n // 3) ** 1.5])
        m.reference[:, 0] = angle.to(m.reference)
    mixer = MosaicMixer(modules, smoothing=0.5, desired="progress")
    g = torch.Generator().manual_seed(6)
    s = torch.cat([torch.zeros(1, 5), torch.rand(1, 25, generator=g).cumsum(1) * 0.08], 1)
    a = torch.randn(1, 30, 2, generator=g)
    with torch.no_grad():
        out = mixer(s, s - 0.01, a)
    columns = []
    for m in modules:
        angle = m.reference[:, 0].numpy()
        inc = np.append(np.diff(angle), np.diff(angle)[-1])
        keep = np.r_[True, angle[1:] > angle[:-1]] & (angle >= PROGRESS_ONSET)
        x = np.r_[0.0, PROGRESS_ONSET * (1 - 1e-6), angle[keep]]
        y = np.r_[0.0, 0.0, np.clip(inc[keep], 0, None)]
        columns.append(np.interp(s[0].numpy(), x, y))
    expected = s[0].numpy() + (out.responsibilities[0].numpy() * np.array(columns).T).sum(-1)
    np.testing.assert_allclose(out.s_next_desired[0].numpy(), expected, atol=1e-12)
    assert np.all(out.s_next_desired[0, :5].numpy() == 0.0)  # a stuck cap is asked to stay
    mixer.reset()
    for n in range(30):
        action, _ = mixer.step(s[0, n], float(s[0, n] - 0.01), a[0, n])
        np.testing.assert_allclose(action.numpy(), out.actions[0, n].numpy(), rtol=1e-9,
                                   atol=1e-10)


def test_missing_reference_needs_desired():
    mixer = two_module_mixer()
    with pytest.raises(ValueError, match="no reference trajectory"):
        mixer(torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1, 3, 2))


# ---------------------------------------------------------------------------------------
# numerics
# ---------------------------------------------------------------------------------------

@pytest.mark.usefixtures("online_backend")
def test_underflowing_likelihoods_give_no_nan():
    mixer = two_module_mixer(smoothing=0.5)
    far = torch.tensor([[[1e4, -1e4, 1e3, 5e3]] * 3])            # every density underflows
    out = mixer(far[..., 0], far[..., 1], far[..., 2:], far[..., 0])
    assert torch.isfinite(out.log_likelihoods).all()
    assert (out.log_likelihoods < -1e6).all()
    assert torch.isfinite(out.responsibilities).all()
    torch.testing.assert_close(out.responsibilities.sum(-1), torch.ones(1, 3))
    assert torch.isfinite(out.actions).all()
    # pdfs themselves are exactly zero here: a plain eq. 13 would be 0/0
    assert float(torch.exp(out.log_likelihoods.detach()).max()) == 0.0
    mixer.reset()
    for _ in range(3):
        action, resp = mixer.step(1e4, -1e4, (1e3, 5e3), 1e4)
        assert torch.isfinite(action).all() and torch.isfinite(resp).all()
        assert abs(float(resp.sum()) - 1.0) < 1e-12


@pytest.mark.usefixtures("online_backend")
def test_online_step_when_one_inverse_model_is_far_from_the_query():
    """Module 1's inverse components all underflow relative to module 0's: the online path
    must fall back to per-module normalization and still give module 1's GMR command."""
    modules = random_models(9, differences=False, reference=False)
    far = modules[1].inverse_model.gmm
    shifted = GaussianMixture.from_parameters(far.weights.detach(), far.means.detach() + 60.0,
                                              far.covariances.detach())
    modules[1] = InternalModel(modules[1].forward_model, InverseModel(shifted, differences=False,
                               loc=modules[1].inverse_model.loc,
                               scale=modules[1].inverse_model.scale))
    mixer = MosaicMixer(modules, smoothing=0.0)
    x = torch.zeros(1, 1, 4)
    with torch.no_grad():
        out = mixer(x[..., 0], x[..., 1], x[..., 2:], x[..., 0])
    assert torch.isfinite(out.module_actions).all()
    mixer.reset()
    commands = mixer._fast.command_at(np.zeros(4))
    np.testing.assert_allclose(commands, out.module_actions[0, 0].numpy(), rtol=1e-8, atol=1e-9)


def test_invalid_mixer_options():
    modules = random_models(6)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        MosaicMixer(modules, smoothing=1.0)
    with pytest.raises(ValueError, match="responsibility"):
        MosaicMixer(modules, responsibility="posterior")
    with pytest.raises(ValueError, match="at least one"):
        MosaicMixer([])


# ---------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------

def _segments(kind: str, n: int, seed: int):
    """Toy cycles: 'stuck then slip' (high torque) or 'free turning' (low torque)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = np.arange(120) / 100.0
        if kind == "stiff":
            torque = np.minimum(3.0 * t, 2.0) + 0.01 * rng.normal(size=t.size)
            angle = np.cumsum(np.where(torque > 1.9, 0.015, 0.0)) + 0.0005 * rng.normal(size=t.size)
            grip = 20 * torque + 2 + 0.1 * rng.normal(size=t.size)
        else:
            torque = np.minimum(1.0 * t, 0.4) + 0.01 * rng.normal(size=t.size)
            angle = np.cumsum(np.where(torque > 0.1, 0.02, 0.0)) + 0.0005 * rng.normal(size=t.size)
            grip = 8 * torque + 2 + 0.1 * rng.normal(size=t.size)

        class Seg:
            pass

        seg = Seg()
        seg.angle, seg.torque, seg.grip = (torch.from_numpy(v) for v in (angle, torque, grip))
        out.append(seg)
    return out


def _rows(segments):
    fwd, inv = [], []
    for seg in segments:
        s, tau, f = seg.angle, seg.torque, seg.grip
        fwd.append(torch.stack([s[1:], s[:-1], tau[:-1], f[:-1]], -1))
        inv.append(torch.stack([s[1:-1], s[2:], tau[:-2], f[:-2], tau[1:-1], f[1:-1]], -1))
    return torch.cat(fwd), torch.cat(inv)


def test_bic_selects_planted_number_of_components():
    g = torch.Generator().manual_seed(0)
    centers = torch.tensor([[0.0, 0, 0, 0], [6, 6, 0, 0], [0, 6, 6, 6]])
    x = torch.cat([c + 0.5 * torch.randn(400, 4, generator=g) for c in centers])
    model, bic = fit_forward_model(x, [1, 2, 3, 4, 6], differences=False, max_iter=200)
    assert model.n_components == 3
    assert min(bic, key=bic.get) == 3 and set(bic) == {1, 2, 3, 4, 6}


def test_inverse_reg_covar_applies_to_the_inverse_model_only():
    f, i = _rows(_segments("stiff", 2, 0))
    module, _ = fit_internal_model(f, i, forward_candidates=[2], inverse_candidates=[2],
                                   reg_covar=1e-6, inverse_reg_covar=0.05, max_iter=20)
    assert module.forward_model.gmm.reg_covar == pytest.approx(1e-6)
    assert module.inverse_model.gmm.reg_covar == pytest.approx(0.05)
    # the floor is in the standardized features: every latent variance is at least 0.05
    variances = torch.diagonal(module.inverse_model.gmm.covariances, dim1=-2, dim2=-1)
    assert (variances >= 0.05 - 1e-9).all()


def test_modular_mixer_beats_single_and_fine_tuning_reduces_loss():
    train = {k: _segments(k, 6, i) for i, k in enumerate(("stiff", "free"))}
    test = {k: _segments(k, 3, 10 + i) for i, k in enumerate(("stiff", "free"))}
    modules = []
    for kind in ("stiff", "free"):
        f, i = _rows(train[kind])
        fm, _ = fit_forward_model(f, [2, 4], max_iter=60)
        im, _ = fit_inverse_model(i, [2, 4], max_iter=60)
        modules.append(InternalModel(fm, im))
    f_all, i_all = _rows(train["stiff"] + train["free"])
    single = InternalModel(fit_forward_model(f_all, [2, 4], max_iter=60)[0],
                           fit_inverse_model(i_all, [2, 4], max_iter=60)[0])
    scale = torch.tensor([1.0, 10.0])
    mosaic = MosaicMixer(modules, smoothing=0.5, action_scale=scale)
    one = MosaicMixer([single], smoothing=0.5, action_scale=scale)
    seq = _sequences_of(test["stiff"] + test["free"])
    assert action_rmse(mosaic, seq, mode="teacher")[0] < action_rmse(one, seq, mode="teacher")[0]
    with torch.no_grad():
        out = mosaic(seq.s_t, seq.s_prev, seq.a_prev, seq.s_next)
    mean_resp = (out.responsibilities * seq.mask[..., None]).sum(1) / seq.mask.sum(1)[:, None]
    assert (mean_resp.argmax(-1) == torch.tensor([0, 0, 0, 1, 1, 1])).all()
    train_seq = _sequences_of(train["stiff"] + train["free"])
    losses = fine_tune(mosaic, train_seq, steps=15, lr=1e-3, batch_size=12)
    assert all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < losses[0]


# ---------------------------------------------------------------------------------------
# held-out diagnostics (pipeline.evaluate_heldout)
# ---------------------------------------------------------------------------------------

def test_heldout_breakdown_and_oracle_against_direct_commands():
    """The per-cluster RMSE equals action_rmse on that cluster's sequences, and the oracle
    equals each segment's own inverse model queried directly (InverseModel.command)."""
    from torchmosaic.pipeline import evaluate_heldout

    mixer = MosaicMixer(random_models(5), smoothing=0.5,
                        action_scale=torch.tensor([0.7, 3.0]))
    single = MosaicMixer(random_models(6, sizes=((2, 3),)), action_scale=mixer.action_scale)
    hard = mixer.with_options(hard_switch=True)
    segments = _segments("stiff", 3, seed=1) + _segments("free", 2, seed=2)
    labels = torch.tensor([0, 2, 0, 2, 0])         # cluster 1 has no held-out segment
    seq = _sequences_of(segments)
    result = evaluate_heldout({"mosaic": mixer, "single": single, "hard_switch": hard}, seq,
                              labels)

    errors = []
    for b, n in enumerate(seq.mask.sum(1).tolist()):
        model = mixer.internal_models[int(labels[b])].inverse_model
        with torch.no_grad():
            command = model.command(seq.s_t[b, :n], seq.s_next[b, :n], seq.a_prev[b, :n])
        errors.append(((command - seq.a_t[b, :n]) / mixer.action_scale).numpy())
    errors = np.concatenate(errors)
    assert result["rmse_oracle"]["mosaic"] == pytest.approx(np.sqrt((errors ** 2).mean()),
                                                            rel=1e-10)
    assert set(result["rmse_oracle"]) == {"mosaic"}    # hard switching shares the modules

    for name, ctrl in (("mosaic", mixer), ("single", single), ("hard_switch", hard)):
        per = result["rmse_by_cluster"][name]
        assert per[1] is None and len(per) == 3
        for j in (0, 2):
            expected = action_rmse(ctrl, seq.subset(labels == j), mode="teacher")[0]
            assert per[j] == pytest.approx(expected, rel=1e-10)
        # the pooled RMSE is the sample-weighted mean of the per-cluster squares
        counts = [int(seq.mask[labels == j].sum()) for j in (0, 2)]
        pooled = sum(c * per[j] ** 2 for c, j in zip(counts, (0, 2))) / sum(counts)
        assert result["rmse"][name] == pytest.approx(np.sqrt(pooled), rel=1e-10)
    assert set(result["module_accuracy"]) == {"mosaic", "hard_switch"}


@pytest.mark.usefixtures("online_backend")
@pytest.mark.parametrize("copy_with", ["pickle", "deepcopy"])
def test_a_copied_mixer_steps_on_from_where_the_original_was(copy_with):
    """Pickling or copying a mixer mid-episode (a worker process, a saved policy) carries
    the filter and the step counter but not the compiled snapshot; the copy takes its own
    and gives the original's next actions."""
    import copy
    import pickle

    mixer = MosaicMixer(random_models(6), smoothing=0.9, desired="reference")
    g = torch.Generator().manual_seed(6)
    queries = torch.randn(12, 4, generator=g).tolist()
    mixer.reset()
    for q in queries[:5]:
        mixer.step(q[0], q[1], q[2:])
    twin = pickle.loads(pickle.dumps(mixer)) if copy_with == "pickle" else copy.deepcopy(mixer)
    for q in queries[5:]:
        a, r = mixer.step(q[0], q[1], q[2:])
        b, s = twin.step(q[0], q[1], q[2:])
        torch.testing.assert_close(b, a, rtol=0, atol=0)
        torch.testing.assert_close(s, r, rtol=0, atol=0)


def test_the_step_runs_compiled_where_the_kernel_builds_and_numpy_where_it_does_not(
        monkeypatch):
    """The snapshot holds the C++ step where it is built (a machine with a compiler, CI's),
    and none under TORCHMOSAIC_NO_EXT=1 or a failed build; the numpy path then steps."""
    from torchmosaic.mosaic import online

    mixer = MosaicMixer(random_models(6))
    paths = []
    for backend in online_backends(monkeypatch, mixer):
        mixer.reset()
        paths.append((backend, mixer._fast.kernel is not None))
        assert torch.isfinite(mixer.step(0.1, 0.0, (0.2, 1.0))[0]).all()
    assert paths[-1] == ("numpy", False)
    if online.step_extension() is not None:
        assert paths[0] == ("compiled", True)


@pytest.mark.usefixtures("online_backend")
def test_progress_without_a_reference_is_a_value_error_on_either_path():
    """``desired="progress"`` reads each module's reference; a module without one is a
    ValueError naming it on the compiled step as on the numpy one (not NaN actions)."""
    mixer = MosaicMixer(random_models(9, reference=False), desired="progress")
    mixer.reset()
    with pytest.raises(ValueError, match="without a reference"):
        mixer.step(0.1, 0.0, (0.0, 0.0))


@pytest.mark.usefixtures("online_backend")
def test_the_robot_policy_plans_the_mixers_desired_speed():
    """robot.controller.MixerPolicy.planned_speed is the speed of the mixer's desired next
    state: desired_velocity under desired="constant", whatever the state; the progress
    reference's speed at the angle reached under "progress" (held still before its onset)."""
    from torchmosaic.robot.controller import MixerPolicy

    policy = MixerPolicy(MosaicMixer(random_models(8), desired="constant",
                                     desired_velocity=1.3, dt=0.01))
    policy.reset()
    assert policy.planned_speed(0.0) == 0.0                     # no step yet: no plan
    for s in (0.0, 0.4, 1.1):
        policy.step(s, s - 0.01, np.array([0.2, 10.0]), 0.0)
        assert policy.planned_speed(s) == pytest.approx(1.3, rel=1e-12)
    ramps = []   # references that turn at 0.6, 1.0 and 1.4 rad/s (0.006-0.014 rad per step)
    for j, m in enumerate(random_models(8, reference=False)):
        angle = torch.arange(150, dtype=torch.float64) * (0.006 + 0.004 * j)
        ref = torch.stack([angle, torch.ones_like(angle), 10 * torch.ones_like(angle)], -1)
        ramps.append(InternalModel(m.forward_model, m.inverse_model, ref, name=m.name))
    mixer = MosaicMixer(ramps, desired="progress", dt=0.01)
    policy = MixerPolicy(mixer)
    policy.reset()
    _, weights = policy.step(0.0, 0.0, np.array([0.2, 10.0]), 0.0)
    assert policy.planned_speed(0.0) == 0.0                     # a cap that has not moved
    s = 0.3
    _, weights = policy.step(s, s - 0.01, np.array([0.2, 10.0]), 0.0)
    expected = sum(w * v for w, v in zip(weights, (0.6, 1.0, 1.4)))
    assert 0.6 <= expected <= 1.4
    assert policy.planned_speed(s) == pytest.approx(expected, rel=1e-9)
