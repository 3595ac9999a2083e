"""Properties that tslearn's own test suite checks, tested on torchmosaic.dtw against tslearn.

- tslearn ``tslearn/tests/test_metrics.py``: DTW and soft-DTW accept length-1 series
  (``test_dtw``, ``test_soft_dtw``), float32 soft-DTW gradients are accurate
  (``test_soft_dtw_grad``-style comparisons).

scikit-learn's and gmr's properties: tests/gmm/test_peer_properties.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_thread")


def t64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float64)


# ------------------------------------------------------------------------------------------
# tslearn: length-1 series
# ------------------------------------------------------------------------------------------

tdtw = pytest.importorskip("torchmosaic.dtw")


def _backends():
    return ["torch", "cpp"] if tdtw.kernel_available() else ["torch"]


@pytest.mark.parametrize("n,m", [(1, 1), (1, 6), (5, 1)])
def test_length_one_series_match_tslearn(n, m):
    from tslearn.metrics import dtw as ts_dtw
    from tslearn.metrics import soft_dtw as ts_soft_dtw

    rng = np.random.default_rng(10 * n + m)
    x, y = rng.normal(size=(n, 2)), rng.normal(size=(m, 2))
    xt, yt = t64(x)[None], t64(y)[None]
    for backend in _backends():
        for gamma in (0.01, 1.0):
            got = tdtw.soft_dtw(xt, yt, gamma=gamma, backend=backend)
            assert float(got) == pytest.approx(ts_soft_dtw(x, y, gamma=gamma), rel=1e-12)
        assert float(tdtw.dtw(xt, yt, backend=backend)) == pytest.approx(ts_dtw(x, y),
                                                                          rel=1e-12)
    # one sample against m: every alignment matches it with all m samples
    if n == 1:
        assert float(tdtw.dtw(xt, yt)) ** 2 == pytest.approx(((y - x) ** 2).sum(), rel=1e-12)
    # the gradient exists and agrees with finite differences
    leaf = t64(x)[None].requires_grad_()
    assert torch.autograd.gradcheck(
        lambda a: tdtw.soft_dtw(a, yt, gamma=0.1, backend="torch", normalize="path"), (leaf,))


def test_pairwise_with_length_one_series_matches_tslearn():
    from tslearn.metrics import cdist_dtw, cdist_soft_dtw
    from tslearn.utils import to_time_series_dataset

    rng = np.random.default_rng(11)
    arrays = [rng.normal(size=(length, 2)) for length in (1, 4, 1, 7)]
    series = [t64(a) for a in arrays]
    dataset = to_time_series_dataset(arrays)
    soft = cdist_soft_dtw(dataset, gamma=0.1)
    hard = cdist_dtw(dataset)
    for backend in _backends():
        got = tdtw.pairwise(series, method="soft", gamma=0.1, normalize=None, backend=backend)
        iu = np.triu_indices(4)
        np.testing.assert_allclose(got.numpy()[iu], soft[iu], rtol=1e-10, atol=1e-12)
        got = tdtw.pairwise(series, method="dtw", normalize=None, backend=backend)
        np.testing.assert_allclose(got.numpy(), hard, rtol=1e-10, atol=1e-12)
    # the default (path-normalised divergence) is finite, symmetric, zero on the diagonal
    div = tdtw.pairwise(series)
    assert torch.isfinite(div).all() and torch.equal(div, div.T)
    assert torch.all(div.diagonal() == 0)


# ------------------------------------------------------------------------------------------
# float32 soft-DTW gradients (pure torch) against the C++ kernel and float64
# ------------------------------------------------------------------------------------------


def _walks(n: int, m: int, d: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, n, d, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    y = torch.randn(1, m, d, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    return x, y


def _grad_x(x, y, gamma, backend, normalize=None):
    leaf = x.clone().requires_grad_()
    tdtw.soft_dtw(leaf, y, gamma=gamma, backend=backend, normalize=normalize).sum().backward()
    return leaf.grad.double()


def _rel(a, b) -> float:
    return float(((a - b).abs().max() / b.abs().max()).detach())


@pytest.mark.parametrize("gamma", [1e-3, 1e-2, 1e-1, 1.0])
def test_float32_torch_gradient_is_accurate(gamma):
    """The issue's workload: a 1000 x 10 pair. Before the float64 accumulation the pure-torch
    float32 gradient was off by 1e-2 to 1 (relative) at these gammas."""
    x, y = _walks(1000, 1000, 10)
    ref = _grad_x(x, y, gamma, "torch")  # float64 pure torch
    if tdtw.kernel_available():
        assert _rel(_grad_x(x, y, gamma, "cpp"), ref) < 1e-7  # float64 rounding / gamma
    got = _grad_x(x.float(), y.float(), gamma, "torch")
    assert _rel(got, ref) < 1e-6
    value32 = tdtw.soft_dtw(x.float(), y.float(), gamma=gamma, backend="torch")
    assert value32.dtype == torch.float32
    assert float(value32) == pytest.approx(float(tdtw.soft_dtw(x, y, gamma=gamma)), rel=1e-6)


@pytest.mark.parametrize("gamma", [1e-3, 1e-1])
def test_float32_path_normalised_gradient_is_accurate(gamma):
    x, y = _walks(300, 250, 4, seed=1)
    ref = _grad_x(x, y, gamma, "torch", "path")
    got = _grad_x(x.float(), y.float(), gamma, "torch", "path")
    assert got.dtype == torch.float64 and _rel(got, ref) < 1e-5


def test_float32_differentiable_pairwise_is_accurate():
    gen = torch.Generator().manual_seed(2)
    series = [torch.randn(length, 3, generator=gen, dtype=torch.float64).cumsum(0) * 0.2
              for length in (120, 90, 150, 60)]

    def grads(dtype, method, normalize):
        leaves = [s.detach().to(dtype).clone().requires_grad_() for s in series]
        out = tdtw.pairwise(leaves, method=method, gamma=1e-2, normalize=normalize)
        assert out.dtype == dtype
        (out * torch.arange(16, dtype=dtype).reshape(4, 4)).sum().backward()
        return out.double(), torch.cat([leaf.grad.double().reshape(-1) for leaf in leaves])

    for method, normalize in (("soft", None), ("divergence", "path")):
        out64, g64 = grads(torch.float64, method, normalize)
        out32, g32 = grads(torch.float32, method, normalize)
        assert _rel(out32, out64) < 1e-6
        assert _rel(g32, g64) < 1e-5
