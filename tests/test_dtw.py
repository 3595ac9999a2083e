"""Tests for torchmosaic.dtw against brute force, tslearn and dtaidistance."""

from __future__ import annotations

import dataclasses
import importlib
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

# the package exports a function named dtw, which shadows the submodule attribute
tdtw = importlib.import_module("torchmosaic.dtw")


with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from tslearn.barycenters import softdtw_barycenter
    from tslearn.metrics import dtw as ts_dtw
    from tslearn.metrics import dtw_path as ts_dtw_path
    from tslearn.metrics import soft_dtw as ts_soft_dtw
    from tslearn.metrics import soft_dtw_alignment as ts_alignment
    from tslearn.metrics import soft_dtw_normalized as ts_soft_dtw_normalized

BACKENDS = ["torch", pytest.param("cpp", marks=pytest.mark.skipif(
    not tdtw.kernel_available(), reason="C++ kernel not built"))]
GAMMAS = [1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0, 1000.0]


def _rng(seed=0):
    return np.random.default_rng(seed)


def _pad(arrays):
    """list of (T_i, D) numpy arrays -> padded float64 tensor with NaN padding, lengths."""
    t = max(a.shape[0] for a in arrays)
    out = torch.full((len(arrays), t, arrays[0].shape[1]), float("nan"), dtype=torch.float64)
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = torch.from_numpy(a)
    return out, torch.tensor([a.shape[0] for a in arrays])


# ----------------------------------------------------------------- brute force


def _paths(n, m):
    """All monotone alignment paths from (0, 0) to (n-1, m-1)."""
    out = []

    def walk(path):
        i, j = path[-1]
        if (i, j) == (n - 1, m - 1):
            out.append(list(path))
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < n and j + dj < m:
                walk(path + [(i + di, j + dj)])

    walk([(0, 0)])
    return out


def _brute(x, y, gamma):
    """Soft-DTW value and expected alignment matrix by enumerating every path."""
    cost = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    paths = _paths(len(x), len(y))
    totals = np.array([sum(cost[i, j] for i, j in p) for p in paths])
    z = -totals / gamma
    zmax = z.max()
    lse = zmax + math.log(np.exp(z - zmax).sum())
    prob = np.exp(z - lse)
    e = np.zeros_like(cost)
    for p, w in zip(paths, prob):
        for i, j in p:
            e[i, j] += w
    return -gamma * lse, e, cost


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_soft_dtw_matches_brute_force(gamma, backend):
    rng = _rng(1)
    for n, m in ((2, 3), (3, 3), (4, 3), (3, 5)):
        x, y = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
        value, e, _ = _brute(x, y, gamma)
        xt = torch.tensor(x)[None].requires_grad_(True)
        yt = torch.tensor(y)[None].requires_grad_(True)
        v = tdtw.soft_dtw(xt, yt, gamma=gamma, backend=backend)
        v.sum().backward()
        assert v.item() == pytest.approx(value, rel=1e-10, abs=1e-10)
        # d/dx_i = 2 sum_j E_ij (x_i - y_j)
        gx = 2 * (e.sum(1)[:, None] * x - e @ y)
        gy = 2 * (e.sum(0)[:, None] * y - e.T @ x)
        np.testing.assert_allclose(xt.grad[0].numpy(), gx, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(yt.grad[0].numpy(), gy, rtol=1e-8, atol=1e-9)
        length = tdtw.soft_path_length(xt, yt, gamma=gamma, backend=backend)
        assert length.item() == pytest.approx(e.sum(), rel=1e-9)


# ----------------------------------------------------------------- tslearn


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", [1e-2, 0.1, 1.0, 10.0])
def test_soft_dtw_values_and_gradients_match_tslearn(gamma, backend):
    rng = _rng(2)
    xs = [rng.normal(size=(int(rng.integers(5, 30)), 3)) for _ in range(6)]
    ys = [rng.normal(size=(int(rng.integers(5, 30)), 3)) for _ in range(6)]
    x, xl = _pad(xs)
    y, yl = _pad(ys)
    x.requires_grad_(True)
    y.requires_grad_(True)
    weights = torch.arange(1.0, 7.0, dtype=torch.float64)
    v = tdtw.soft_dtw(x, y, gamma=gamma, x_lengths=xl, y_lengths=yl, backend=backend)
    (v * weights).sum().backward()
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        e, value = ts_alignment(xa, ya, gamma=gamma)
        assert v[b].item() == pytest.approx(value, rel=1e-10, abs=1e-10)
        assert ts_soft_dtw(xa, ya, gamma=gamma) == pytest.approx(value, rel=1e-12)
        gx = 2 * (e.sum(1)[:, None] * xa - e @ ya) * weights[b].item()
        gy = 2 * (e.sum(0)[:, None] * ya - e.T @ xa) * weights[b].item()
        np.testing.assert_allclose(x.grad[b, : len(xa)].numpy(), gx, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(y.grad[b, : len(ya)].numpy(), gy, rtol=1e-8, atol=1e-10)
        assert torch.all(x.grad[b, len(xa):] == 0) and torch.all(y.grad[b, len(ya):] == 0)


def test_gradient_matches_tslearn_softdtw_class():
    from tslearn.metrics import SoftDTW
    from tslearn.metrics.softdtw_variants import SquaredEuclidean

    rng = _rng(3)
    x, y = rng.normal(size=(17, 3)), rng.normal(size=(23, 3))
    cost = SquaredEuclidean(x, y)
    sdtw = SoftDTW(cost, gamma=0.1)
    value = sdtw.compute()
    grad_x = cost.jacobian_product(sdtw.grad())
    xt = torch.tensor(x)[None].requires_grad_(True)
    v = tdtw.soft_dtw(xt, torch.tensor(y)[None], gamma=0.1)
    v.backward()
    assert v.item() == pytest.approx(value, rel=1e-10)
    np.testing.assert_allclose(xt.grad[0].numpy(), grad_x, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_band_matches_tslearn(backend):
    rng = _rng(4)
    for n, m, r in ((12, 12, 2), (10, 16, 1), (16, 9, 3), (8, 8, 0)):
        x, y = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
        kw = dict(global_constraint="sakoe_chiba", sakoe_chiba_radius=r)
        xt, yt = torch.tensor(x)[None], torch.tensor(y)[None].requires_grad_(True)
        v = tdtw.soft_dtw(xt, yt, gamma=0.5, band=r, backend=backend)
        v.backward()
        e, value = ts_alignment(x, y, gamma=0.5, **kw)
        assert v.item() == pytest.approx(value, rel=1e-10)
        gy = 2 * (e.sum(0)[:, None] * y - e.T @ x)
        np.testing.assert_allclose(yt.grad[0].numpy(), gy, rtol=1e-8, atol=1e-10)
        d = tdtw.dtw(xt, yt.detach(), band=r, backend=backend)
        assert d.item() == pytest.approx(ts_dtw(x, y, **kw), rel=1e-12, abs=1e-9)


# ----------------------------------------------------------------- gradcheck, limits, stability


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", [1e-3, 0.1, 10.0, 1000.0])
def test_gradcheck_float64(gamma, backend):
    gen = torch.Generator().manual_seed(5)
    x = torch.randn(2, 5, 2, dtype=torch.float64, generator=gen).requires_grad_(True)
    y = torch.randn(2, 6, 2, dtype=torch.float64, generator=gen).requires_grad_(True)
    xl, yl = torch.tensor([5, 3]), torch.tensor([4, 6])

    def fn(a, b):
        return tdtw.soft_dtw(a, b, gamma=gamma, x_lengths=xl, y_lengths=yl, backend=backend)

    # at gamma=1e-3 the curvature is ~1/gamma, so finite differences need a small step
    eps = 1e-8 if gamma < 0.01 else 1e-6
    assert torch.autograd.gradcheck(fn, (x, y), eps=eps, atol=1e-5, rtol=1e-3)


def test_gamma_to_zero_approaches_dtw():
    rng = _rng(6)
    x, y = rng.normal(size=(20, 3)), rng.normal(size=(25, 3))
    xt, yt = torch.tensor(x)[None], torch.tensor(y)[None]
    exact = ts_dtw(x, y) ** 2
    gaps = []
    for gamma in (1.0, 0.1, 0.01, 1e-3, 1e-4):
        gap = exact - tdtw.soft_dtw(xt, yt, gamma=gamma).item()
        # softmin <= min, and min - softmin <= gamma * log(number of paths)
        assert -1e-9 <= gap <= gamma * (20 + 25) * math.log(3) + 1e-9
        gaps.append(gap)
    assert gaps[-1] < 1e-3
    assert all(a >= b for a, b in zip(gaps, gaps[1:]))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_stable_for_extreme_gamma_and_scales(gamma, backend):
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(3, 40, 3, dtype=torch.float64, generator=gen)
    y = torch.randn(3, 30, 3, dtype=torch.float64, generator=gen)
    x[..., 1] *= 1e4  # badly scaled feature
    x.requires_grad_(True)
    v = tdtw.soft_dtw(x, y, gamma=gamma, backend=backend)
    v.sum().backward()
    assert torch.isfinite(v).all() and torch.isfinite(x.grad).all()
    d = tdtw.soft_dtw_divergence(x.detach(), y, gamma=gamma, backend=backend)
    assert torch.isfinite(d).all() and (d >= 0).all()


# ----------------------------------------------------------------- exact DTW


@pytest.mark.parametrize("backend", BACKENDS)
def test_dtw_matches_tslearn_and_dtaidistance(backend):
    from dtaidistance import dtw as dd_dtw
    from dtaidistance import dtw_ndim

    rng = _rng(8)
    xs = [rng.normal(size=(int(rng.integers(2, 40)), 3)) for _ in range(8)]
    ys = [rng.normal(size=(int(rng.integers(2, 40)), 3)) for _ in range(8)]
    x, xl = _pad(xs)
    y, yl = _pad(ys)
    d = tdtw.dtw(x, y, x_lengths=xl, y_lengths=yl, backend=backend)
    lengths = tdtw.dtw_path_length(x, y, x_lengths=xl, y_lengths=yl, backend=backend)
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        assert abs(d[b].item() - ts_dtw(xa, ya)) <= 1e-9
        assert abs(d[b].item() - dtw_ndim.distance(xa, ya)) <= 1e-9
        assert lengths[b].item() == len(ts_dtw_path(xa, ya)[0])
        # 1-D series against dtaidistance's C implementation
        a1, b1 = xa[:, 0].copy(), ya[:, 0].copy()
        d1 = tdtw.dtw(torch.tensor(a1)[None, :, None], torch.tensor(b1)[None, :, None],
                      backend=backend)
        assert abs(d1.item() - dd_dtw.distance_fast(a1, b1)) <= 1e-9


def test_dtw_path_matches_tslearn():
    rng = _rng(9)
    xs = [rng.normal(size=(int(rng.integers(2, 20)), 2)) for _ in range(4)]
    ys = [rng.normal(size=(int(rng.integers(2, 20)), 2)) for _ in range(4)]
    x, xl = _pad(xs)
    y, yl = _pad(ys)
    d, paths = tdtw.dtw(x, y, x_lengths=xl, y_lengths=yl, return_path=True)
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        ref_path, ref = ts_dtw_path(xa, ya)
        assert d[b].item() == pytest.approx(ref, rel=1e-12)
        assert paths[b].tolist() == [list(p) for p in ref_path]


# ----------------------------------------------------------------- padding, divergence


@pytest.mark.parametrize("backend", BACKENDS)
def test_padded_and_unpadded_batches_agree(backend):
    rng = _rng(10)
    xs = [rng.normal(size=(int(rng.integers(3, 25)), 2)) for _ in range(5)]
    ys = [rng.normal(size=(int(rng.integers(3, 25)), 2)) for _ in range(5)]
    x, xl = _pad(xs)  # NaN padding must not leak
    y, yl = _pad(ys)
    x.requires_grad_(True)
    v = tdtw.soft_dtw(x, y, gamma=0.3, x_lengths=xl, y_lengths=yl, backend=backend)
    v.sum().backward()
    assert torch.isfinite(x.grad).all()
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        xb = torch.tensor(xa)[None].requires_grad_(True)
        vb = tdtw.soft_dtw(xb, torch.tensor(ya)[None], gamma=0.3, backend=backend)
        vb.backward()
        assert v[b].item() == pytest.approx(vb.item(), rel=1e-12, abs=1e-12)
        torch.testing.assert_close(x.grad[b, : len(xa)], xb.grad[0], rtol=1e-10, atol=1e-12)
        assert torch.all(x.grad[b, len(xa):] == 0)
    for fn in (tdtw.dtw, tdtw.dtw_path_length):
        padded = fn(x.detach(), y, x_lengths=xl, y_lengths=yl, backend=backend)
        single = [fn(torch.tensor(a)[None], torch.tensor(c)[None], backend=backend).item()
                  for a, c in zip(xs, ys)]
        np.testing.assert_allclose(padded.numpy(), single, rtol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_divergence_matches_tslearn_normalized(backend):
    rng = _rng(11)
    for _ in range(3):
        x, y = rng.normal(size=(15, 3)), rng.normal(size=(15, 3))
        d = tdtw.soft_dtw_divergence(torch.tensor(x)[None], torch.tensor(y)[None], gamma=0.1,
                                     backend=backend)
        assert d.item() == pytest.approx(ts_soft_dtw_normalized(x, y, gamma=0.1), rel=1e-10)
        assert d.item() >= 0
        same = tdtw.soft_dtw_divergence(torch.tensor(x)[None], torch.tensor(x)[None],
                                        gamma=0.1, backend=backend)
        assert same.item() == 0.0


# ----------------------------------------------------------------- pairwise


@pytest.mark.parametrize("backend", BACKENDS)
def test_pairwise_against_tslearn(backend):
    rng = _rng(12)
    series = [rng.normal(size=(int(rng.integers(5, 20)), 3)) for _ in range(7)]
    tensors = [torch.tensor(s) for s in series]
    n = len(series)
    soft = np.array([[ts_soft_dtw(a, b, gamma=0.1) for b in series] for a in series])
    hard = np.array([[ts_dtw(a, b) for b in series] for a in series])
    soft_len = np.array([[ts_alignment(a, b, gamma=0.1)[0].sum() for b in series]
                         for a in series])
    hard_len = np.array([[len(ts_dtw_path(a, b)[0]) for b in series] for a in series])
    div = soft - 0.5 * (np.diag(soft)[:, None] + np.diag(soft)[None, :])
    np.fill_diagonal(div, 0.0)
    cases = {
        ("soft", None): soft, ("soft", "path"): soft / soft_len,
        ("divergence", None): div, ("divergence", "path"): div / soft_len,
        ("dtw", None): hard, ("dtw", "path"): hard / hard_len,
    }
    for (method, normalize), ref in cases.items():
        out = tdtw.pairwise(tensors, method=method, gamma=0.1, normalize=normalize,
                            backend=backend, chunk_size=5)
        assert out.shape == (n, n)
        assert torch.equal(out, out.T)
        np.testing.assert_allclose(out.numpy(), ref, rtol=1e-10, atol=1e-12)
        if method != "soft":
            assert torch.all(out.diagonal() == 0) and torch.all(out >= 0)
    padded, lengths = _pad(series)
    from_padded = tdtw.pairwise(padded, lengths=lengths, backend=backend)
    torch.testing.assert_close(from_padded, tdtw.pairwise(tensors, backend=backend))


def test_pairwise_defaults_are_path_normalized_divergence():
    rng = _rng(13)
    series = [torch.tensor(rng.normal(size=(int(rng.integers(5, 12)), 2))) for _ in range(4)]
    explicit = tdtw.pairwise(series, method="divergence", gamma=0.1, normalize="path")
    torch.testing.assert_close(tdtw.pairwise(series), explicit, rtol=0, atol=0)


@pytest.mark.skipif(not tdtw.kernel_available(), reason="C++ kernel not built")
def test_cpp_float32_close_to_float64():
    rng = _rng(14)
    series = [torch.tensor(rng.normal(size=(int(rng.integers(150, 250)), 3))) for _ in range(6)]
    ref = tdtw.pairwise(series, method="soft", normalize=None, backend="torch")
    f32 = tdtw.pairwise([s.float() for s in series], method="soft", normalize=None,
                        backend="cpp")
    assert f32.dtype == torch.float32
    np.testing.assert_allclose(f32.double().numpy(), ref.numpy(), rtol=1e-4)
    # the pure-torch float32 path too
    t32 = tdtw.pairwise([s.float() for s in series], method="soft", normalize=None,
                        backend="torch")
    np.testing.assert_allclose(t32.double().numpy(), ref.numpy(), rtol=1e-4)


@pytest.mark.skipif(not tdtw.kernel_available(), reason="C++ kernel not built")
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cpp_inline_exp_log_accuracy(dtype):
    """The kernel's own exp (arguments in [exp_floor, 0]), log (arguments in [1, 3]) and the
    1/x it takes from the log's division, against numpy in float64: a few ulp."""
    ext = tdtw._extension()
    eps = torch.finfo(dtype).eps
    gen = torch.Generator().manual_seed(0)
    floor = tdtw._exp_floor(dtype)
    x = torch.cat([torch.linspace(floor, 0.0, 400_001, dtype=torch.float64),
                   floor * torch.rand(200_000, generator=gen, dtype=torch.float64)]).to(dtype)
    ref = np.exp(x.double().numpy())
    got = ext.cell_math(x.contiguous(), "exp").double().numpy()
    assert np.max(np.abs(got - ref) / ref) < 4 * eps
    y = torch.cat([torch.linspace(1.0, 3.0, 400_001, dtype=torch.float64),
                   1 + 2 * torch.rand(200_000, generator=gen, dtype=torch.float64)]).to(dtype)
    y64 = y.double().numpy()
    ref = np.log(y64)
    got = ext.cell_math(y.contiguous(), "log").double().numpy()
    keep = ref > 0
    assert np.max(np.abs(got - ref)) < 4 * eps
    assert np.max(np.abs(got - ref)[keep] / ref[keep]) < 4 * eps
    got = ext.cell_math(y.contiguous(), "inv").double().numpy()
    assert np.max(np.abs(got * y64 - 1)) < 4 * eps


# ----------------------------------------------------------------- barycenter


def test_barycenter_objective_no_worse_than_tslearn():
    rng = _rng(15)
    base = np.sin(np.linspace(0, 3, 20))[:, None]
    series = [base[np.sort(rng.integers(0, 20, size=int(rng.integers(15, 25))))]
              + 0.05 * rng.normal(size=(1, 1)) for _ in range(5)]
    init = series[0].copy()
    gamma = 0.1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = softdtw_barycenter(series, gamma=gamma, init=init, max_iter=50)
    ref_obj = sum(ts_soft_dtw(ref, s, gamma=gamma) for s in series)
    ours, obj = tdtw.barycenter([torch.tensor(s) for s in series], gamma=gamma,
                                init=torch.tensor(init), max_iter=50, return_objective=True)
    assert ours.shape == init.shape
    ours_obj = sum(ts_soft_dtw(ours.numpy(), s, gamma=gamma) for s in series)
    assert obj == pytest.approx(ours_obj, rel=1e-9)
    assert ours_obj <= ref_obj + 1e-8 * abs(ref_obj)


# ----------------------------------------------------------------- bad input


def test_bad_inputs_raise_clear_errors():
    x = torch.randn(2, 5, 3, dtype=torch.float64)
    y = torch.randn(2, 6, 3, dtype=torch.float64)
    bad = x.clone()
    bad[0, 2, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        tdtw.soft_dtw(bad, y, gamma=0.1)
    bad[0, 2, 1] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        tdtw.dtw(bad, y)
    with pytest.raises(ValueError, match="NaN or inf"):
        tdtw.pairwise([bad[0], y[0]])
    # length 1 is a valid series (tslearn returns its cost; tests/test_dtw_peer_properties.py),
    # length 0 is not
    with pytest.raises(ValueError, match="at least 1"):
        tdtw.soft_dtw(x, y, gamma=0.1, x_lengths=[0, 5])
    with pytest.raises(ValueError, match="at least 1"):
        tdtw.dtw(x, y, y_lengths=[0, 6])
    with pytest.raises(ValueError, match="at least 1"):
        tdtw.pairwise([x[0], y[0, :0]])
    with pytest.raises(ValueError, match="feature dimensions"):
        tdtw.soft_dtw(x, y[..., :2], gamma=0.1)
    with pytest.raises(ValueError, match="feature dimensions"):
        tdtw.pairwise([x[0], y[0, :, :2]])
    for gamma in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="gamma"):
            tdtw.soft_dtw(x, y, gamma=gamma)
        with pytest.raises(ValueError, match="gamma"):
            tdtw.pairwise([x[0], y[0]], method="soft", gamma=gamma)
    with pytest.raises(ValueError, match="gamma"):
        tdtw.soft_dtw_divergence(x, y, gamma=0)
    with pytest.raises(ValueError, match="band"):
        tdtw.soft_dtw(x, y, gamma=0.1, band=-1)
    with pytest.raises(ValueError, match="method"):
        tdtw.pairwise([x[0], y[0]], method="cosine")
    with pytest.raises(ValueError, match="normalize"):
        tdtw.pairwise([x[0], y[0]], normalize="length")
    with pytest.raises(ValueError, match="exceeds the padded length"):
        tdtw.soft_dtw(x, y, gamma=0.1, x_lengths=[6, 5])


# ----------------------------------------------------------------- CUDA


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    rng = _rng(16)
    xs = [rng.normal(size=(int(rng.integers(20, 60)), 3)) for _ in range(6)]
    ys = [rng.normal(size=(int(rng.integers(20, 60)), 3)) for _ in range(6)]
    x, xl = _pad(xs)
    y, yl = _pad(ys)
    results = {}
    for device in ("cpu", "cuda"):
        xd = x.to(device).requires_grad_(True)
        yd = y.to(device).requires_grad_(True)
        v = tdtw.soft_dtw(xd, yd, gamma=0.1, x_lengths=xl, y_lengths=yl, band=10,
                          backend="torch")
        v.sum().backward()
        d = tdtw.dtw(xd.detach(), yd.detach(), x_lengths=xl, y_lengths=yl, backend="torch")
        p = tdtw.pairwise([torch.tensor(s, device=device) for s in xs], backend="torch")
        results[device] = [t.detach().cpu() for t in (v, xd.grad, yd.grad, d, p)]
    for a, b in zip(results["cpu"], results["cuda"]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


# ----------------------------------------------------------------- differentiable path normalization


def _brute_normalized_torch(x, y, gamma):
    """Soft-DTW S and soft path length L = sum_ij E_ij by enumerating every alignment path,
    in differentiable torch ops: x (n, D), y (m, D) -> (S, L), scalars with a graph."""
    n, m = x.shape[0], y.shape[0]
    cost = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    paths = _paths(n, m)
    totals = torch.stack([sum(cost[i, j] for i, j in p) for p in paths])
    z = -totals / gamma
    value = -gamma * torch.logsumexp(z, 0)
    prob = torch.softmax(z, 0)
    onpath = torch.zeros((len(paths), n, m), dtype=x.dtype)
    for k, p in enumerate(paths):
        for i, j in p:
            onpath[k, i, j] = 1.0
    e = (prob[:, None, None] * onpath).sum(0)  # E_ij = sum_paths p(path) [cell on path]
    return value, e.sum()


def _brute_divergence_normalized_torch(x, y, gamma):
    sxy, lxy = _brute_normalized_torch(x, y, gamma)
    sxx, _ = _brute_normalized_torch(x, x, gamma)
    syy, _ = _brute_normalized_torch(y, y, gamma)
    return (sxy - 0.5 * (sxx + syy)) / lxy


_TINY = ((2, 3), (3, 3), (4, 3), (3, 5), (4, 4))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gamma", [1e-2, 0.1, 1.0, 10.0])
@pytest.mark.parametrize("kind", ["soft", "divergence"])
def test_path_normalized_gradient_matches_brute_force(kind, gamma, backend):
    rng = _rng(20)
    xs = [rng.normal(size=(n, 2)) for n, _ in _TINY]
    ys = [rng.normal(size=(m, 2)) for _, m in _TINY]
    x, xl = _pad(xs)  # NaN padding: it must not leak
    y, yl = _pad(ys)
    x.requires_grad_(True)
    y.requires_grad_(True)
    fn = tdtw.soft_dtw if kind == "soft" else tdtw.soft_dtw_divergence
    v = fn(x, y, gamma=gamma, x_lengths=xl, y_lengths=yl, normalize="path", backend=backend)
    weights = torch.linspace(0.5, 2.0, len(_TINY), dtype=torch.float64)
    (v * weights).sum().backward()
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        xt = torch.tensor(xa, requires_grad=True)
        yt = torch.tensor(ya, requires_grad=True)
        if kind == "soft":
            s, length = _brute_normalized_torch(xt, yt, gamma)
            ref = s / length
        else:
            ref = _brute_divergence_normalized_torch(xt, yt, gamma)
        gx, gy = torch.autograd.grad(ref * weights[b], (xt, yt))
        assert v[b].item() == pytest.approx(ref.item(), rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(x.grad[b, : len(xa)].numpy(), gx.numpy(), rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(y.grad[b, : len(ya)].numpy(), gy.numpy(), rtol=1e-8, atol=1e-8)
        assert torch.all(x.grad[b, len(xa):] == 0) and torch.all(y.grad[b, len(ya):] == 0)


@pytest.mark.parametrize("band", [None, 1])
@pytest.mark.parametrize("gamma", [1e-2, 0.1, 1.0, 10.0])
@pytest.mark.parametrize("kind", ["soft", "divergence"])
def test_path_normalized_gradcheck_float64(kind, gamma, band):
    gen = torch.Generator().manual_seed(21)
    x = torch.randn(3, 6, 2, dtype=torch.float64, generator=gen).requires_grad_(True)
    y = torch.randn(3, 5, 2, dtype=torch.float64, generator=gen).requires_grad_(True)
    xl, yl = torch.tensor([6, 3, 4]), torch.tensor([4, 5, 2])
    fn = tdtw.soft_dtw if kind == "soft" else tdtw.soft_dtw_divergence

    def f(a, b):
        return fn(a, b, gamma=gamma, x_lengths=xl, y_lengths=yl, band=band, normalize="path")

    assert torch.autograd.gradcheck(f, (x, y), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_path_normalized_padding_does_not_leak():
    rng = _rng(22)
    xs = [rng.normal(size=(n, 3)) for n in (7, 4, 9)]
    ys = [rng.normal(size=(m, 3)) for m in (5, 8, 3)]
    results = []
    for fill in (float("nan"), 1e6, -3.0):
        x, xl = _pad(xs)
        y, yl = _pad(ys)
        for t, lens in ((x, xl), (y, yl)):
            for b, n in enumerate(lens.tolist()):
                t[b, n:] = fill
        x.requires_grad_(True)
        y.requires_grad_(True)
        v = tdtw.soft_dtw_divergence(x, y, gamma=0.1, x_lengths=xl, y_lengths=yl,
                                     normalize="path")
        v.sum().backward()
        for b in range(3):
            assert torch.all(x.grad[b, int(xl[b]):] == 0)
            assert torch.all(y.grad[b, int(yl[b]):] == 0)
        results.append((v.detach(), x.grad.clone(), y.grad.clone()))
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)
    # one pair at a time, unpadded, gives the same values and gradients
    for b, (xa, ya) in enumerate(zip(xs, ys)):
        xt = torch.tensor(xa)[None].requires_grad_(True)
        yt = torch.tensor(ya)[None].requires_grad_(True)
        v = tdtw.soft_dtw_divergence(xt, yt, gamma=0.1, normalize="path")
        v.backward()
        torch.testing.assert_close(v[0], results[0][0][b], rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(xt.grad[0], results[0][1][b, : len(xa)], rtol=1e-10,
                                   atol=1e-12)
        torch.testing.assert_close(yt.grad[0], results[0][2][b, : len(ya)], rtol=1e-10,
                                   atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("gamma", [1e-3, 1e3])
def test_path_normalized_gradient_finite_for_extreme_gamma(gamma, dtype):
    gen = torch.Generator().manual_seed(23)
    for scale in (1e-2, 30.0):
        x = (scale * torch.randn(2, 40, 3, generator=gen)).to(dtype).requires_grad_(True)
        y = (scale * torch.randn(2, 30, 3, generator=gen)).to(dtype).requires_grad_(True)
        xl, yl = torch.tensor([40, 17]), torch.tensor([30, 25])
        for fn in (tdtw.soft_dtw, tdtw.soft_dtw_divergence):
            for band in (None, 4):
                v = fn(x, y, gamma=gamma, x_lengths=xl, y_lengths=yl, band=band,
                       normalize="path")
                gx, gy = torch.autograd.grad(v.sum(), (x, y))
                for t in (v, gx, gy):
                    assert bool(torch.isfinite(t).all())
                assert torch.all(gx[1, 17:] == 0) and torch.all(gy[1, 25:] == 0)


@pytest.mark.parametrize("method", ["divergence", "soft"])
def test_pairwise_path_normalized_is_differentiable(method):
    rng = _rng(24)
    arrays = [rng.normal(size=(n, 2)) for n in (2, 4, 3, 4)]
    series = [torch.tensor(a, requires_grad=True) for a in arrays]
    weights = torch.tensor(rng.uniform(0.5, 1.5, size=(4, 4)))
    kw = {} if method == "divergence" else dict(method="soft")  # default call for divergence
    out = tdtw.pairwise(series, gamma=0.1, chunk_size=3, **kw)
    assert out.requires_grad
    (weights * out).sum().backward()
    # brute-force matrix over all alignment paths, differentiated by autograd
    ref_series = [torch.tensor(a, requires_grad=True) for a in arrays]
    rows = []
    for i in range(4):
        row = []
        for j in range(4):
            if method == "soft":
                s, length = _brute_normalized_torch(ref_series[i], ref_series[j], 0.1)
                row.append(s / length)
            elif i == j:
                row.append(torch.zeros((), dtype=torch.float64))
            else:
                row.append(_brute_divergence_normalized_torch(ref_series[i], ref_series[j],
                                                              0.1))
        rows.append(torch.stack(row))
    ref = torch.stack(rows)
    (weights * ref).sum().backward()
    np.testing.assert_allclose(out.detach().numpy(), ref.detach().numpy(), rtol=1e-9,
                               atol=1e-12)
    for s, r in zip(series, ref_series):
        np.testing.assert_allclose(s.grad.numpy(), r.grad.numpy(), rtol=1e-8, atol=1e-8)
    # the no-grad path (C++ kernel where built) gives the same matrix
    with torch.no_grad():
        plain = tdtw.pairwise([s.detach() for s in series], gamma=0.1, **kw)
    np.testing.assert_allclose(plain.numpy(), out.detach().numpy(), rtol=1e-10, atol=1e-13)
    # padded input: same gradients, none in the padding
    padded, lengths = _pad(arrays)
    padded.requires_grad_(True)
    out2 = tdtw.pairwise(padded, lengths=lengths, gamma=0.1, **kw)
    (weights * out2).sum().backward()
    for b, s in enumerate(series):
        torch.testing.assert_close(padded.grad[b, : len(arrays[b])], s.grad, rtol=1e-10,
                                   atol=1e-12)
        assert torch.all(padded.grad[b, len(arrays[b]):] == 0)


def test_pairwise_hard_dtw_stays_non_differentiable():
    series = [torch.randn(n, 2, dtype=torch.float64, requires_grad=True) for n in (3, 5, 4)]
    out = tdtw.pairwise(series, method="dtw")
    assert not out.requires_grad


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_path_normalized_gradient_matches_cpu():
    rng = _rng(25)
    xs = [rng.normal(size=(int(rng.integers(10, 40)), 3)) for _ in range(5)]
    ys = [rng.normal(size=(int(rng.integers(10, 40)), 3)) for _ in range(5)]
    x, xl = _pad(xs)
    y, yl = _pad(ys)
    results = {}
    for device in ("cpu", "cuda"):
        xd = x.to(device).requires_grad_(True)
        yd = y.to(device).requires_grad_(True)
        v = tdtw.soft_dtw_divergence(xd, yd, gamma=0.1, x_lengths=xl, y_lengths=yl, band=8,
                                     normalize="path", backend="torch")
        v.sum().backward()
        series = [torch.tensor(s, device=device, requires_grad=True) for s in xs]
        p = tdtw.pairwise(series, gamma=0.1)
        p.sum().backward()
        results[device] = [t.detach().cpu() for t in (v, xd.grad, yd.grad, p)]
        results[device] += [s.grad.cpu() for s in series]
    for a, b in zip(results["cpu"], results["cuda"]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_the_kernel_build_says_that_it_is_building(tmp_path, monkeypatch, capsys):
    """The one-time build (about 30 s) announces itself; a cached build is silent."""
    import torch.utils.cpp_extension

    from torchmosaic import _ext

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    monkeypatch.delenv("TORCHMOSAIC_NO_EXT", raising=False)
    calls = []

    def fake_load(name, sources, build_directory, **kwargs):
        calls.append(build_directory)
        (Path(build_directory) / f"{name}.so").write_bytes(b"built")
        return "module"

    monkeypatch.setattr(torch.utils.cpp_extension, "load", fake_load)
    assert _ext.load_extension() == "module"
    err = capsys.readouterr().err
    assert "building the C++ DTW kernel" in err and calls[0] in err
    assert "DTW kernel built in" in err
    assert _ext.load_extension() == "module"      # cached now: nothing to say
    assert capsys.readouterr().err == ""



def test_a_built_kernel_is_reused_by_another_checkout_without_a_rebuild(tmp_path, monkeypatch):
    """The build folder is keyed by the kernel's text, flags and torch version, not by the
    checkout's path: a second checkout (or virtual environment) imports the kernel built by
    the first, without torch's ninja step; a changed kernel gets its own build."""
    import torch.utils.cpp_extension

    from torchmosaic import _ext

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("TORCHMOSAIC_NO_EXT", raising=False)
    text = _ext.DTW.source.read_text(encoding="utf-8")
    checkouts = []
    for name, source in (("a", text), ("b", text), ("c", text + "\n// changed\n")):
        path = tmp_path / name / "dtw_kernel.cpp"
        path.parent.mkdir()
        path.write_text(source, encoding="utf-8")
        checkouts.append(path)
    builds, imports = [], []

    def fake_load(name, sources, build_directory, **kwargs):
        builds.append(build_directory)
        (Path(build_directory) / f"{name}.so").write_bytes(b"built")
        return "built"

    def fake_import(build_dir, kernel):
        imports.append(str(build_dir))
        return "imported"

    monkeypatch.setattr(torch.utils.cpp_extension, "load", fake_load)
    monkeypatch.setattr(_ext, "_import_built", fake_import)
    results = []
    for path in checkouts:
        results.append(_ext.load_extension(dataclasses.replace(_ext.DTW, source=path)))
    assert results == ["built", "imported", "built"]
    assert builds[0] == imports[0] != builds[1]

def test_a_build_lock_left_by_a_killed_build_is_cleared(tmp_path):
    """torch's cpp_extension waits forever on a `lock` file that a killed build left; our
    flock around the build (released by the kernel when its holder dies) clears it, and
    leaves it while another live build holds the flock."""
    import subprocess
    import sys

    from torchmosaic._ext import _BuildLock

    stale = tmp_path / "lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a'); "
         "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
         str(tmp_path / ".torchmosaic-build.lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        stale.write_text("")
        import fcntl

        with open(tmp_path / ".torchmosaic-build.lock", "a") as f:  # a live builder holds it
            with pytest.raises(BlockingIOError):
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert stale.exists()
    finally:
        holder.kill()
        holder.wait()
    with _BuildLock(tmp_path):  # the holder died: its torch lock is stale
        assert not stale.exists()
