"""Soft-DTW, its divergence, exact DTW, pairwise distance matrices and soft-DTW barycenters.

Everything here works on *batches of pairs*: ``x`` is ``(B, T1, D)``, ``y`` is ``(B, T2, D)``
and pair ``b`` compares ``x[b, :x_lengths[b]]`` with ``y[b, :y_lengths[b]]``. The local cost is
the squared Euclidean distance ``c(i, j) = ||x_i - y_j||^2``.

Two implementations compute the same numbers:

* a pure-torch one (device agnostic, CPU and CUDA), which is the reference. It fills the
  accumulated-cost matrix one anti-diagonal at a time through strided views, so every step
  is a handful of element-wise kernels over all pairs of the batch;
* an optional C++ CPU kernel (``torchmosaic/csrc/dtw_kernel.cpp``), built on first use with
  ``torch.utils.cpp_extension.load`` and cached (see ``torchmosaic/_ext.py``), that runs
  groups of pairs in SIMD lanes (32 pairs per group in the forward pass, 8/16 in the
  backward). If the build fails, a warning is shown once and the pure-torch code is used.
  Set ``TORCHMOSAIC_NO_EXT=1`` to never build it.

``backend="auto"`` (the default) uses the C++ kernel for CPU tensors when it is available,
``"torch"`` forces the reference implementation and ``"cpp"`` forces the kernel.

Soft-DTW (Cuturi & Blondel, 2017) replaces the ``min`` of the DTW recursion by the soft
minimum ``min_gamma(a) = -gamma log sum exp(-a / gamma)``; its gradient with respect to the
cost matrix is the *expected alignment matrix* ``E``, computed by the analytic backward
recursion (their Algorithm 2) in a custom autograd Function.

The path-normalized value ``sdtw / L`` (``normalize="path"`` in :func:`soft_dtw`,
:func:`soft_dtw_divergence` and :func:`pairwise`), with the soft path length
``L = sum_ij E[i, j]``, is differentiable too. ``dL/dC = H 1`` (``H``: the symmetric Hessian
of soft-DTW in the cost matrix) is the forward-mode derivative of ``E`` along the all-ones
cost perturbation of the valid cells, computed exactly by dual-number versions of the
forward recursion (``R``, ``Rdot``) and of the backward recursion (``E``, ``Edot``), so
``d(S / L)/dC = E / L - (S / L^2) Edot``. This gradient exists only in the pure-torch code:
calls that need it run there whatever ``backend`` says; calls without grad keep using the
C++ kernel.

Infinite boundary values are replaced by a large finite sentinel (``_big(dtype)``) so that no
``inf - inf`` can appear, including in the ``-ffast-math`` C++ kernel.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "METHODS",
    "NORMALIZATIONS",
    "soft_dtw",
    "soft_dtw_divergence",
    "soft_path_length",
    "dtw",
    "dtw_path",
    "pairwise",
    "pairwise_tiles",
    "pairwise_tile",
    "barycenter",
    "kernel_available",
]

_BACKENDS = ("auto", "torch", "cpp")


def _big(dtype: torch.dtype) -> float:
    """Finite stand-in for +inf: huge, yet ``big / 1e-3`` and ``big + cost`` stay finite."""
    return 1e300 if dtype == torch.float64 else 1e30


def _exp_floor(dtype: torch.dtype) -> float:
    """Lower clamp for exp arguments: e^-60 (float64) / e^-30 (float32) is below rounding next
    to 1, so values are unchanged at working precision, and exp never has to underflow (which
    is 100x slower in vectorised exp implementations)."""
    return -60.0 if dtype == torch.float64 else -30.0


# --------------------------------------------------------------------------- validation


def _check_gamma(gamma) -> float:
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise ValueError(f"gamma must be a positive number, got {gamma!r}") from None
    if not math.isfinite(g) or g <= 0:
        raise ValueError(
            f"gamma must be a positive finite number for soft-DTW, got {gamma!r}; "
            "use a small value such as 1e-3 to approach exact DTW, or call dtw()"
        )
    return g


def _check_band(band) -> int | None:
    if band is None:
        return None
    if isinstance(band, bool) or not isinstance(band, int) or band < 0:
        raise ValueError(f"band (Sakoe-Chiba radius) must be None or an int >= 0, got {band!r}")
    return int(band)


def _check_backend(backend) -> str:
    if backend is None:
        return "auto"
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    return backend


def _lengths(lengths, batch: int, max_len: int, name: str, device) -> Tensor:
    if lengths is None:
        out = torch.full((batch,), max_len, dtype=torch.long, device=device)
    else:
        out = torch.as_tensor(lengths, device=device)
        if out.dtype.is_floating_point or out.dtype == torch.bool:
            raise ValueError(f"{name} must hold integers, got dtype {out.dtype}")
        out = out.long().reshape(-1)
        if out.numel() != batch:
            raise ValueError(f"{name} has {out.numel()} entries but the batch has {batch} series")
    if batch > 0:
        lo, hi = int(out.min()), int(out.max())
        if lo < 1:
            raise ValueError(
                f"{name}: every series needs at least 1 sample, found a length of {lo}; "
                "drop that series"
            )
        if hi > max_len:
            raise ValueError(f"{name}: a length of {hi} exceeds the padded length {max_len}")
    return out


def _check_series(t: Tensor, lengths: Tensor, name: str) -> Tensor:
    """Return ``t`` with its padding replaced by zeros (a new tensor), after checking it."""
    mask = torch.arange(t.shape[1], device=t.device)[None, :] < lengths[:, None]  # (B, T)
    valid = t[mask]
    if not bool(torch.isfinite(valid).all()):
        bad = int((~torch.isfinite(valid)).any(-1).sum())
        raise ValueError(
            f"{name} contains NaN or inf in {bad} time step(s) inside the series lengths; "
            "clean or interpolate the data before computing DTW"
        )
    return torch.where(mask[..., None], t, torch.zeros((), dtype=t.dtype, device=t.device))


def _prepare(x, y, x_lengths, y_lengths):
    for name, t in (("x", x), ("y", y)):
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (B, T, D), got {type(t)}")
        if t.dim() != 3:
            raise ValueError(f"{name} must have shape (B, T, D), got {tuple(t.shape)}")
        if not t.dtype.is_floating_point:
            raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"x and y must hold the same number of pairs, got {x.shape[0]} and "
                         f"{y.shape[0]}")
    if x.shape[2] != y.shape[2]:
        raise ValueError(
            f"mismatched feature dimensions: x has D={x.shape[2]} and y has D={y.shape[2]}"
        )
    if x.dtype != y.dtype or x.device != y.device:
        raise ValueError(f"x and y must share dtype and device, got {x.dtype}/{x.device} and "
                         f"{y.dtype}/{y.device}")
    xl = _lengths(x_lengths, x.shape[0], x.shape[1], "x_lengths", x.device)
    yl = _lengths(y_lengths, y.shape[0], y.shape[1], "y_lengths", y.device)
    return xl, yl


# --------------------------------------------------------------------------- torch kernels


def _diag(t: Tensor, k: int, i0: int, n: int) -> Tensor:
    """View of anti-diagonal ``i + j = k`` of a contiguous ``(B, H, W)`` tensor, rows i0..i0+n-1."""
    w = t.shape[2]
    return t.as_strided((t.shape[0], n), (t.stride(0), w - 1), t.storage_offset() + k + i0 * (w - 1))


def _padded_cost(x: Tensor, y: Tensor, xl: Tensor, yl: Tensor, band: int | None) -> Tensor:
    """Squared Euclidean cost in a ``(B, T1+2, T2+2)`` frame: ``cost[b, i, j] = c(i-1, j-1)``.

    Cells outside the series lengths hold 0 (they never influence valid cells); cells outside
    the Sakoe-Chiba band hold the sentinel ``_big``.
    """
    b, n, _ = x.shape
    m = y.shape[1]
    cost = x.new_zeros((b, n + 2, m + 2))
    inner = cost[:, 1:n + 1, 1:m + 1]
    for d in range(x.shape[2]):  # exact differences, no ||x||^2 + ||y||^2 - 2xy cancellation
        inner.add_((x[:, :, None, d] - y[:, None, :, d]).square())
    if band is not None:
        ii = torch.arange(n, device=x.device)[None, :, None]
        jj = torch.arange(m, device=x.device)[None, None, :]
        delta = (yl - xl)[:, None, None]
        lo = torch.clamp(delta, max=0) - band  # tslearn's sakoe_chiba_mask, per pair
        hi = torch.clamp(delta, min=0) + band
        off = jj - ii
        inner.masked_fill_((off < lo) | (off > hi), _big(x.dtype))
    return cost


def _dp_dtype(t: Tensor) -> torch.dtype:
    """Precision of the pure-torch soft-DTW recursions: float64, whatever the input's.

    In float32 the backward weights ``exp((R[succ] - cost[succ] - R[i, j]) / gamma)`` take a
    difference of accumulated costs ``R`` that are much larger than it: ``R`` carries a
    rounding error of about ``eps * |R|``, and dividing by ``gamma`` turns it into an error
    of the exponent itself (``|R| ~ 1e3`` and ``gamma = 1e-3`` give an O(1) error; the
    gradient was off by 1e-2 to 1 relative). The tangent pass of the path-length gradient
    divides differences of soft path lengths (~T) by ``gamma`` in the same way. Accumulating
    in float64 (eps 1e-16) makes both accurate to float32 rounding of the result. The loops
    are bound by per-op overhead over anti-diagonals, so this costs little time; the DP
    tables take twice the memory. MPS has no float64 and keeps the input's precision.
    """
    if t.dtype == torch.float64 or t.device.type == "mps":
        return t.dtype
    return torch.float64


def _soft_cost(x: Tensor, y: Tensor, xl: Tensor, yl: Tensor, band: int | None) -> Tensor:
    """:func:`_padded_cost` in the soft-DTW working precision (:func:`_dp_dtype`)."""
    work = _dp_dtype(x)
    return _padded_cost(x.to(work), y.to(work), xl, yl, band)


def _frame(cost: Tensor) -> Tensor:
    """Accumulated-cost frame with the DP boundary: R[0, 0] = 0, R[0, j>0] = R[i>0, 0] = big."""
    big = _big(cost.dtype)
    r = torch.zeros_like(cost)
    r[:, 0, 1:] = big
    r[:, 1:, 0] = big
    return r


def _soft_forward_torch(cost: Tensor, gamma: float, band: bool, want_length: bool):
    """Fill ``R`` (B, T1+2, T2+2) by the soft-DTW recursion, anti-diagonal by anti-diagonal.

    With ``want_length`` also fill ``P`` with the soft path length of every prefix alignment
    (the forward-mode derivative of ``R`` along an all-ones cost perturbation):
    ``P[i, j] = 1 + sum_pred p_pred P[pred]`` with the softmin probabilities ``p``.
    """
    big, floor = _big(cost.dtype), _exp_floor(cost.dtype)
    n, m = cost.shape[1] - 2, cost.shape[2] - 2
    r = _frame(cost)
    plen = torch.zeros_like(cost) if want_length else None
    for k in range(2, n + m + 1):
        i0, i1 = max(1, k - m), min(n, k - 1)
        L = i1 - i0 + 1
        diag = _diag(r, k - 2, i0 - 1, L)  # R[i-1, j-1]
        up = _diag(r, k - 1, i0 - 1, L)  # R[i-1, j]
        left = _diag(r, k - 1, i0, L)  # R[i, j-1]
        low = torch.minimum(torch.minimum(diag, up), left)
        e_diag = torch.exp(((low - diag) / gamma).clamp(min=floor))
        e_up = torch.exp(((low - up) / gamma).clamp(min=floor))
        e_left = torch.exp(((low - left) / gamma).clamp(min=floor))
        total = e_diag + e_up + e_left  # in [1, 3]: the max-shift trick keeps it finite
        value = low - gamma * torch.log(total) + _diag(cost, k, i0, L)
        if band:
            value = value.clamp(max=big)
        _diag(r, k, i0, L).copy_(value)
        if want_length:
            p = (e_diag * _diag(plen, k - 2, i0 - 1, L) + e_up * _diag(plen, k - 1, i0 - 1, L)
                 + e_left * _diag(plen, k - 1, i0, L)) / total
            _diag(plen, k, i0, L).copy_(p + 1)
    return r, plen


def _valid_frame(cost: Tensor, xl: Tensor, yl: Tensor) -> tuple[Tensor, Tensor]:
    """Masks in the frame layout: valid cells (inside lengths and band) and the end cell."""
    b, h, w = cost.shape
    ii = torch.arange(h, device=cost.device)[None, :, None]
    jj = torch.arange(w, device=cost.device)[None, None, :]
    inside = (ii >= 1) & (jj >= 1) & (ii <= xl[:, None, None]) & (jj <= yl[:, None, None])
    inside = inside & (cost < _big(cost.dtype))
    end = (ii == xl[:, None, None]) & (jj == yl[:, None, None])
    return inside.to(cost.dtype), end.to(cost.dtype)


def _soft_backward_torch(r: Tensor, cost: Tensor, xl: Tensor, yl: Tensor, gamma: float) -> Tensor:
    """Expected alignment matrix ``E`` (B, T1, T2): Cuturi & Blondel (2017), Algorithm 2.

    ``E[i, j] = sum_succ E[succ] * exp((R[succ] - cost[succ] - R[i, j]) / gamma)``: the weight
    is the softmin probability that the successor came from (i, j), which is <= 1, so its
    exponent is clamped at 0 against rounding (and from below at ``_exp_floor``). Cells
    outside the lengths or band get E = 0.
    """
    n, m = cost.shape[1] - 2, cost.shape[2] - 2
    floor = _exp_floor(cost.dtype)
    inside, end = _valid_frame(cost, xl, yl)
    soft_min = r - cost  # min_gamma of each cell's predecessors
    e = torch.zeros_like(cost)
    for k in range(n + m, 1, -1):
        i0, i1 = max(1, k - m), min(n, k - 1)
        L = i1 - i0 + 1
        here = _diag(r, k, i0, L)
        acc = torch.zeros_like(here)
        # successors (i+1, j), (i, j+1), (i+1, j+1)
        for kk, ii in ((k + 1, i0 + 1), (k + 1, i0), (k + 2, i0 + 1)):
            w = torch.exp(((_diag(soft_min, kk, ii, L) - here) / gamma).clamp(floor, 0.0))
            acc = acc + _diag(e, kk, ii, L) * w
        _diag(e, k, i0, L).copy_(acc * _diag(inside, k, i0, L) + _diag(end, k, i0, L))
    return e[:, 1:n + 1, 1:m + 1]


def _soft_backward_tangent_torch(r: Tensor, plen: Tensor, cost: Tensor, xl: Tensor, yl: Tensor,
                                 gamma: float) -> tuple[Tensor, Tensor]:
    """Expected alignment ``E`` and its forward-mode derivative ``Edot``, both (B, T1, T2).

    ``Edot`` is the derivative of ``E`` along the all-ones cost perturbation ``V`` (1 on the
    valid cells, inside the lengths and the band), i.e. the Hessian-vector product
    ``H V`` of soft-DTW with ``H = d^2 sdtw / dC^2``. Since ``H`` is symmetric, ``H V`` is
    also the gradient of the soft path length ``L = sum_ij E[i, j] V[i, j]`` with respect to
    the cost matrix. It is the dual-number version of Algorithm 2 of Cuturi & Blondel:
    with the weight ``w = exp((R[succ] - cost[succ] - R[i, j]) / gamma)`` (a softmin
    probability) and the forward tangents ``Rdot = plen`` (from :func:`_soft_forward_torch`),
    ``wdot = w (Rdot[succ] - V[succ] - Rdot[i, j]) / gamma`` and
    ``Edot[i, j] = sum_succ Edot[succ] w + E[succ] wdot``. Cells outside the lengths or the
    band get 0 in both, so padding never receives a gradient.
    """
    n, m = cost.shape[1] - 2, cost.shape[2] - 2
    floor = _exp_floor(cost.dtype)
    inside, end = _valid_frame(cost, xl, yl)
    soft_min = r - cost  # min_gamma of each cell's predecessors
    soft_min_dot = plen - 1.0  # its tangent (plen adds 1 on every cell; only valid ones matter)
    e = torch.zeros_like(cost)
    ed = torch.zeros_like(cost)
    for k in range(n + m, 1, -1):
        i0, i1 = max(1, k - m), min(n, k - 1)
        L = i1 - i0 + 1
        here = _diag(r, k, i0, L)
        here_dot = _diag(plen, k, i0, L)
        acc = torch.zeros_like(here)
        acc_dot = torch.zeros_like(here)
        for kk, ii in ((k + 1, i0 + 1), (k + 1, i0), (k + 2, i0 + 1)):
            w = torch.exp(((_diag(soft_min, kk, ii, L) - here) / gamma).clamp(floor, 0.0))
            w_dot = w * ((_diag(soft_min_dot, kk, ii, L) - here_dot) / gamma)
            e_succ = _diag(e, kk, ii, L)
            acc = acc + e_succ * w
            acc_dot = acc_dot + _diag(ed, kk, ii, L) * w + e_succ * w_dot
        mask = _diag(inside, k, i0, L)
        _diag(e, k, i0, L).copy_(acc * mask + _diag(end, k, i0, L))
        _diag(ed, k, i0, L).copy_(acc_dot * mask)
    return e[:, 1:n + 1, 1:m + 1], ed[:, 1:n + 1, 1:m + 1]


def _cost_grad(g: Tensor, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of ``sum_ij g[b, i, j] ||x_i - y_j||^2`` in x (B, T1, D) and y (B, T2, D).

    Computed in the precision of ``g`` (the DP's), returned in that of ``x``."""
    xw, yw = x.to(g.dtype), y.to(g.dtype)
    gx = 2.0 * (g.sum(2)[..., None] * xw - torch.bmm(g, yw))
    gy = 2.0 * (g.sum(1)[..., None] * yw - torch.bmm(g.transpose(1, 2), xw))
    return gx.to(x.dtype), gy.to(y.dtype)


def _end_values(r: Tensor, xl: Tensor, yl: Tensor) -> Tensor:
    return r[torch.arange(r.shape[0], device=r.device), xl, yl]


def _hard_forward_torch(cost: Tensor, band: bool):
    """Exact DTW recursion; also the optimal path's length (ties: diagonal, up, left)."""
    big = _big(cost.dtype)
    n, m = cost.shape[1] - 2, cost.shape[2] - 2
    r = _frame(cost)
    plen = torch.zeros_like(cost)
    for k in range(2, n + m + 1):
        i0, i1 = max(1, k - m), min(n, k - 1)
        L = i1 - i0 + 1
        cand = torch.stack((_diag(r, k - 2, i0 - 1, L), _diag(r, k - 1, i0 - 1, L),
                            _diag(r, k - 1, i0, L)), 0)
        low, arg = cand.min(0)  # first minimum on ties, like tslearn's backtracking
        lens = torch.stack((_diag(plen, k - 2, i0 - 1, L), _diag(plen, k - 1, i0 - 1, L),
                            _diag(plen, k - 1, i0, L)), 0)
        value = low + _diag(cost, k, i0, L)
        if band:
            value = value.clamp(max=big)
        _diag(r, k, i0, L).copy_(value)
        _diag(plen, k, i0, L).copy_(lens.gather(0, arg[None])[0] + 1)
    return r, plen


# --------------------------------------------------------------------------- C++ kernel hook


_EXT = None
_EXT_TRIED = False


def _extension():
    """The compiled kernel module, or None (build failures warn once)."""
    global _EXT, _EXT_TRIED
    if not _EXT_TRIED:
        _EXT_TRIED = True
        try:
            from torchmosaic._ext import load_extension

            _EXT = load_extension()
        except Exception as exc:  # noqa: BLE001 - any build problem means: fall back
            warnings.warn(
                f"torchmosaic: the C++ DTW kernel could not be built ({exc}); using the "
                "pure-torch implementation, which is slower but gives the same values",
                RuntimeWarning, stacklevel=3,
            )
            _EXT = None
    return _EXT


def kernel_available() -> bool:
    """Whether the C++ CPU kernel is built and loaded (builds it on first call)."""
    return _extension() is not None


def _use_cpp(backend: str, t: Tensor) -> bool:
    if backend == "torch":
        return False
    if t.device.type != "cpu" or t.dtype not in (torch.float32, torch.float64):
        if backend == "cpp":
            raise ValueError("backend='cpp' needs float32/float64 CPU tensors")
        return False
    if _extension() is None:
        if backend == "cpp":
            raise ValueError("backend='cpp' requested but the C++ kernel is unavailable")
        return False
    return True


def _band_arg(band: int | None) -> int:
    return -1 if band is None else band


# --------------------------------------------------------------------------- autograd


class _SoftDTWFunction(torch.autograd.Function):
    """Soft-DTW values (B,) with the analytic backward. Private: use :func:`soft_dtw`."""

    @staticmethod
    def forward(ctx, x, y, xl, yl, gamma, band, use_cpp):
        if use_cpp:
            ext = _extension()
            idx = torch.arange(x.shape[0], dtype=torch.long)
            values, _ = ext.soft_forward(x.contiguous(), y.contiguous(), xl, yl, idx, idx,
                                         gamma, _band_arg(band), False)
            ctx.save_for_backward(x, y, xl, yl)
        else:
            cost = _soft_cost(x, y, xl, yl, band)
            r, _ = _soft_forward_torch(cost, gamma, band is not None, False)
            values = _end_values(r, xl, yl).to(x.dtype)
            ctx.save_for_backward(x, y, xl, yl, r, cost)
        ctx.gamma, ctx.band, ctx.use_cpp = gamma, band, use_cpp
        return values

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        if ctx.use_cpp:
            x, y, xl, yl = ctx.saved_tensors
            ext = _extension()
            idx = torch.arange(x.shape[0], dtype=torch.long)
            gx, gy = ext.soft_backward(x.contiguous(), y.contiguous(), xl, yl, idx, idx,
                                       ctx.gamma, _band_arg(ctx.band),
                                       grad_out.contiguous().to(x.dtype))
        else:
            x, y, xl, yl, r, cost = ctx.saved_tensors
            e = _soft_backward_torch(r, cost, xl, yl, ctx.gamma)  # (B, T1, T2)
            gx, gy = _cost_grad(e * grad_out[:, None, None].to(e.dtype), x, y)
        gx = gx if ctx.needs_input_grad[0] else None
        gy = gy if ctx.needs_input_grad[1] else None
        return gx, gy, None, None, None, None, None


class _SoftDTWLengthFunction(torch.autograd.Function):
    """Soft-DTW values and soft path lengths, (B,) and (B,), both differentiable.

    Pure torch (any device). The backward combines ``grad_value * E + grad_length * Edot``
    (:func:`_soft_backward_tangent_torch`) and chains it to x and y through the squared
    Euclidean cost. With ``recompute`` the DP tables are not kept between forward and
    backward but recomputed in the backward (bounded memory for many chunks, e.g. in
    :func:`pairwise`). Private: use ``soft_dtw(..., normalize="path")``.
    """

    @staticmethod
    def forward(ctx, x, y, xl, yl, gamma, band, recompute):
        cost = _soft_cost(x, y, xl, yl, band)
        r, plen = _soft_forward_torch(cost, gamma, band is not None, True)
        values = _end_values(r, xl, yl).to(x.dtype)
        lengths = _end_values(plen, xl, yl).to(x.dtype)
        if recompute:
            ctx.save_for_backward(x, y, xl, yl)
        else:
            ctx.save_for_backward(x, y, xl, yl, r, plen, cost)
        ctx.gamma, ctx.band, ctx.recompute = gamma, band, recompute
        return values, lengths

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_values, grad_lengths):
        if ctx.recompute:
            x, y, xl, yl = ctx.saved_tensors
            cost = _soft_cost(x, y, xl, yl, ctx.band)
            r, plen = _soft_forward_torch(cost, ctx.gamma, ctx.band is not None, True)
        else:
            x, y, xl, yl, r, plen, cost = ctx.saved_tensors
        # grads are materialised (zeros for an unused output); skip Edot when L is unused
        if not bool((grad_lengths != 0).any()):
            g = (_soft_backward_torch(r, cost, xl, yl, ctx.gamma)
                 * grad_values[:, None, None].to(cost.dtype))
        else:
            e, ed = _soft_backward_tangent_torch(r, plen, cost, xl, yl, ctx.gamma)
            g = (e * grad_values[:, None, None].to(cost.dtype)
                 + ed * grad_lengths[:, None, None].to(cost.dtype))
        gx, gy = _cost_grad(g, x, y)
        gx = gx if ctx.needs_input_grad[0] else None
        gy = gy if ctx.needs_input_grad[1] else None
        return gx, gy, None, None, None, None, None


def _wants_grad(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _value_and_length(x: Tensor, y: Tensor, xl: Tensor, yl: Tensor, gamma: float,
                      band: int | None, backend: str) -> tuple[Tensor, Tensor]:
    """Soft-DTW values and soft path lengths of checked inputs, (B,) each.

    Differentiable (pure torch, :class:`_SoftDTWLengthFunction`) when x or y requires grad;
    otherwise computed without a graph, by the C++ kernel where ``backend`` allows it.
    """
    if _wants_grad(x, y):
        return _SoftDTWLengthFunction.apply(x, y, xl, yl, gamma, band, False)
    with torch.no_grad():
        if _use_cpp(backend, x):
            idx = torch.arange(x.shape[0], dtype=torch.long)
            return _extension().soft_forward(x.contiguous(), y.contiguous(), xl.cpu(), yl.cpu(),
                                             idx, idx, gamma, _band_arg(band), True)
        cost = _soft_cost(x, y, xl, yl, band)
        r, plen = _soft_forward_torch(cost, gamma, band is not None, True)
        return _end_values(r, xl, yl).to(x.dtype), _end_values(plen, xl, yl).to(x.dtype)


def _check_normalize(normalize) -> str | None:
    if normalize not in _NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZATIONS} or None, got {normalize!r}")
    return "path" if normalize == "path" else None


# --------------------------------------------------------------------------- public API


def soft_dtw(x: Tensor, y: Tensor, *, gamma: float, x_lengths=None, y_lengths=None,
             band: int | None = None, backend: str = "auto",
             normalize: str | None = None) -> Tensor:
    """Soft-DTW between the pairs of a batch (Cuturi & Blondel, 2017).

    ``sdtw(x, y) = min_gamma over alignment paths A of <A, C(x, y)>`` with the squared
    Euclidean cost; the values equal tslearn's ``soft_dtw``. Differentiable in ``x`` and
    ``y`` through the analytic backward (expected alignment matrix). The value may be
    negative: it is a soft minimum over many paths.

    Parameters
    ----------
    x : Tensor, shape (B, T1, D)
    y : Tensor, shape (B, T2, D)
    gamma : float
        Smoothing, > 0. ``gamma -> 0`` gives the squared DTW cost.
    x_lengths, y_lengths : Tensor or sequence of int, shape (B,), optional
        Valid lengths (>= 1) of the padded series; the padding never enters values or
        gradients (NaN padding is allowed).
    band : int, optional
        Sakoe-Chiba radius, with tslearn's convention for unequal lengths n, m: cell (i, j)
        is allowed when ``min(0, m - n) - band <= j - i <= max(0, m - n) + band``.
    backend : {"auto", "torch", "cpp"}
    normalize : {None, "path"}
        ``"path"``: return ``sdtw(x, y) / L(x, y)`` with the soft path length
        ``L = sum_ij E[i, j]`` (:func:`soft_path_length`), the paper's "average distance
        between corresponding points" (sec. 3.2.2). It is differentiable, exactly: the
        gradient of ``L`` is the Hessian-vector product ``H 1``, obtained by forward-mode
        differentiation of the forward and backward recursions, so that
        ``d(S / L) = E / L - (S / L^2) H 1`` (no finite differences). That gradient is
        computed by the pure-torch code: when x or y requires grad, ``normalize="path"``
        runs on the torch path whatever ``backend`` says (the C++ kernel has no such
        backward); without grad the kernel is used as usual.

    Returns
    -------
    Tensor, shape (B,)
    """
    gamma = _check_gamma(gamma)
    band = _check_band(band)
    backend = _check_backend(backend)
    normalize = _check_normalize(normalize)
    xl, yl = _prepare(x, y, x_lengths, y_lengths)
    x = _check_series(x, xl, "x")
    y = _check_series(y, yl, "y")
    if x.shape[0] == 0:
        return x.new_zeros((0,))
    if normalize == "path":
        values, lengths = _value_and_length(x, y, xl, yl, gamma, band, backend)
        return values / lengths
    use_cpp = _use_cpp(backend, x)
    return _SoftDTWFunction.apply(x, y, xl.cpu() if use_cpp else xl,
                                  yl.cpu() if use_cpp else yl, gamma, band, use_cpp)


def _rounding_tol(values: Sequence[Tensor], steps: int, dtype) -> Tensor:
    scale = sum(v.detach().abs() for v in values)
    return 4.0 * torch.finfo(dtype).eps * steps * scale


def soft_dtw_divergence(x: Tensor, y: Tensor, *, gamma: float, x_lengths=None, y_lengths=None,
                        band: int | None = None, backend: str = "auto",
                        normalize: str | None = None) -> Tensor:
    """Soft-DTW divergence ``sdtw(x, y) - (sdtw(x, x) + sdtw(y, y)) / 2`` (Blondel et al. 2021).

    Equals tslearn's ``soft_dtw_normalized`` for equal lengths; 0 for ``x == y`` and
    non-negative (the Gaussian kernel ``exp(-||a-b||^2/gamma)`` is positive definite).
    Negative values that are at rounding level, ``|v| <= 4 eps (T1 + T2) (|sdtw(x, y)| +
    |sdtw(x, x)| + |sdtw(y, y)|)``, are set to exactly 0 (gradient 0 there); larger negative
    values would be returned unchanged (they are not expected).

    With ``normalize="path"`` the divergence is divided by the soft path length of the
    cross alignment (x, y) only, ``D(x, y) / L(x, y)`` (as in :func:`pairwise`), and stays
    differentiable (see ``normalize`` in :func:`soft_dtw`; the gradient runs on the torch
    path).

    Parameters and returns as :func:`soft_dtw`: x (B, T1, D), y (B, T2, D) -> (B,).
    """
    kw = dict(gamma=gamma, band=band, backend=backend)
    normalize = _check_normalize(normalize)
    xl, yl = _prepare(x, y, x_lengths, y_lengths)
    if normalize == "path":
        g, b = _check_gamma(gamma), _check_band(band)
        xc, yc = _check_series(x, xl, "x"), _check_series(y, yl, "y")
        if x.shape[0] == 0:
            return x.new_zeros((0,))
        xy, length = _value_and_length(xc, yc, xl, yl, g, b, _check_backend(backend))
    else:
        xy = soft_dtw(x, y, x_lengths=xl, y_lengths=yl, **kw)
    xx = soft_dtw(x, x, x_lengths=xl, y_lengths=xl, **kw)
    yy = soft_dtw(y, y, x_lengths=yl, y_lengths=yl, **kw)
    div = xy - 0.5 * (xx + yy)
    tol = _rounding_tol((xy, xx, yy), x.shape[1] + y.shape[1], x.dtype)
    div = torch.where((div < 0) & (div >= -tol), torch.zeros_like(div), div)
    return div / length if normalize == "path" else div


def soft_path_length(x: Tensor, y: Tensor, *, gamma: float, x_lengths=None, y_lengths=None,
                     band: int | None = None, backend: str = "auto") -> Tensor:
    """Soft alignment path length ``sum_ij E[i, j]`` (E: expected alignment matrix), no grad
    (for a differentiable ``sdtw / L`` use ``soft_dtw(..., normalize="path")``).

    Computed by forward-mode differentiation of the recursion along an all-ones cost
    perturbation, so no backward pass is needed. Between ``max(T1, T2)`` and ``T1 + T2 - 1``.

    x (B, T1, D), y (B, T2, D) -> Tensor, shape (B,)
    """
    gamma = _check_gamma(gamma)
    x, y, xl, yl, band, backend = _checked_constants(x, y, x_lengths, y_lengths, band, backend)
    with torch.no_grad():
        if _use_cpp(backend, x):
            idx = torch.arange(x.shape[0], dtype=torch.long)
            return _extension().soft_forward(x.contiguous(), y.contiguous(), xl.cpu(), yl.cpu(),
                                             idx, idx, gamma, _band_arg(band), True)[1]
        cost = _soft_cost(x, y, xl, yl, band)
        _, plen = _soft_forward_torch(cost, gamma, band is not None, True)
        return _end_values(plen, xl, yl).to(x.dtype)


def _checked_constants(x, y, x_lengths, y_lengths, band, backend):
    """Validated, detached inputs of the functions that return no gradient."""
    band = _check_band(band)
    backend = _check_backend(backend)
    xl, yl = _prepare(x, y, x_lengths, y_lengths)
    with torch.no_grad():
        x = _check_series(x.detach(), xl, "x")
        y = _check_series(y.detach(), yl, "y")
    return x, y, xl, yl, band, backend


def _dtw_torch(x, y, xl, yl, band):
    cost = _padded_cost(x, y, xl, yl, band)
    r, plen = _hard_forward_torch(cost, band is not None)
    return r, _end_values(r, xl, yl), _end_values(plen, xl, yl)


def _backtrack(r: Tensor, n: int, m: int) -> Tensor:
    """Optimal path of one pair from its frame ``r`` (T1+2, T2+2); ties: diagonal, up, left."""
    acc = r[1:n + 1, 1:m + 1].double().cpu().numpy()
    i, j = n - 1, m - 1
    path = [(i, j)]
    while (i, j) != (0, 0):
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            c = (acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1])
            a = min(range(3), key=lambda t: (c[t], t))
            i, j = (i - 1, j - 1) if a == 0 else ((i - 1, j) if a == 1 else (i, j - 1))
        path.append((i, j))
    return torch.tensor(path[::-1], dtype=torch.long)


def dtw(x: Tensor, y: Tensor, *, x_lengths=None, y_lengths=None, band: int | None = None,
        return_path: bool = False, backend: str = "auto"):
    """Exact DTW: ``sqrt`` of the accumulated squared Euclidean cost along the optimal path.

    Reported as tslearn's ``dtw`` and dtaidistance's ``distance`` do. Not differentiable
    (computed without gradient tracking); use :func:`soft_dtw` for a loss.

    Parameters
    ----------
    x : Tensor, shape (B, T1, D)
    y : Tensor, shape (B, T2, D)
    x_lengths, y_lengths, band, backend : as :func:`soft_dtw`
    return_path : bool
        Also return the optimal paths, a list of B LongTensors of shape (P_b, 2) with
        (i, j) index pairs from (0, 0) to (n-1, m-1). Ties prefer the diagonal, then
        (i-1, j), then (i, j-1), as tslearn's ``dtw_path``.

    Returns
    -------
    Tensor, shape (B,), or (Tensor, list[Tensor]) with ``return_path``.
    """
    x, y, xl, yl, band, backend = _checked_constants(x, y, x_lengths, y_lengths, band, backend)
    with torch.no_grad():
        if _use_cpp(backend, x) and not return_path:
            idx = torch.arange(x.shape[0], dtype=torch.long)
            value = _extension().hard_forward(x.contiguous(), y.contiguous(), xl.cpu(),
                                              yl.cpu(), idx, idx, _band_arg(band))[0]
            return value.sqrt()
        r, value, _ = _dtw_torch(x, y, xl, yl, band)
        value = value.sqrt()
        if not return_path:
            return value
        paths = [_backtrack(r[b], int(xl[b]), int(yl[b])) for b in range(x.shape[0])]
        return value, paths


def dtw_path_length(x: Tensor, y: Tensor, *, x_lengths=None, y_lengths=None,
                    band: int | None = None, backend: str = "auto") -> Tensor:
    """Number of cells on the optimal DTW path (ties as in :func:`dtw`). (B, T1, D), (B, T2, D)
    -> (B,)."""
    x, y, xl, yl, band, backend = _checked_constants(x, y, x_lengths, y_lengths, band, backend)
    with torch.no_grad():
        if _use_cpp(backend, x):
            idx = torch.arange(x.shape[0], dtype=torch.long)
            return _extension().hard_forward(x.contiguous(), y.contiguous(), xl.cpu(), yl.cpu(),
                                             idx, idx, _band_arg(band))[1]
        return _dtw_torch(x, y, xl, yl, band)[2]


def dtw_path(x: Tensor, y: Tensor, **kwargs):
    """Shortcut for ``dtw(x, y, return_path=True, **kwargs)``."""
    return dtw(x, y, return_path=True, **kwargs)


# --------------------------------------------------------------------------- pairwise


def _stack_series(series, lengths):
    """Validate and pad ``series`` -> (padded (N, T, D), lengths (N,) long)."""
    if isinstance(series, Tensor):
        if series.dim() != 3:
            raise ValueError(f"a padded series tensor must be (N, T, D), got {tuple(series.shape)}")
        ln = _lengths(lengths, series.shape[0], series.shape[1], "lengths", series.device)
        return series, ln
    if lengths is not None:
        raise ValueError("lengths is only used with a padded (N, T, D) tensor, not with a list")
    series = list(series)
    if not series:
        raise ValueError("series is empty; pass at least one (T, D) tensor")
    dims = set()
    for i, s in enumerate(series):
        if not isinstance(s, Tensor) or s.dim() != 2:
            raise ValueError(f"series[{i}] must be a (T, D) tensor, got "
                             f"{getattr(s, 'shape', type(s))}")
        dims.add(s.shape[1])
        if s.shape[0] < 1:
            raise ValueError(f"series[{i}] has no samples; every series needs at least 1")
    if len(dims) > 1:
        raise ValueError(f"mismatched feature dimensions across series: {sorted(dims)}")
    dtypes = {s.dtype for s in series}
    if len(dtypes) > 1 or not series[0].dtype.is_floating_point:
        raise ValueError(f"all series must share one floating-point dtype, got {dtypes}")
    lengths = torch.tensor([s.shape[0] for s in series], dtype=torch.long,
                           device=series[0].device)
    padded = torch.nn.utils.rnn.pad_sequence(series, batch_first=True)
    return padded, lengths


#: the pairwise distances :func:`pairwise` computes (the app's ``cluster.method``)
METHODS = ("divergence", "soft", "dtw")
#: :func:`pairwise`'s normalizations (``cluster.normalize``; ``None`` is ``"none"``)
NORMALIZATIONS = ("path", "none")
_NORMALIZE = (None, *NORMALIZATIONS)


def pairwise(series, *, method: str = "divergence", gamma: float = 0.1,
             normalize: str | None = "path", band: int | None = None,
             chunk_size: int | None = None, progress: bool = False, lengths=None,
             backend: str = "auto", tile_size: int | None = None, executor=None) -> Tensor:
    """Pairwise distance matrix of a set of time series, computed over i <= j only.

    Parameters
    ----------
    series : list of Tensor, each shape (T_i, D), or Tensor, shape (N, T, D) with ``lengths``
    method : {"divergence", "soft", "dtw"}
        ``"divergence"``: :func:`soft_dtw_divergence`; ``"soft"``: :func:`soft_dtw`;
        ``"dtw"``: :func:`dtw` (square root of the path's summed squared cost).
    gamma : float
        Soft-DTW smoothing (ignored for ``"dtw"``).
    normalize : {"path", None}
        ``"path"``: the paper's "average distance between corresponding points" (sec. 3.2.2),
        the value divided by the length of the alignment path of that pair:

        * ``"soft"``: ``sdtw(x, y) / L(x, y)`` with the soft path length
          ``L(x, y) = sum_ij E_xy[i, j]`` (expected alignment matrix; :func:`soft_path_length`);
        * ``"divergence"``: ``D(x, y) / L(x, y)``, the divergence divided by the soft path
          length of the cross alignment (x, y) only. This keeps it >= 0, symmetric and 0 on
          the diagonal;
        * ``"dtw"``: ``sqrt(sum of squared costs on the optimal path) / len(path)``, with
          the number of cells on the optimal path (ties as in :func:`dtw`).

        ``None``: the raw values.
    band : int, optional
        Sakoe-Chiba radius.
    chunk_size : int, optional
        Pairs per batch of the pure-torch path (bounds memory); default picks about 256 MiB
        of DP tables per batch. The C++ kernel needs no chunking: it keeps two DP rows per
        group of pairs, so its memory is O(number of pairs) for the results.
    progress : bool
        Show a progress bar over the batches.
    lengths : Tensor, shape (N,), optional
        Lengths for a padded ``series`` tensor.
    backend : {"auto", "torch", "cpp"}
    tile_size : int, optional
        Series per side of a tile (default :data:`TILE_SIZE`, 256): the no-grad matrix is
        computed tile by tile (:func:`pairwise_tiles`, :func:`pairwise_tile`), which bounds
        the working memory and gives ``progress`` one step per tile.
    executor : concurrent.futures.Executor, optional
        Runs the tiles (its ``map``), e.g. a Dask cluster's
        (:func:`torchmosaic.distributed.dask_executor`); default: in this process, one tile
        after the other (the C++ kernel uses every core on each). The matrix is the same.

    Returns
    -------
    Tensor, shape (N, N)
        Symmetric; zero diagonal for ``"divergence"`` and ``"dtw"``.

    Gradients
    ---------
    When grad mode is on and ``series`` requires grad, ``"soft"`` and ``"divergence"``
    (raw or ``normalize="path"``, so also the default call) return a matrix that is
    differentiable in the series, exactly: the soft path length's gradient is the
    Hessian-vector product ``H 1`` of soft-DTW, from forward-mode differentiation of the
    forward and backward recursions (see :func:`soft_dtw`). That route is the pure-torch
    implementation, vectorised over chunks of pairs, whatever ``backend`` says (the C++
    kernel has no backward for it); its DP tables are recomputed in the backward, so memory
    stays bounded by ``chunk_size``. It is slower than the no-grad path, which is unchanged
    (C++ kernel, no graph). ``"dtw"`` is never differentiable: its matrix carries no
    gradient.
    """
    from torchmosaic.progress import bar

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    normalize = _check_normalize(normalize)
    if method != "dtw":
        gamma = _check_gamma(gamma)
    band = _check_band(band)
    backend = _check_backend(backend)
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    padded, ln = _stack_series(series, lengths)
    if method != "dtw" and _wants_grad(padded):
        return _pairwise_soft_grad(padded, ln, method, gamma, normalize, band, chunk_size,
                                   progress)
    if tile_size is not None and (isinstance(tile_size, bool) or not isinstance(tile_size, int)
                                  or tile_size < 1):
        raise ValueError(f"tile_size must be a positive int or None, got {tile_size!r}")
    with torch.no_grad():
        padded = _check_series(padded.detach(), ln, "series")
        n = padded.shape[0]
        out = padded.new_zeros((n, n))
        plen = padded.new_ones((n, n))
        tiles = pairwise_tiles(n, tile_size or TILE_SIZE)
        settings = {"method": method, "gamma": gamma, "normalize": normalize, "band": band,
                    "backend": backend, "chunk_size": chunk_size}
        jobs = [(padded[r0:r1], ln[r0:r1], padded[c0:c1], ln[c0:c1], r0, c0, settings)
                for r0, r1, c0, c1 in tiles]
        done = map(_run_tile, jobs) if executor is None else executor.map(_run_tile, jobs)
        pb = bar(len(tiles), enabled=progress, desc=f"pairwise {method}")
        for (r0, r1, c0, c1), (vals, lens) in zip(tiles, done):
            out[r0:r1, c0:c1] = vals
            plen[r0:r1, c0:c1] = lens
            pb.update(1)
        pb.close()
        return _finish_pairwise(out, plen, method, normalize, padded.shape[1])


#: Series per side of a tile of the pairwise matrix (see :func:`pairwise_tiles`).
TILE_SIZE = 256


def pairwise_tiles(n: int, tile_size: int = TILE_SIZE) -> list[tuple[int, int, int, int]]:
    """The tiles of the upper triangle of an (n, n) pairwise matrix.

    Returns
    -------
    list of (r0, r1, c0, c1)
        Blocks ``rows r0:r1 x columns c0:c1`` with ``r0 <= c0``, row-major; together they
        hold every pair i <= j once. Each is an independent task (:func:`pairwise_tile`).
    """
    starts = list(range(0, n, tile_size))
    return [(r0, min(r0 + tile_size, n), c0, min(c0 + tile_size, n))
            for k, r0 in enumerate(starts) for c0 in starts[k:]]


def _run_tile(job) -> tuple[Tensor, Tensor]:
    rows, row_lengths, cols, col_lengths, first_row, first_col, settings = job
    return pairwise_tile(rows, row_lengths, cols, col_lengths, first_row=first_row,
                         first_col=first_col, **settings)


def pairwise_tile(rows: Tensor, row_lengths: Tensor, cols: Tensor, col_lengths: Tensor, *,
                  first_row: int, first_col: int, method: str, gamma: float, normalize,
                  band: int | None, backend: str = "auto", chunk_size: int | None = None
                  ) -> tuple[Tensor, Tensor]:
    """Raw values and path lengths of one tile of :func:`pairwise` (no grad, checked input).

    Series ``first_row + a`` (``rows[a]``) against ``first_col + b`` (``cols[b]``), for the
    pairs with ``i <= j`` (``i < j`` for ``"dtw"``); each pair's numbers do not depend on the
    tile it is in, so any tiling, on any worker, gives the same matrix.

    Parameters
    ----------
    rows : Tensor, shape (R, T, D); row_lengths : Tensor, shape (R,)
    cols : Tensor, shape (C, T', D); col_lengths : Tensor, shape (C,)
    first_row, first_col : int
        Global indices of ``rows[0]`` and ``cols[0]``.
    method, gamma, normalize, band, backend, chunk_size
        As :func:`pairwise` (already checked).

    Returns
    -------
    values : Tensor, shape (R, C)
        Raw soft-DTW (``"soft"``, ``"divergence"``) or DTW values; 0 outside the pairs.
    lengths : Tensor, shape (R, C)
        Path lengths where ``normalize == "path"``, else 1; 1 outside the pairs.
    """
    r, c = rows.shape[0], cols.shape[0]
    a, b = torch.meshgrid(torch.arange(r), torch.arange(c), indexing="ij")
    keep = (a + first_row <= b + first_col) if method != "dtw" else (a + first_row < b + first_col)
    iu, ju = a[keep], b[keep]
    out = rows.new_zeros((r, c))
    plen = rows.new_ones((r, c))
    if iu.numel() == 0:
        return out, plen
    if _use_cpp(backend, rows):
        ext = _extension()
        xs, ys = rows.contiguous(), cols.contiguous()
        if method == "dtw":
            vals, lens = ext.hard_forward(xs, ys, row_lengths.cpu(), col_lengths.cpu(), iu, ju,
                                          _band_arg(band))
            vals = vals.sqrt()
        else:
            vals, lens = ext.soft_forward(xs, ys, row_lengths.cpu(), col_lengths.cpu(), iu, ju,
                                          gamma, _band_arg(band), normalize == "path")
        out[iu, ju] = vals
        if normalize == "path":
            plen[iu, ju] = lens
        return out, plen
    iu, ju = iu.to(rows.device), ju.to(rows.device)
    # batch pairs of similar lengths together to limit padding work
    order = torch.argsort(row_lengths[iu] * (col_lengths.max() + 1) + col_lengths[ju])
    iu_s, ju_s = iu[order], ju[order]
    t = max(rows.shape[1], cols.shape[1])
    if chunk_size is None:
        item = (rows.element_size() if method == "dtw"
                else torch.empty(0, dtype=_dp_dtype(rows)).element_size())
        per_pair = (t + 2) ** 2 * item * 3
        chunk_size = max(1, (256 << 20) // per_pair)
    for s in range(0, iu_s.numel(), chunk_size):
        ia, jb = iu_s[s:s + chunk_size], ju_s[s:s + chunk_size]
        la, lb = row_lengths[ia], col_lengths[jb]
        xa = rows[ia, : int(la.max())]
        xb = cols[jb, : int(lb.max())]
        if method == "dtw":
            _, v, pl = _dtw_torch(xa, xb, la, lb, band)
            v = v.sqrt()
        else:
            cost = _soft_cost(xa, xb, la, lb, band)
            r_, pmat = _soft_forward_torch(cost, gamma, band is not None, normalize == "path")
            v = _end_values(r_, la, lb).to(out.dtype)
            pl = _end_values(pmat, la, lb).to(out.dtype) if pmat is not None else None
        out[ia, jb] = v
        if normalize == "path":
            plen[ia, jb] = pl
    return out, plen


def _finish_pairwise(out: Tensor, plen: Tensor, method: str, normalize, t: int) -> Tensor:
    """Upper triangles (N, N) of raw values and path lengths -> the symmetric result matrix.

    Works with and without autograd (only out-of-place ops up to the final diagonal fill).
    """
    if method == "divergence":
        diag = out.diagonal().clone()
        div = out - 0.5 * (diag[:, None] + diag[None, :])
        tol = _rounding_tol((out, diag[:, None], diag[None, :]), 2 * t, out.dtype)
        div = torch.where((div < 0) & (div >= -tol), torch.zeros_like(div), div)
        out = torch.triu(div, diagonal=1)
    out = torch.triu(out / plen) if normalize == "path" else torch.triu(out)
    out = out + torch.triu(out, diagonal=1).transpose(0, 1)
    if method != "soft":
        out.fill_diagonal_(0.0)
    return out


def _pairwise_soft_grad(padded: Tensor, ln: Tensor, method: str, gamma: float, normalize,
                        band: int | None, chunk_size: int | None, progress: bool) -> Tensor:
    """Differentiable :func:`pairwise` for "soft"/"divergence": pure torch, chunked.

    padded (N, T, D) requiring grad, ln (N,) -> (N, N) with a graph back to ``padded``. Each
    chunk's DP tables are recomputed in the backward instead of being kept, so memory stays
    bounded by the chunk size in both passes.
    """
    from torchmosaic.progress import bar

    padded = _check_series(padded, ln, "series")  # differentiable; padding -> 0
    n, t = padded.shape[0], padded.shape[1]
    iu, ju = torch.triu_indices(n, n, offset=0, device=padded.device)
    order = torch.argsort(ln[iu] * (ln.max() + 1) + ln[ju])
    iu, ju = iu[order], ju[order]
    if chunk_size is None:
        item = torch.empty(0, dtype=_dp_dtype(padded)).element_size()
        per_pair = (t + 2) ** 2 * item * 8  # tables alive in the backward
        chunk_size = max(1, (256 << 20) // per_pair)
    starts = range(0, iu.numel(), chunk_size)
    vals, lens = [], []
    pb = bar(len(starts), enabled=progress, desc=f"pairwise {method} (grad)")
    for s in starts:
        a, b = iu[s:s + chunk_size], ju[s:s + chunk_size]
        la, lb = ln[a], ln[b]
        v, pl = _SoftDTWLengthFunction.apply(padded[a, : int(la.max())],
                                             padded[b, : int(lb.max())], la, lb, gamma, band,
                                             True)
        vals.append(v)
        lens.append(pl)
        pb.update(1)
    pb.close()
    out = padded.new_zeros((n, n)).index_put((iu, ju), torch.cat(vals))
    plen = padded.new_ones((n, n))
    if normalize == "path":
        plen = plen.index_put((iu, ju), torch.cat(lens))
    return _finish_pairwise(out, plen, method, normalize, t)


# --------------------------------------------------------------------------- barycenter


def barycenter(series, *, gamma: float, init: Tensor | None = None, max_iter: int = 100,
               weights: Tensor | None = None, lengths=None, tol: float = 1e-9,
               backend: str = "auto",
               return_objective: bool = False):
    """Soft-DTW barycenter (Cuturi & Blondel, 2017): ``argmin_Z sum_i w_i sdtw(Z, x_i)``.

    Minimised with ``torch.optim.LBFGS`` (strong-Wolfe line search) from ``init``; the
    objective matches or beats tslearn's ``softdtw_barycenter`` (scipy L-BFGS-B) from the
    same initialisation.

    Parameters
    ----------
    series : list of Tensor, each (T_i, D), or Tensor (N, T, D)
    gamma : float
    init : Tensor, shape (T, D), optional
        Starting barycenter; default: the series whose length is the median, which also
        fixes the barycenter's length T.
    max_iter : int
        L-BFGS iterations.
    weights : Tensor, shape (N,), optional
        Non-negative weights (default: all 1).
    lengths : Tensor, shape (N,), optional
        Lengths for a padded ``series`` tensor.
    return_objective : bool
        Also return the final objective value.

    Returns
    -------
    Tensor, shape (T, D)  (and the objective, a float, with ``return_objective``)
    """
    gamma = _check_gamma(gamma)
    padded, ln = _stack_series(series, lengths)
    padded = _check_series(padded.detach(), ln, "series")
    n = padded.shape[0]
    if weights is None:
        weights = padded.new_ones(n)
    weights = torch.as_tensor(weights, dtype=padded.dtype, device=padded.device).reshape(-1)
    if weights.numel() != n or bool((weights < 0).any()):
        raise ValueError(f"weights must be {n} non-negative numbers")
    if init is None:
        med = int(torch.argsort(ln)[n // 2])
        init = padded[med, : int(ln[med])]
    if init.dim() != 2 or init.shape[1] != padded.shape[2]:
        raise ValueError(f"init must be (T, D={padded.shape[2]}), got {tuple(init.shape)}")
    z = init.detach().clone().to(padded.dtype).requires_grad_(True)
    opt = torch.optim.LBFGS([z], lr=1.0, max_iter=max_iter, tolerance_grad=tol,
                            tolerance_change=tol * 1e-3, history_size=20,
                            line_search_fn="strong_wolfe")

    def objective():
        opt.zero_grad()
        zb = z[None].expand(n, -1, -1)
        loss = (weights * soft_dtw(zb, padded, gamma=gamma, y_lengths=ln,
                                   backend=backend)).sum()
        loss.backward()
        return loss

    opt.step(objective)
    with torch.no_grad():
        zb = z[None].expand(n, -1, -1)
        final = float((weights * soft_dtw(zb, padded, gamma=gamma, y_lengths=ln,
                                          backend=backend)).sum())
    result = z.detach()
    return (result, final) if return_objective else result
