"""How far a reproduced path is from the demonstration it reproduces.

- :func:`swept_error_area`: the swept error area (SEA) of the LASA/SEDS literature;
- :func:`dtw_distance`: the RMS distance along the optimal DTW alignment.

Both take paths in physical units (mm for LASA) and return the same units (mm^2, mm).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["swept_error_area", "dtw_distance", "quadrilateral_area"]


def _as_path(x, name: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if isinstance(x, Tensor) else x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
        raise ValueError(f"{name} must be a 2-D path of shape (T, 2), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _cross(o, a, b):
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) \
        - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _triangle(a, b, c):
    return 0.5 * np.abs(_cross(a, b, c))


def _intersection(p1, p2, p3, p4):
    """Where the segments p1-p2 and p3-p4 cross (arrays of points), and whether they do."""
    r = p2 - p1
    s = p4 - p3
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    q = p3 - p1
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (q[..., 0] * s[..., 1] - q[..., 1] * s[..., 0]) / denom
        u = (q[..., 0] * r[..., 1] - q[..., 1] * r[..., 0]) / denom
    hit = (denom != 0) & (t > 0) & (t < 1) & (u > 0) & (u < 1)
    point = p1 + np.where(hit, t, 0.0)[..., None] * r
    return point, hit


def quadrilateral_area(v0, v1, v2, v3) -> np.ndarray:
    """Area enclosed by the quadrilateral(s) v0-v1-v2-v3, self-intersecting ones included.

    A simple quadrilateral: the absolute shoelace area. A "bow tie" (edges v0-v1 and v2-v3
    cross at p, or edges v1-v2 and v3-v0 cross at q): the sum of its two lobes,
    ``|v0 p v3| + |p v1 v2|`` or ``|v0 v1 q| + |q v2 v3|`` (the shoelace formula would
    return their difference). Arrays of shape (..., 2) -> (...).
    """
    v0, v1, v2, v3 = (np.asarray(v, dtype=np.float64) for v in (v0, v1, v2, v3))
    shoelace = 0.5 * np.abs(_cross(v0, v1, v2) + _cross(v0, v2, v3))
    p, cross_a = _intersection(v0, v1, v2, v3)
    q, cross_b = _intersection(v1, v2, v3, v0)
    lobes_a = _triangle(v0, p, v3) + _triangle(p, v1, v2)
    lobes_b = _triangle(v0, v1, q) + _triangle(q, v2, v3)
    return np.where(cross_a, lobes_a, np.where(cross_b, lobes_b, shoelace))


def swept_error_area(reproduction, demonstration) -> float:
    """Swept error area (SEA) between a reproduced and a demonstrated 2-D path.

    The metric of Khansari-Zadeh & Billard ("Learning control Lyapunov function to ensure
    stability of dynamical system-based robot reaching motions", Robotics and Autonomous
    Systems 62(6), 2014), used since to compare methods on the LASA Handwriting Dataset: the
    two paths are compared sample by sample (the same time steps, both starting at the
    demonstration's start) and

        SEA = sum_{k=0}^{T-2} A(x_hat_k, x_hat_{k+1}, x_{k+1}, x_k)

    where A is the area of the quadrilateral between the two paths over one step. Here A is
    the exact enclosed area (:func:`quadrilateral_area`: the shoelace formula, and both lobes
    of a step where the paths cross). Implementations differ in A: the shoelace formula
    alone returns the *difference* of the lobes of a crossing step, and M. Saveriano's
    LASA benchmark code (``swept_area_error.m``, 2021) takes the convex hull of the four
    points, which also counts the notch of a concave step. All agree on convex steps. It is
    0 only when the paths coincide sample by sample.

    Parameters
    ----------
    reproduction, demonstration : Tensor or array, shape (T, 2)
        Same number of samples T >= 1 (one sample: 0).

    Returns
    -------
    float, in squared units of the inputs (mm^2 for LASA).
    """
    x_hat = _as_path(reproduction, "reproduction")
    x = _as_path(demonstration, "demonstration")
    if x_hat.shape != x.shape:
        raise ValueError(f"reproduction {x_hat.shape} and demonstration {x.shape} must have the "
                         "same number of samples; roll the reproduction out for len(demonstration) "
                         "steps")
    if x.shape[0] < 2:
        return 0.0
    return float(quadrilateral_area(x_hat[:-1], x_hat[1:], x[1:], x[:-1]).sum())


def dtw_distance(reproduction, demonstration) -> float:
    """RMS distance along the optimal DTW alignment of two paths (units of the inputs).

    ``sqrt(C / L)`` where C is the summed squared Euclidean distance of the aligned sample
    pairs on the optimal DTW path (:func:`torchmosaic.dtw.dtw` returns ``sqrt(C)``, as
    tslearn's ``dtw``) and L the number of pairs on that path. Unlike the SEA it forgives
    timing differences: a reproduction that traces the same curve at another speed scores
    near 0. The paths may have different lengths and any dimension D.

    Parameters
    ----------
    reproduction : Tensor or array, shape (T1, D)
    demonstration : Tensor or array, shape (T2, D)

    Returns
    -------
    float
    """
    from torchmosaic.dtw import dtw

    x = torch.as_tensor(np.asarray(reproduction.detach().cpu() if isinstance(reproduction, Tensor)
                                   else reproduction, dtype=np.float64))
    y = torch.as_tensor(np.asarray(demonstration.detach().cpu() if isinstance(demonstration, Tensor)
                                   else demonstration, dtype=np.float64))
    if x.dim() != 2 or y.dim() != 2 or x.shape[1] != y.shape[1] or not len(x) or not len(y):
        raise ValueError(f"paths must be (T, D) with the same D, got {tuple(x.shape)} and "
                         f"{tuple(y.shape)}")
    value, paths = dtw(x[None], y[None], return_path=True, backend="torch")
    return float(value[0]) / math.sqrt(len(paths[0]))
