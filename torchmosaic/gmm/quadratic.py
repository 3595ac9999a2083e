"""The compiled query: Gaussian mixtures and GMR at one query at a time, in float64 numpy.

For a query ``u`` of ``n`` numbers, each weighted component's log-density is a quadratic in
``u`` and each GMR conditional mean (eq. 8) is affine in it. With the features

    phi(u) = [1, u (n), u_i u_j for i <= j (n (n + 1) / 2)]

all of them are one product ``phi(u) @ W``. The coefficients come from
:func:`torchmosaic.gmm.density.quadratic_coefficients` (the expanded form that EM and the
batched GMR evaluate too), with the exact whitened form for the few components the expansion
would round badly (:func:`~torchmosaic.gmm.density.expansion_is_inexact`). This module only
re-expresses them in other coordinates (:meth:`QueryColumns.reexpress`) and evaluates them
(:class:`CompiledQuery`); it derives no density of its own.

Two callers: the single GMR query
(:meth:`torchmosaic.gmm.regression.GaussianMixtureRegression.forward`, one mixture) and the
online MOSAIC step (:mod:`torchmosaic.mosaic.online`, one mixture per module, several
modules stacked in one matrix). Per-op overhead dominates at these sizes, so a query is a
handful of numpy calls on preallocated buffers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from torchmosaic.gmm.density import (
    expansion_is_inexact,
    log_normalizer,
    precision_factors,
    quadratic_coefficients,
)

__all__ = ["QuadraticFeatures", "QueryColumns", "CompiledQuery", "mixture_columns",
           "n_quadratic_features", "quadratic_features", "feature_map"]

# A group whose sum of exp(log term - the group's largest normaliser) falls below this has
# left the range where float64 keeps full relative precision; it is redone exactly.
_TINY = 1e-250


def n_quadratic_features(n: int) -> int:
    """Length of ``phi(x)`` for ``n`` variables: ``1 + n + n (n + 1) / 2``."""
    return 1 + n + n * (n + 1) // 2


def quadratic_features(x: np.ndarray) -> np.ndarray:
    """``phi(x) = [1, x, x_i x_j (i <= j, row-major)]``.

    Parameters
    ----------
    x : ndarray, shape (..., n)

    Returns
    -------
    ndarray, shape (..., 1 + n + n (n + 1) / 2)
    """
    x = np.asarray(x, dtype=np.float64)
    rows, cols = np.triu_indices(x.shape[-1])
    ones = np.ones((*x.shape[:-1], 1))
    return np.concatenate([ones, x, x[..., rows] * x[..., cols]], axis=-1)


def feature_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The matrix ``T`` with ``phi(a x + b) = T @ phi(x)``.

    Parameters
    ----------
    a : ndarray, shape (d, n)
    b : ndarray, shape (d,)

    Returns
    -------
    ndarray, shape (1 + d + d (d + 1) / 2, 1 + n + n (n + 1) / 2)
    """
    d, n = a.shape
    out = np.zeros((n_quadratic_features(d), n_quadratic_features(n)))
    out[0, 0] = 1.0
    out[1:1 + d, 0] = b
    out[1:1 + d, 1:1 + n] = a
    i, j = np.triu_indices(d)
    r, c = np.triu_indices(n)
    # z_i z_j = b_i b_j + (b_i a_j + b_j a_i) . x + sum_rc a_ir a_jc x_r x_c
    out[1 + d:, 0] = b[i] * b[j]
    out[1 + d:, 1:1 + n] = b[i, None] * a[j] + b[j, None] * a[i]
    pair = a[i][:, :, None] * a[j][:, None, :]                        # (P_d, n, n)
    pair = pair + pair.transpose(0, 2, 1)                             # x_r x_c and x_c x_r
    out[1 + d:, 1 + n:] = pair[:, r, c] * np.where(r == c, 0.5, 1.0)
    return out


@dataclass
class QueryColumns:
    """One mixture's coefficients against ``phi(u)``.

    Attributes
    ----------
    log_terms : ndarray, shape (F, K)
        ``phi(u) @ log_terms[:, k] = log w_k + log N_k(u)`` (the expanded form).
    peaks : ndarray, shape (K,)
        The largest value each log term takes (its normaliser ``log w_k - log|L_k| - ...``).
    values : ndarray, shape (F, K * m)
        Column ``k m + o``: output o of component k, affine in ``u`` (m may be 0).
    n_values : int
        ``m``.
    exact : tuple of ndarray, optional
        ``(index (R,), whiten (R, g, n), shift (R, g))``: components whose expanded form
        would round badly, evaluated as ``peaks_r - |whiten_r u + shift_r|^2 / 2`` instead.
    """

    log_terms: np.ndarray
    peaks: np.ndarray
    values: np.ndarray
    n_values: int
    exact: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def n_components(self) -> int:
        return self.log_terms.shape[1]

    def reexpress(self, a: np.ndarray, b: np.ndarray, log_jacobian: float = 0.0
                  ) -> QueryColumns:
        """The same columns against ``phi(x)`` for ``u = a x + b``.

        Parameters
        ----------
        a : ndarray, shape (n, n_new)
        b : ndarray, shape (n,)
        log_jacobian : float
            Added to every log term (``log|det du/dx|`` for a density in ``x``).
        """
        t = feature_map(a, b).T                                       # (F_new, F)
        log_terms = t @ self.log_terms
        log_terms[0] += log_jacobian
        exact = None
        if self.exact is not None:
            index, whiten, shift = self.exact
            exact = (index, whiten @ a, np.einsum("rgn,n->rg", whiten, b) + shift)
        return QueryColumns(log_terms, self.peaks + log_jacobian, t @ self.values,
                            self.n_values, exact)


def mixture_columns(log_weights: torch.Tensor, means: torch.Tensor, covariances: torch.Tensor
                    ) -> tuple[QueryColumns, np.ndarray]:
    """A Gaussian mixture's log-density columns, against ``phi(z - center)``.

    Parameters
    ----------
    log_weights : Tensor, shape (K,)
    means : Tensor, shape (K, D)
    covariances : Tensor, shape (K, D, D)

    Returns
    -------
    columns : QueryColumns
        No values (m = 0).
    center : ndarray, shape (D,)
        The weighted mean of the means, which keeps the expansion's terms small.
    """
    log_weights, means, covariances = (t.detach().double().cpu()
                                       for t in (log_weights, means, covariances))
    d = means.shape[-1]
    chol, inv_chol, precision = precision_factors(covariances)
    log_norm = log_normalizer(log_weights, chol)
    center = log_weights.exp() @ means
    shifted = means - center
    rows, cols = torch.triu_indices(d, d)
    coef = quadratic_coefficients(log_norm, shifted, precision, rows, cols)
    exact = expansion_is_inexact(shifted, covariances.diagonal(dim1=-2, dim2=-1),
                                 precision).nonzero()[:, 0]
    whitened = None
    if exact.numel():
        whiten = inv_chol[exact]                                      # (R, D, D)
        shift = -(whiten @ shifted[exact].unsqueeze(-1)).squeeze(-1)  # L^-1 (0 - mu_r)
        whitened = (exact.numpy(), whiten.numpy(), shift.numpy())
    return (QueryColumns(coef.numpy(), log_norm.numpy(), np.zeros((coef.shape[0], 0)), 0,
                         whitened), center.numpy())


class QuadraticFeatures:
    """``phi(x)`` for one query at a time, written into a preallocated buffer.

    Parameters
    ----------
    n : int
        Number of variables.
    rows : int, optional
        That many queries side by side, one per group of a :class:`CompiledQuery` (group g
        reads query g). None: one query.
    shared : int
        With ``rows``: the first ``shared`` variables are the same in every query and held
        once, so ``phi`` is ``phi`` of all the variables without the products of two
        queries' own variables (``1 + s + R r`` numbers and then the products, for ``r = n -
        s`` own variables per query); :meth:`positions` says where each query's ``phi``
        lies in it.

    Attributes
    ----------
    x : ndarray, shape (n,) or (rows, n - shared)
        Write the query here (a view into the buffer): the variables, or each query's own.
    shared_x : ndarray, shape (shared,)
        With ``rows``: the shared variables.
    """

    def __init__(self, n: int, rows: int | None = None, shared: int = 0) -> None:
        self.n = int(n)
        self.n_rows = None if rows is None else int(rows)
        if rows is None:
            f = n_quadratic_features(self.n)
            self.phi = np.zeros(f)
            self.phi[0] = 1.0
            self.x = self.phi[1:1 + self.n]             # a view: write the query here
            i, j = np.triu_indices(self.n)
            self.rows, self.cols = 1 + i, 1 + j          # the pairs i <= j in the buffer
            self._quad = self.phi[1 + self.n:]
            return
        if not 0 <= shared <= self.n:
            raise ValueError(f"shared={shared} must be in 0..n={self.n}")
        own = self.n - shared
        # each query's variables as positions in the buffer: shared first, then its own
        self.variables = np.concatenate(
            [np.broadcast_to(1 + np.arange(shared), (self.n_rows, shared)),
             1 + shared + np.arange(self.n_rows * own).reshape(self.n_rows, own)], axis=1)
        n_linear = 1 + shared + self.n_rows * own
        pairs = {}                                      # (position, position) -> its slot
        for variables in self.variables:
            for i, j in zip(*np.triu_indices(self.n)):
                pairs.setdefault((variables[i], variables[j]), n_linear + len(pairs))
        self._pairs = pairs
        self.phi = np.zeros(n_linear + len(pairs))
        self.phi[0] = 1.0
        self.shared_x = self.phi[1:1 + shared]
        self.x = self.phi[1 + shared:n_linear].reshape(self.n_rows, own)
        self.rows, self.cols = (np.array([p[k] for p in pairs]) for k in (0, 1))
        self._quad = self.phi[n_linear:]

    def positions(self, row: int) -> np.ndarray:
        """Where query ``row``'s ``phi`` (1 + n + n (n + 1) / 2 numbers, in
        :func:`quadratic_features`' order) lies in the buffer, shape (F,)."""
        variables = self.variables[row]
        i, j = np.triu_indices(self.n)
        return np.concatenate([[0], variables, [self._pairs[(variables[a], variables[b])]
                                                 for a, b in zip(i, j)]]).astype(np.intp)

    def __call__(self) -> np.ndarray:
        """``phi`` of the query in :attr:`x`, flat (the buffer is reused)."""
        phi = self.phi
        np.multiply(phi[self.rows], phi[self.cols], out=self._quad)
        return phi


class CompiledQuery:
    """Groups of mixtures (:class:`QueryColumns`) evaluated at one query by one product.

    Each group's log terms are stored relative to the group's largest normaliser, so
    ``exp`` of the product is the group's terms up to one known constant and the sums need
    no maximum; a group whose sum underflows (a query hundreds of nats from every one of its
    components) is redone with its own maximum.

    Parameters
    ----------
    groups : sequence of QueryColumns
        Over the same ``n`` variables and ``m`` values.
    features : QuadraticFeatures, optional
        The feature buffer to read (shared between queries on the same variables); a new
        one if None. With one row per group (``QuadraticFeatures(n, rows=len(groups),
        shared=s)``) each group is evaluated at its own query, still by one product: the
        rows of the variables all share are held once, each group's own in its block.

    Attributes
    ----------
    x : ndarray, shape (n,) or (G, n - shared)
        Write the query here (a view into the features); with rows, each group's own
        variables (the shared ones in ``features.shared_x``).
    terms : ndarray, shape (K,)
        ``exp(log term - its group's peak)`` at the last :meth:`evaluate`.
    """

    def __init__(self, groups: Sequence[QueryColumns], features: QuadraticFeatures | None = None
                 ) -> None:
        groups = list(groups)
        n_features = groups[0].log_terms.shape[0]
        n = int(round((math.sqrt(8 * n_features + 1) - 3) / 2))
        if n_quadratic_features(n) != n_features:
            raise ValueError(f"{n_features} coefficient rows are no phi(x) length")
        self.features = QuadraticFeatures(n) if features is None else features
        if self.features.n != n:
            raise ValueError(f"features over {self.features.n} variables for columns over {n}")
        self.x = self.features.x
        self.n_values = m = groups[0].n_values
        sizes = [g.n_components for g in groups]
        self.n_groups = len(groups)
        self.n_terms = k = sum(sizes)
        self.offsets = np.cumsum([0] + sizes)
        #: each group's largest normaliser, the constant taken out of its terms
        self.group_peaks = [float(g.peaks.max()) for g in groups]
        shift = np.repeat(self.group_peaks, sizes)
        log_terms = np.concatenate([g.log_terms for g in groups], axis=1)
        log_terms[0] -= shift
        # each component's m values, then a constant 1 (so one product gives the sums too)
        values = np.zeros((n_features, k, m + 1 if m else 0))
        if m:
            values[:, :, :m] = np.concatenate([g.values for g in groups], axis=1).reshape(
                n_features, k, m)
            values[0, :, m] = 1.0
        matrix = np.concatenate([log_terms, values.reshape(n_features, -1)], axis=1)
        component_group = np.repeat(np.arange(self.n_groups), sizes)   # (K,)
        stacked = self.features.n_rows is not None
        if stacked:   # group g's columns read query g's phi, where it lies in the buffer
            if self.features.n_rows != self.n_groups:
                raise ValueError(f"features with {self.features.n_rows} rows for "
                                 f"{self.n_groups} groups")
            column_group = np.concatenate([component_group,
                                           np.repeat(component_group, values.shape[-1])])
            placed = np.zeros((self.features.phi.shape[0], matrix.shape[1]))
            for g in range(self.n_groups):
                columns = column_group == g
                placed[np.ix_(self.features.positions(g), columns)] = matrix[:, columns]
            matrix = placed
        self.matrix = np.ascontiguousarray(matrix)
        self.indicator = np.zeros((k, self.n_groups))                 # component -> group
        for j in range(self.n_groups):
            self.indicator[self.offsets[j]:self.offsets[j + 1], j] = 1.0
        self.spread = np.ascontiguousarray(self.indicator.T)          # group -> component
        exact = [(g.exact, off) for g, off in zip(groups, self.offsets) if g.exact is not None]
        self._exact = None
        if exact:
            index = np.concatenate([e[0] + off for e, off in exact])
            whiten = np.concatenate([e[1] for e, _ in exact])        # (R, g, n), one g
            shift_r = np.concatenate([e[2] for e, _ in exact])
            peaks = np.concatenate([g.peaks for g in groups])[index] - shift[index]
            # what each exact component reads: x, or where its group's variables lie
            self._exact = (index, whiten, shift_r, peaks,
                           self.features.variables[component_group[index]] if stacked
                           else None)
        # buffers, and views into them made once (a view costs as much as a small op)
        self._out = np.empty(self.matrix.shape[1])
        self._log = self._out[:k]
        self._values_ext = self._out[k:].reshape(k, values.shape[-1])
        self._values = self._values_ext[:, :m]
        self.terms = np.empty(k)
        self._ones = np.ones(k)
        self._terms_column = self.terms[:, None]
        self._weighted = np.empty((k, values.shape[-1]))
        self._group_totals = np.empty((self.n_groups, values.shape[-1]))
        self._group_values = self._group_totals[:, :m]    # sum of terms * values per group
        self._group_sums = self._group_totals[:, m] if m else None  # sum of terms per group
        self._group_sums_column = self._group_totals[:, m:m + 1]    # the same, (G, 1)

    def evaluate(self) -> np.ndarray:
        """Evaluate every column at the query in :attr:`x`; the methods below read the result.

        Returns
        -------
        values : ndarray, shape (K, m)
            Each component's values (a buffer, overwritten by the next call). The terms
            ``exp(log term - its group's peak)`` are kept in :attr:`terms`.
        """
        np.dot(self.features(), self.matrix, out=self._out)
        if self._exact is not None:
            index, whiten, shift, peaks, variables = self._exact
            z = (np.einsum("rgn,n->rg", whiten, self.x) if variables is None   # (R, g)
                 else np.einsum("rgn,rn->rg", whiten, self.features.phi[variables])) + shift
            self._log[index] = peaks - 0.5 * (z * z).sum(-1)
        np.exp(self._log, out=self.terms)
        return self._values

    def _rescale(self) -> list[float]:
        """Put the terms of the last :meth:`evaluate` relative to each group's own maximum
        (for a group whose sum underflowed); returns the log of each group's constant."""
        top = np.maximum.reduceat(self._log, self.offsets[:-1])
        top = np.where(np.isfinite(top), top, 0.0)        # a group of -inf terms stays -inf
        np.exp(self._log - np.repeat(top, np.diff(self.offsets)), out=self.terms)
        return [p + t for p, t in zip(self.group_peaks, top.tolist())]

    def log_sums(self) -> list[float]:
        """Each group's log-sum-exp of its log terms (the mixture's log-density), at the
        last :meth:`evaluate`, as G floats."""
        sums = np.dot(self.terms, self.indicator).tolist()
        offsets = self.group_peaks
        if min(sums) < _TINY:
            offsets = self._rescale()
            sums = np.dot(self.terms, self.indicator).tolist()
        return [math.log(s) + o if s > 0.0 else -math.inf for s, o in zip(sums, offsets)]

    def weights(self) -> np.ndarray:
        """The terms of the last :meth:`evaluate` normalized in each group (GMR's eq. 12
        for one group), a new array (K,)."""
        terms = self.terms
        if self.n_groups == 1:                      # GMR: one float, no reductions
            total = np.dot(terms, self._ones)
            if total < _TINY:
                self._rescale()
                total = np.dot(terms, self._ones)
            return terms / total
        sums = np.dot(terms, self.indicator)
        if min(sums.tolist()) < _TINY:
            self._rescale()
            sums = np.dot(terms, self.indicator)
        return terms * np.dot(1.0 / sums, self.spread)

    def _sum_groups(self) -> tuple[np.ndarray, np.ndarray]:
        """Per group: the sum of terms times values (G, m) and the sum of terms (G,)."""
        np.multiply(self._terms_column, self._values_ext, out=self._weighted)
        np.dot(self.spread, self._weighted, out=self._group_totals)
        if min(self._group_sums.tolist()) < _TINY:
            self._rescale()
            np.multiply(self._terms_column, self._values_ext, out=self._weighted)
            np.dot(self.spread, self._weighted, out=self._group_totals)
        return self._group_values, self._group_sums

    def blend(self, group_weights: np.ndarray) -> np.ndarray:
        """``sum_g group_weights_g E_g[values]`` at the last :meth:`evaluate`: each group's
        mean of its components' values under its normalized terms (GMR's eq. 10), blended.

        Parameters
        ----------
        group_weights : ndarray, shape (G,)

        Returns
        -------
        ndarray, shape (m,), a new array.
        """
        totals, sums = self._sum_groups()
        return np.dot(group_weights / sums, totals)

    def group_means(self) -> np.ndarray:
        """Each group's mean of its values (eq. 10 per mixture) at the last :meth:`evaluate`,
        a new array (G, m)."""
        totals, _ = self._sum_groups()
        return totals / self._group_sums_column
