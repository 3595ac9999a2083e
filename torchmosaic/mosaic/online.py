"""The online path of :meth:`MosaicMixer.step`: precomputed quadratic forms in float64 numpy.

Each Gaussian component's log-density is a quadratic form in the physical query ``x``
(``n`` numbers), ``log w_k N(A x + b) = x^T Q_k x + l_k^T x + c_k``, and each inverse
component's conditional mean (eq. 8) is affine in ``x``. So with the features

    phi(x) = [1, x (n), x_i x_j for i <= j (n (n + 1) / 2)]

every log-density and every conditional mean of every module is one product
``phi(x) @ W`` with a matrix ``W`` precomputed from the parameters. The forward models
take ``x = (s_t, s_{t-1}, a_{t-1})``, the inverse models ``x = (s_t, s*_{t+1}, a_{t-1})``:
``n = 2 d_s + d_a`` either way (two products per step, because ``s*_{t+1}`` depends on the
responsibilities the first one gives).

The pure functions (:func:`~torchmosaic.gmm.quadratic.quadratic_features`,
:func:`~torchmosaic.gmm.quadratic.gaussian_log_density_columns`,
:func:`~torchmosaic.gmm.quadratic.affine_columns`) live with the other Gaussian code in
:mod:`torchmosaic.gmm.quadratic`; :class:`_FastPath` assembles them for a mixer.
"""

from __future__ import annotations

import numpy as np
import torch

from torchmosaic.gmm import conditional_terms
from torchmosaic.gmm.quadratic import (
    QuadraticFeatures,
    affine_columns,
    gaussian_log_density_columns,
    n_quadratic_features,
    quadratic_features,
)

__all__ = ["QuadraticFeatures", "n_quadratic_features", "quadratic_features",
           "gaussian_log_density_columns", "affine_columns"]



# ----------------------------------------------------------------------------------------
# a mixer's snapshot
# ----------------------------------------------------------------------------------------

class _FastPath:
    """Float64 numpy snapshot of a mixer's models for :meth:`MosaicMixer.step`.

    Per-module sums use a global maximum for the exponentials (one reduction instead of one
    per module); a module whose sum underflows falls back to exact per-module log-sum-exp.
    The result equals the torch path up to float64 rounding of the expanded quadratic.
    """

    def __init__(self, mixer) -> None:
        modules = list(mixer.internal_models)
        self.n_modules = len(modules)
        self.d_s, self.d_a = modules[0].d_s, modules[0].d_a
        self.conditional = mixer.responsibility == "conditional"
        f_sizes = [m.forward_model.n_components for m in modules]
        i_sizes = [m.inverse_model.n_components for m in modules]
        self.f_offsets = np.cumsum([0] + f_sizes)
        self.i_offsets = np.cumsum([0] + i_sizes)
        # forward: columns [joint (sum f_sizes) | inputs marginal (sum f_sizes, conditional)]
        f_cols = [self._forward_columns(m.forward_model) for m in modules]
        joint = np.concatenate([c[0] for c in f_cols], axis=1)
        if self.conditional:
            marginal = np.concatenate([c[1] for c in f_cols], axis=1)
            self.f_matrix = np.ascontiguousarray(np.concatenate([joint, marginal], axis=1))
        else:
            self.f_matrix = np.ascontiguousarray(joint)
        # inverse: columns [log beta numerator (sum i_sizes) | conditional means (d_a each)]
        i_cols = [self._inverse_columns(m.inverse_model) for m in modules]
        self.i_matrix = np.ascontiguousarray(np.concatenate(
            [np.concatenate([c[0] for c in i_cols], axis=1),
             np.concatenate([c[1] for c in i_cols], axis=1)], axis=1))
        self.n_inverse = int(self.i_offsets[-1])
        n_f = int(self.f_offsets[-1])
        # indicator matrices for per-module sums
        self.f_indicator = np.zeros((self.n_modules, n_f))
        self.i_indicator = np.zeros((self.n_modules, self.n_inverse))
        for j in range(self.n_modules):
            self.f_indicator[j, self.f_offsets[j]:self.f_offsets[j + 1]] = 1.0
            self.i_indicator[j, self.i_offsets[j]:self.i_offsets[j + 1]] = 1.0
        self.one_hot = np.eye(self.n_modules)
        # reference increments (K, L, d_s), each held at its last value
        lengths = [m.reference.shape[0] for m in modules]
        self.increments = np.zeros((self.n_modules, max(max(lengths), 1), self.d_s))
        for j, m in enumerate(modules):
            inc = m.reference_increments.detach().double().cpu().numpy()
            if inc.size:
                self.increments[j, :inc.shape[0]] = inc
                self.increments[j, inc.shape[0]:] = inc[-1]
            else:
                self.increments[j] = np.nan  # only used when s_next_desired is None
        if self.d_s == 1:
            self.progress = [tuple(v.detach().double().cpu().numpy() for v in m.progress_table)
                             for m in modules]
        else:   # nearest reference sample: its states (M, d_s) and increments (M, d_s)
            self.progress = [(m.reference[:, :self.d_s].detach().double().cpu().numpy(),
                              m.reference_increments.detach().double().cpu().numpy())
                             for m in modules]
        n = 2 * self.d_s + self.d_a
        self.forward_features = QuadraticFeatures(n)   # x = (s_t, s_prev, a_prev)
        self.inverse_features = QuadraticFeatures(n)   # x = (s_t, s_next, a_prev)
        ds = self.d_s
        f, i = self.forward_features.x, self.inverse_features.x
        #: views into the two queries: s_t, s_prev, a_prev | s_t, s_next, a_prev
        self.views = (f[:ds], f[ds:2 * ds], f[2 * ds:], i[:ds], i[ds:2 * ds], i[2 * ds:])

    # -- building the matrices --------------------------------------------------------------

    @staticmethod
    def _params(model):
        gmm = model.gmm
        weights = gmm.weights.detach().double().cpu().numpy()
        means = gmm.means.detach().double().cpu().numpy()
        cov = gmm.covariances.detach().double().cpu().numpy()
        a, b = model.affine_parameters()
        return np.log(weights), means, cov, a, b

    def _forward_columns(self, model) -> tuple[np.ndarray, np.ndarray]:
        log_w, means, cov, a, b = self._params(model)
        joint = gaussian_log_density_columns(log_w, means, cov, a, b)
        joint[0] += np.log(np.abs(np.linalg.det(a)))
        cols = list(model.INPUTS)
        marginal = gaussian_log_density_columns(log_w, means[:, cols], cov[:, cols][:, :, cols],
                                                a[cols], b[cols])
        marginal[0] += np.log(np.abs(np.linalg.det(a[np.ix_(cols, cols)])))
        return joint, marginal

    def _inverse_columns(self, model) -> tuple[np.ndarray, np.ndarray]:
        log_w, means, cov, a, b = self._params(model)
        ins, outs, law = list(model.INPUTS), list(model.OUTPUTS), list(model.LAW)
        # eq. 8 in latent coordinates: z_out = mu_o + R (z_law - mu_law), R = S_ol S_ll^{-1},
        # from the same function as the torch GMR (law: the inputs the means see)
        gain = conditional_terms(torch.from_numpy(cov), law, outs)[2].numpy()  # (K,o,l)
        a_in, b_in = a[np.ix_(law, ins)], b[law]         # latent law inputs from physical x
        gate = list(model.GATE)                         # eq. 12 on the gate's marginal
        beta = gaussian_log_density_columns(log_w, means[:, gate], cov[:, gate][:, :, gate],
                                            a[np.ix_(gate, ins)], b[gate])
        scale = model.scale.detach().double().cpu().numpy()[outs]
        loc = model.loc.detach().double().cpu().numpy()[outs]
        # physical a_t = z_out * scale + loc + x[base]: affine in the physical inputs
        matrix = np.einsum("ij,kmj->kim", a_in.T, gain) * scale               # (K, n, d_a)
        base = model.base.tolist()
        for o, c in enumerate(outs):
            if base[c] >= 0:
                matrix[:, ins.index(base[c]), o] += 1.0
        bias = (np.einsum("kmj,kj->km", gain, b_in - means[:, law]) + means[:, outs]) * scale + loc
        return beta, affine_columns(matrix, bias)

    # -- per step ---------------------------------------------------------------------------

    def _module_sums(self, log_terms: np.ndarray, indicator: np.ndarray, offsets
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Per-module ``sum exp(log_terms)`` scaled by a common factor, and the terms."""
        terms = np.exp(log_terms - log_terms.max())
        sums = indicator @ terms
        if sums.min() > 0.0:
            return sums, terms
        # exact fallback: per-module maxima (log sums relative to the best module)
        maxima = np.array([log_terms[offsets[j]:offsets[j + 1]].max()
                           for j in range(len(offsets) - 1)])
        terms = np.exp(log_terms - np.repeat(maxima, np.diff(offsets)))
        return indicator @ terms, terms

    def _log_sums(self, log_terms: np.ndarray, offsets) -> np.ndarray:
        """Exact per-module log-sum-exp."""
        out = np.empty(len(offsets) - 1)
        for j in range(len(out)):
            part = log_terms[offsets[j]:offsets[j + 1]]
            peak = part.max()
            out[j] = peak + np.log(np.exp(part - peak).sum())
        return out

    def log_likelihoods(self, phi: np.ndarray) -> np.ndarray:
        """Per-module log-likelihoods (K,), joint (eq. 13) or conditional.

        Parameters
        ----------
        phi : ndarray, shape (1 + n + n (n + 1) / 2,)
            :attr:`forward_features` of ``(s_t, s_prev, a_prev)``.
        """
        log_terms = phi @ self.f_matrix
        n = int(self.f_offsets[-1])
        if not self.conditional:
            peak = log_terms.max()
            sums = self.f_indicator @ np.exp(log_terms - peak)
            if sums.min() > 0.0:
                return np.log(sums) + peak
            return self._log_sums(log_terms, self.f_offsets)
        return (self._log_sums(log_terms[:n], self.f_offsets)
                - self._log_sums(log_terms[n:], self.f_offsets))

    def responsibilities(self, phi: np.ndarray) -> np.ndarray:
        """Unfiltered responsibilities (K,) from the forward models (eq. 13)."""
        if not self.conditional:
            log_terms = phi @ self.f_matrix
            # one global maximum: the best module's sum is >= 1, a module whose sum
            # underflows has a responsibility below 1e-300 anyway
            sums = self.f_indicator @ np.exp(log_terms - log_terms.max())
            return sums / sums.sum()                                       # eq. 13
        scores = self.log_likelihoods(phi)
        scores = np.exp(scores - scores.max())
        return scores / scores.sum()

    def commands(self, phi: np.ndarray) -> np.ndarray:
        """Each inverse model's GMR command (K, d_a) (eqs. 8, 10, 12).

        Parameters
        ----------
        phi : ndarray
            :attr:`inverse_features` of ``(s_t, s_next, a_prev)``.
        """
        out = phi @ self.i_matrix
        n = self.n_inverse
        log_beta = out[:n]
        means = out[n:].reshape(n, self.d_a)
        sums, terms = self._module_sums(log_beta, self.i_indicator, self.i_offsets)
        weighted = self.i_indicator * terms                                # (M, K)
        return (weighted @ means) / sums[:, None]                          # eqs. 10, 12

    def command_at(self, x: np.ndarray) -> np.ndarray:
        """:meth:`commands` for the inverse query ``x = (s_t, s_next, a_prev)``, shape (n,)."""
        self.inverse_features.x[:] = x
        return self.commands(self.inverse_features())
