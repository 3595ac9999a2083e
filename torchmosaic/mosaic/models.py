"""The forward and inverse models of one module and their fitting (paper sec. 3.2.3, 4.3.2).

Each module (one cluster of demonstrations, one strategy) is an :class:`InternalModel`: a
:class:`ForwardModel`, a GMM over ``(s_t, s_{t-1}, a_{t-1})`` that anticipates the next
state (eq. 5), and an :class:`InverseModel`, a GMM over ``(s_t, s*_{t+1}, a_{t-1}, a_t)``
that gives the command (eq. 14's expectation). ``s`` has ``d_s >= 1`` channels and ``a``
``d_a >= 1`` (the column layout of :class:`torchmosaic.task.Task`); in the bottle task
``s`` is the cap angle (rad) and ``a = (torque [N·m], grip force [N])``.

State arguments may drop their trailing axis when ``d_s = 1``: with ``a_prev`` of shape
``(..., d_a)``, a state of shape ``(...)`` is read as ``(..., 1)``, and the states these
methods return are then of shape ``(...)`` too.

Features. Each model keeps its GMM in standardized *difference* coordinates: the forward
model stores ``s_t - s_{t-1}`` in place of ``s_t``; the inverse model stores
``s*_{t+1} - s_t`` and ``a_t - a_{t-1}`` in place of ``s*_{t+1}`` and ``a_t`` (channel by
channel); then every column is standardized. This map is linear with a triangular matrix,
so likelihoods and GMR conditionals are *exactly* those of the paper's GMM on the raw
columns (up to the constant log-Jacobian, which the likelihoods include), but the
covariances stay well conditioned: at 100 Hz ``s_t`` and ``s_{t-1}`` differ by about
1e-3 rad, which ``reg_covar`` would otherwise swamp.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from torchmosaic.gmm import (
    GaussianMixture,
    component_log_prob,
    conditional_terms,
    mixture_log_prob,
    select_n_components,
)
from torchmosaic.gmm.selection import N_FOLDS, PATIENCE

__all__ = [
    "ForwardModel",
    "InverseModel",
    "InternalModel",
    "fit_forward_model",
    "fit_inverse_model",
    "fit_internal_model",
    "PROGRESS_ONSET",
    "INVERSE_INPUTS",
]

#: What an inverse model's command is conditioned on (:class:`InverseModel`).
INVERSE_INPUTS = ("chain", "state_gate", "state", "all")

#: ``desired="progress"`` counts a cap as moving past this displacement (rad): under load the
#: wrist twists a few mrad on its finger contacts before the cap turns, and the
#: demonstrations' motion capture has 3.5 mrad of noise. Used when ``d_s = 1`` only.
PROGRESS_ONSET = 0.02


# ----------------------------------------------------------------------------------------
# the feature map shared by the forward and inverse models
# ----------------------------------------------------------------------------------------

class _LatentGMM(nn.Module):
    """A GaussianMixture over latent coordinates ``z_i = (x_i - x_{base_i} - loc_i) / scale_i``.

    ``base_i = -1`` means no difference is taken for column i. Bases must point to columns
    that are not themselves differenced (one level), which makes the map triangular with
    unit diagonal before scaling, so ``log|det dz/dx| = -sum(log scale)``.
    """

    def __init__(self, gmm: GaussianMixture, base: Sequence[int],
                 loc: Tensor | None = None, scale: Tensor | None = None) -> None:
        super().__init__()
        d = _n_features(gmm)
        base = [int(b) for b in base]
        if len(base) != d:
            raise ValueError(f"base has {len(base)} entries but the GMM has {d} features")
        for i, b in enumerate(base):
            if b >= 0 and (b == i or base[b] >= 0):
                raise ValueError(f"feature {i} is differenced against {b}, which is itself "
                                 "differenced; use one level of differences")
        dtype = gmm.means.dtype
        self.gmm = gmm
        self.register_buffer("base", torch.tensor(base, dtype=torch.long))
        self.register_buffer("loc", torch.zeros(d, dtype=dtype) if loc is None
                             else torch.as_tensor(loc, dtype=dtype).clone())
        self.register_buffer("scale", torch.ones(d, dtype=dtype) if scale is None
                             else torch.as_tensor(scale, dtype=dtype).clone())

    @property
    def n_features(self) -> int:
        return int(self.base.numel())

    @property
    def n_components(self) -> int:
        return int(self.gmm.means.shape[0])

    def latent(self, x: Tensor, cols: Sequence[int] | None = None) -> Tensor:
        """Map physical features to the GMM's coordinates.

        Parameters
        ----------
        x : Tensor, shape (..., len(cols))
            Physical values of the columns ``cols`` (all columns if None). Every column
            differenced against must be among ``cols``.

        Returns
        -------
        Tensor, shape (..., len(cols))
        """
        cols = list(range(self.n_features)) if cols is None else list(cols)
        base = self.base.tolist()
        position = {c: j for j, c in enumerate(cols)}
        parts = []
        for j, c in enumerate(cols):
            value = x[..., j]
            if base[c] >= 0:
                if base[c] not in position:
                    raise ValueError(f"feature {c} needs feature {base[c]} among the inputs")
                value = value - x[..., position[base[c]]]
            parts.append(value)
        z = torch.stack(parts, dim=-1)
        return (z - self.loc[cols]) / self.scale[cols]

    def log_prob(self, x: Tensor, cols: Sequence[int] | None = None) -> Tensor:
        """Log-density in physical units of the columns ``cols`` (marginal if a subset).

        Parameters
        ----------
        x : Tensor, shape (..., len(cols))

        Returns
        -------
        Tensor, shape (...)
        """
        cols = list(range(self.n_features)) if cols is None else list(cols)
        z = self.latent(x, cols)
        log_jacobian = -torch.log(self.scale[cols]).sum()
        if len(cols) == self.n_features:
            return self.gmm.log_prob(z) + log_jacobian
        return _marginal_log_prob(self.gmm, z, cols) + log_jacobian

    def regress(self, x_in: Tensor, in_idx: Sequence[int], out_idx: Sequence[int],
                gate_idx: Sequence[int] | None = None) -> tuple[Tensor, Tensor]:
        """GMR (eqs. 8-12) of the physical outputs given physical inputs.

        Parameters
        ----------
        x_in : Tensor, shape (N, len(in_idx))
        gate_idx : sequence of int, optional
            The inputs eq. 12's weights are computed from (all of ``in_idx`` if None); see
            :class:`~torchmosaic.gmm.regression.GaussianMixtureRegression`. The gate must
            hold every column a gate column is differenced against.

        Returns
        -------
        mean : Tensor, shape (N, len(out_idx))
        covariance : Tensor, shape (N, len(out_idx), len(out_idx))
        """
        z_in = self.latent(x_in, in_idx)
        result = self.gmm.condition(list(in_idx), list(out_idx), gate_idx=gate_idx)(z_in)
        out = list(out_idx)
        scale = self.scale[out]
        mean = result.mean * scale + self.loc[out]
        base = self.base.tolist()
        position = {c: j for j, c in enumerate(in_idx)}
        shift = [x_in[..., position[base[c]]] if base[c] >= 0 else torch.zeros_like(x_in[..., 0])
                 for c in out]
        mean = mean + torch.stack(shift, dim=-1)
        covariance = result.covariance * scale[:, None] * scale[None, :]
        return mean, covariance

    def affine_parameters(self) -> tuple[np.ndarray, np.ndarray]:
        """``z = x @ A.T + b`` as float64 arrays ``A (D, D)``, ``b (D,)``."""
        d = self.n_features
        diff = np.eye(d)
        for i, b in enumerate(self.base.tolist()):
            if b >= 0:
                diff[i, b] = -1.0
        scale = self.scale.detach().double().cpu().numpy()
        loc = self.loc.detach().double().cpu().numpy()
        return diff / scale[:, None], -loc / scale


def _n_features(gmm: GaussianMixture) -> int:
    return int(gmm.n_features if hasattr(gmm, "n_features") else gmm.means.shape[-1])


def _marginal_log_prob(gmm: GaussianMixture, z: Tensor, cols: Sequence[int]) -> Tensor:
    """Log-density of the marginal mixture over ``cols`` (differentiable)."""
    cols = list(cols)
    cov = gmm.covariances[:, cols][:, :, cols]                   # (K, d, d)
    return mixture_log_prob(z, gmm.log_weights, gmm.means[:, cols], torch.linalg.cholesky(cov))


def as_states(x, d_s: int, batch_shape: torch.Size, name: str) -> tuple[Tensor, bool]:
    """A state argument as ``(..., d_s)``, and whether it came without the trailing axis.

    Parameters
    ----------
    x : Tensor, shape batch_shape + (d_s,), or batch_shape when ``d_s = 1``
    batch_shape : torch.Size
        The leading shape (that of ``a_prev`` without its last axis).
    """
    if x.shape == batch_shape and d_s == 1:
        return x.unsqueeze(-1), True
    if x.shape == (*batch_shape, d_s):
        return x, False
    hint = f" or {tuple(batch_shape)}" if d_s == 1 else ""
    raise ValueError(f"{name} must have shape {(*batch_shape, d_s)}{hint} (d_s = {d_s} state "
                     f"channels, leading axes those of a_prev), got {tuple(x.shape)}")


def _check_actions(a_prev: Tensor, d_a: int, name: str = "a_prev") -> None:
    if a_prev.dim() < 1 or a_prev.shape[-1] != d_a:
        raise ValueError(f"{name} must have shape (..., {d_a}) (d_a = {d_a} action channels), "
                         f"got {tuple(a_prev.shape)}")


# ----------------------------------------------------------------------------------------
# forward / inverse models
# ----------------------------------------------------------------------------------------

class ForwardModel(_LatentGMM):
    """Forward model: a GMM over ``(s_t, s_{t-1}, a_{t-1})`` (paper sec. 3.2.3).

    Parameters
    ----------
    gmm : GaussianMixture
        Mixture over ``2 d_s + d_a`` features in the model's latent coordinates (see the
        module doc); the bottle: ``(s_t, s_{t-1}, tau_{t-1}, F_{t-1})``, 4 features.
    differences : bool
        Whether the first ``d_s`` features are ``s_t - s_{t-1}`` (True) or ``s_t`` (False).
    loc, scale : Tensor, shape (2 d_s + d_a,), optional
        Standardization of the latent features (identity if None).
    d_s : int
        Number of state channels; ``d_a`` is the rest.

    Attributes
    ----------
    INPUTS : tuple of int
        Columns of ``(s_{t-1}, a_{t-1})``.
    OUTPUTS : tuple of int
        Columns of ``s_t`` (``OUTPUT`` is the same).
    """

    def __init__(self, gmm: GaussianMixture, *, differences: bool = True,
                 loc: Tensor | None = None, scale: Tensor | None = None, d_s: int = 1) -> None:
        d, d_s = _n_features(gmm), int(d_s)
        d_a = d - 2 * d_s
        if d_s < 1 or d_a < 1:
            raise ValueError(f"a forward model over (s_t, s_prev, a_prev) with d_s={d_s} needs "
                             f"2 d_s + d_a features with d_a >= 1; its GMM has {d}")
        base = ([d_s + i for i in range(d_s)] + [-1] * (d_s + d_a) if differences
                else [-1] * d)
        super().__init__(gmm, base, loc, scale)
        self.d_s, self.d_a = d_s, d_a
        self.INPUTS = tuple(range(d_s, d))
        self.OUTPUTS = self.OUTPUT = tuple(range(d_s))

    def predict(self, s_prev: Tensor, a_prev: Tensor) -> tuple[Tensor, Tensor]:
        """Anticipated next state (eq. 5, by GMR eqs. 6-12).

        Parameters
        ----------
        s_prev : Tensor, shape (N, d_s), or (N,) when d_s = 1
        a_prev : Tensor, shape (N, d_a)

        Returns
        -------
        mean : Tensor, shape (N, d_s), or (N,) for a state given as (N,)
            E[s_t | s_{t-1}, a_{t-1}].
        covariance : Tensor, shape (N, d_s, d_s), or the variance (N,) for a state (N,)
            Its covariance (law of total variance).
        """
        _check_actions(a_prev, self.d_a)
        s_prev, flat = as_states(s_prev, self.d_s, a_prev.shape[:-1], "s_prev")
        x_in = torch.cat([s_prev, a_prev], dim=-1)                      # (N, d_s + d_a)
        mean, cov = self.regress(x_in, self.INPUTS, self.OUTPUTS)
        if flat:
            return mean[..., 0], cov[..., 0, 0]
        return mean, cov

    def _joint(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        _check_actions(a_prev, self.d_a)
        batch = a_prev.shape[:-1]
        s_t = as_states(s_t, self.d_s, batch, "s_t")[0]
        s_prev = as_states(s_prev, self.d_s, batch, "s_prev")[0]
        return torch.cat([s_t, s_prev, a_prev], dim=-1)

    def log_likelihood(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """Joint log-likelihood ``log p(s_t, s_{t-1}, a_{t-1})`` (eq. 13's numerator).

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (..., d_s), or (...) when d_s = 1
        a_prev : Tensor, shape (..., d_a)

        Returns
        -------
        Tensor, shape (...)
        """
        return self.log_prob(self._joint(s_t, s_prev, a_prev))

    def conditional_log_likelihood(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """``log p(s_t | s_{t-1}, a_{t-1})``, the original MOSAIC's likelihood; shapes as above."""
        x = self._joint(s_t, s_prev, a_prev)
        return self.log_prob(x) - self.log_prob(x[..., self.d_s:], self.INPUTS)


class InverseModel(_LatentGMM):
    """Inverse model: a GMM over ``(s_t, s*_{t+1}, a_{t-1}, a_t)``.

    Parameters
    ----------
    gmm : GaussianMixture
        Mixture over ``2 d_s + 2 d_a`` features in the model's latent coordinates; the
        bottle: ``(s_t, s*_{t+1}, tau_{t-1}, F_{t-1}, tau_t, F_t)``, 6 features.
    differences : bool
        Whether ``s*_{t+1}`` and ``a_t`` are stored as increments (True) or raw (False).
    loc, scale : Tensor, shape (2 d_s + 2 d_a,), optional
        Standardization of the latent features.
    d_s : int
        Number of state channels; ``d_a`` is half the rest.
    inputs : {"chain", "state_gate", "state", "all"}
        What the command is conditioned on. ``"all"`` is the paper's GMR: eq. 12's weights
        and eq. 8's means on every input ``(s_t, s*_{t+1}, a_{t-1})``. ``"chain"`` (the
        default) commands the action channels in the task's order, each from a GMR of its own
        (:meth:`chain_columns`). The first channel is ``"state_gate"``'s law on its own
        previous value: ``a^0_t`` given ``(s_t, s*_{t+1}, a^0_{t-1})``, the weights on the
        states. Each later channel is a function of the states and of the channels already
        commanded at this step: ``a^j_t`` given ``(s_t, s*_{t+1}, a^0_t, ..., a^{j-1}_t)``,
        weights and means on all of them (the bottle: the grip for the torque being applied,
        the human's grip-load coupling, instead of a grip that integrates its own
        increments). ``"state_gate"`` computes the weights from the states ``(s_t,
        s*_{t+1})`` only; each
        Gaussian's mean (its local linear law) still sees every input. ``"state"`` (needs
        ``differences``) conditions the action increment on the states alone, ``a_t =
        a_{t-1} + E[a_t - a_{t-1} | s_t, s*_{t+1}]`` (the GMR of the increment on the state
        columns of the same GMM). With ``"all"``, a previous action beyond the demonstrated
        ones hands the command to the Gaussian nearest in action, the one where the
        demonstrations stopped (the bottle: where the seal broke and the torque fell), so
        the command stalls at the levels shown. With a gate on the states, the state picks
        the law (the cap held, or turning) and the law carries on past the data: "push
        harder while it does not move" holds at any level. ``"state_gate"`` keeps each
        Gaussian's gain on ``a_{t-1}`` (how the grip follows the torque, how a velocity
        follows the last one), which ``"state"`` drops (docs/results.md, "What the inverse
        model is conditioned on", measures all three on the bottle and LASA).

    Attributes
    ----------
    INPUTS : tuple of int
        Columns of ``(s_t, s*_{t+1}, a_{t-1})``.
    OUTPUTS : tuple of int
        Columns of ``a_t``.
    GATE : tuple of int
        The columns eq. 12's weights see (``INPUTS`` for ``inputs="all"``; the first
        channel's for ``"chain"``).
    LAW : tuple of int
        The columns eq. 8's conditional means see (the first channel's for ``"chain"``).
    """

    def __init__(self, gmm: GaussianMixture, *, differences: bool = True,
                 loc: Tensor | None = None, scale: Tensor | None = None, d_s: int = 1,
                 inputs: str = "chain") -> None:
        d, d_s = _n_features(gmm), int(d_s)
        d_a = (d - 2 * d_s) // 2
        if d_s < 1 or d_a < 1 or 2 * d_s + 2 * d_a != d:
            raise ValueError(f"an inverse model over (s_t, s_next, a_prev, a_t) with d_s={d_s} "
                             f"needs 2 d_s + 2 d_a features with d_a >= 1; its GMM has {d}")
        if differences:
            base = ([-1] * d_s + list(range(d_s)) + [-1] * d_a
                    + [2 * d_s + j for j in range(d_a)])
        else:
            base = [-1] * d
        super().__init__(gmm, base, loc, scale)
        self.d_s, self.d_a = d_s, d_a
        self.INPUTS = tuple(range(2 * d_s + d_a))
        self.OUTPUTS = tuple(range(2 * d_s + d_a, d))
        if inputs not in INVERSE_INPUTS:
            raise ValueError(f"inputs must be one of {INVERSE_INPUTS}, got {inputs!r}")
        if inputs == "state" and not differences:
            raise ValueError("inputs='state' conditions the action increment on the states; it "
                             "needs differences=True (or use inputs='state_gate' or 'all')")
        self.inputs = inputs
        states = tuple(range(2 * d_s))
        self.GATE = self.INPUTS if inputs == "all" else states
        self.LAW = states if inputs == "state" else self.INPUTS
        if inputs == "chain":
            self.GATE, self.LAW = (tuple(c) for c in self.chain_columns(0)[:2])

    def chain_columns(self, j: int) -> tuple[list[int], list[int], int]:
        """The columns of channel ``j``'s GMR under ``inputs="chain"``.

        Columns count as :attr:`INPUTS` do, with ``a^i_t`` (the level, not the increment)
        at ``2 d_s + d_a + i``: the first channel's weights see the states and its law the
        states and ``a^0_{t-1}``; channel ``j >= 1``'s weights and law see the states and
        ``a^0_t .. a^{j-1}_t``.

        Returns
        -------
        gate, law : list of int
        out : int
            The column of ``a^j_t``.
        """
        states = list(range(2 * self.d_s))
        done = 2 * self.d_s + self.d_a
        if j == 0:
            return states, states + [2 * self.d_s], done
        earlier = states + list(range(done, done + j))
        return earlier, earlier, done + j

    def level_mixture(self) -> tuple[Tensor, Tensor, Tensor]:
        """The GMM with each ``a_t`` column as a standardized level (differentiable).

        The latent increment ``z_c`` of ``a^j_t`` becomes ``y_c = (a^j_t - loc_p) / scale_p``,
        with ``p`` the column of ``a^j_{t-1}`` (its own standardization); every other column
        is the latent one. The map ``y = T z + c`` is linear, so the mixture stays one of
        Gaussians: ``(log weights (K,), means (K, D), covariances (K, D, D))``.
        """
        d = self.n_features
        dtype, device = self.loc.dtype, self.loc.device
        t = torch.eye(d, dtype=dtype, device=device)
        shift = torch.zeros(d, dtype=dtype, device=device)
        for c in self.OUTPUTS:
            p = int(self.base[c])
            if p >= 0:   # a_t - a_{t-1} = z_c scale_c + loc_c; a_{t-1} = z_p scale_p + loc_p
                t[c, p] = 1.0
                t[c, c] = self.scale[c] / self.scale[p]
                shift[c] = self.loc[c] / self.scale[p]
        means = self.gmm.means @ t.T + shift
        cov = t @ self.gmm.covariances @ t.T
        return self.gmm.log_weights, means, 0.5 * (cov + cov.mT)

    def level_scale(self) -> tuple[Tensor, Tensor]:
        """``(loc, scale)`` of each column of :meth:`level_mixture` (the ``a_t`` columns
        take their ``a_{t-1}`` column's)."""
        loc, scale = self.loc.clone(), self.scale.clone()
        for c in self.OUTPUTS:
            p = int(self.base[c])
            if p >= 0:
                loc[c], scale[c] = self.loc[p], self.scale[p]
        return loc, scale

    def _chain_command(self, x_in: Tensor) -> Tensor:
        log_w, means, cov = self.level_mixture()
        loc, scale = self.level_scale()
        n_in = len(self.INPUTS)
        y = self.latent(x_in, self.INPUTS)          # the inputs' columns are the latent ones
        for j in range(self.d_a):
            gate, law, out = self.chain_columns(j)
            chol = torch.linalg.cholesky(cov[:, gate][:, :, gate])
            beta = torch.softmax(component_log_prob(y[..., gate], means[:, gate], chol)
                                 + log_w, -1)                                  # eq. 12
            gain = conditional_terms(cov, law, [out])[2][:, 0]                 # (K, |law|)
            local = means[:, out] + ((y[..., None, law] - means[:, law]) * gain).sum(-1)
            y = torch.cat([y, (beta * local).sum(-1, keepdim=True)], -1)       # eqs. 8, 10
        out = list(self.OUTPUTS)
        return y[..., n_in:] * scale[out] + loc[out]

    def command(self, s_t: Tensor, s_next_desired: Tensor, a_prev: Tensor) -> Tensor:
        """The command ``E[a_t | s_t, s*_{t+1}, a_{t-1}]`` (eq. 14's expectation, by GMR).

        Parameters
        ----------
        s_t, s_next_desired : Tensor, shape (N, d_s), or (N,) when d_s = 1
        a_prev : Tensor, shape (N, d_a)

        Returns
        -------
        Tensor, shape (N, d_a)
        """
        _check_actions(a_prev, self.d_a)
        batch = a_prev.shape[:-1]
        s_t = as_states(s_t, self.d_s, batch, "s_t")[0]
        s_next_desired = as_states(s_next_desired, self.d_s, batch, "s_next_desired")[0]
        x_in = torch.cat([s_t, s_next_desired, a_prev], dim=-1)
        if self.inputs == "chain":
            return self._chain_command(x_in)
        if self.inputs == "state":   # a_{t-1} + E[increment | states]
            law = list(self.LAW)
            z_in = self.latent(x_in[..., law], law)
            result = self.gmm.condition(law, list(self.OUTPUTS))(z_in)
            out = list(self.OUTPUTS)
            return result.mean * self.scale[out] + self.loc[out] + a_prev
        gate = None if self.inputs == "all" else self.GATE
        return self.regress(x_in, self.INPUTS, self.OUTPUTS, gate)[0]


class InternalModel(nn.Module):
    """One module: a forward-inverse model pair and its reference trajectory.

    Parameters
    ----------
    forward_model : ForwardModel
    inverse_model : InverseModel
        Over the same ``d_s`` and ``d_a``.
    reference : Tensor, shape (T, d_s + d_a), optional
        The cluster's soft-DTW barycenter in physical units, columns ``[states, actions]``
        (the bottle: ``[angle (rad), torque (N·m), grip (N)]``), at the control rate.
    name : str
        A label for figures and logs (e.g. ``"cluster 1"``).
    """

    def __init__(self, forward_model: ForwardModel, inverse_model: InverseModel,
                 reference: Tensor | None = None, name: str = "") -> None:
        super().__init__()
        if (forward_model.d_s, forward_model.d_a) != (inverse_model.d_s, inverse_model.d_a):
            raise ValueError(f"module {name or '?'}: the forward model has (d_s, d_a) = "
                             f"{(forward_model.d_s, forward_model.d_a)} but the inverse model "
                             f"{(inverse_model.d_s, inverse_model.d_a)}")
        self.forward_model = forward_model
        self.inverse_model = inverse_model
        self.name = name
        width = self.d_s + self.d_a
        dtype = forward_model.loc.dtype
        reference = (torch.zeros(0, width, dtype=dtype) if reference is None
                     else torch.as_tensor(reference, dtype=dtype).clone())
        if reference.dim() != 2 or reference.shape[1] != width:
            raise ValueError(f"module {name or '?'}: reference must have shape (T, d_s + d_a) "
                             f"= (T, {width}), got {tuple(reference.shape)}")
        self.register_buffer("reference", reference)

    @property
    def d_s(self) -> int:
        return self.forward_model.d_s

    @property
    def d_a(self) -> int:
        return self.forward_model.d_a

    @property
    def reference_increments(self) -> Tensor:
        """State increment per step of the reference, shape (T, d_s), held at its last value."""
        states = self.reference[:, :self.d_s]
        if states.shape[0] < 2:
            return states.new_zeros(0, self.d_s)
        inc = states[1:] - states[:-1]
        return torch.cat([inc, inc[-1:]])

    @property
    def progress_table(self) -> tuple[Tensor, Tensor]:
        """The reference's increment as a function of its angle, for ``desired="progress"``
        with ``d_s = 1`` (for ``d_s > 1`` the mixer takes the nearest reference sample).

        Returns
        -------
        angle, increment : Tensor, shape (M,)
            Strictly increasing reference angles (rad) and the angle increment per step the
            reference has there; empty without a reference.
        """
        if self.d_s != 1:
            raise ValueError("progress_table is the d_s = 1 rule; with d_s > 1, "
                             "desired='progress' uses the nearest reference sample")
        inc = self.reference_increments[:, 0]
        if inc.numel() == 0:
            return inc, inc
        angle = torch.cummax(self.reference[:, 0], 0).values
        keep = torch.ones_like(angle, dtype=torch.bool)
        keep[1:] = angle[1:] > angle[:-1]
        keep &= angle >= PROGRESS_ONSET
        angle, inc = angle[keep], inc[keep].clamp(min=0.0)
        # below the onset the cap counts as not yet moving: the reference asks it to stay
        start = angle.new_tensor([0.0, PROGRESS_ONSET * (1.0 - 1e-6)])
        return torch.cat([start, angle]), torch.cat([inc.new_zeros(2), inc])

    def spec(self) -> dict:
        """Plain-value description for rebuilding an empty module before load_state_dict."""
        return {
            "name": self.name,
            "forward_components": self.forward_model.n_components,
            "inverse_components": self.inverse_model.n_components,
            "differences": bool((self.forward_model.base >= 0).any()),
            "inverse_inputs": self.inverse_model.inputs,
            "reference_length": int(self.reference.shape[0]),
            "d_s": self.d_s,
            "d_a": self.d_a,
        }

    @classmethod
    def from_spec(cls, spec: dict, dtype: torch.dtype = torch.float64) -> InternalModel:
        """An unfitted module with the shapes of ``spec`` (fill with ``load_state_dict``).

        A spec without ``inverse_inputs`` was trained and evaluated with the paper's GMR
        (``"all"``); one without ``d_s``/``d_a`` (written before tasks) is upgraded by
        :mod:`torchmosaic.checkpoint`.
        """
        d_s, d_a = int(spec["d_s"]), int(spec["d_a"])

        def empty(k: int, d: int) -> GaussianMixture:
            return GaussianMixture(int(k), d, dtype=dtype)

        forward_model = ForwardModel(empty(spec["forward_components"], 2 * d_s + d_a),
                                     differences=spec["differences"], d_s=d_s)
        inverse_model = InverseModel(empty(spec["inverse_components"], 2 * d_s + 2 * d_a),
                                     differences=spec["differences"], d_s=d_s,
                                     inputs=spec.get("inverse_inputs", "all"))
        reference = torch.zeros(int(spec["reference_length"]), d_s + d_a, dtype=dtype)
        return cls(forward_model, inverse_model, reference, spec.get("name", ""))


# ----------------------------------------------------------------------------------------
# fitting by EM (sec. 4.3.2)
# ----------------------------------------------------------------------------------------

def _standardization(z_raw: Tensor) -> tuple[Tensor, Tensor]:
    loc = z_raw.mean(0)
    scale = z_raw.std(0)
    scale = torch.where(scale > 1e-12, scale, torch.ones_like(scale))
    return loc, scale


def _fit_latent(cls, data: Tensor, candidates: Sequence[int], *, differences: bool,
                reg_covar: float, max_iter: int, tol: float, n_init: int, seed: int,
                progress: bool, selection: str = "bic", groups=None, folds=None, d_s: int = 1,
                n_folds: int = N_FOLDS, patience: int | None = PATIENCE, **options):
    if data.dim() != 2:
        raise ValueError(f"{cls.__name__} data must be rows of shape (M, D), got "
                         f"{tuple(data.shape)}")
    probe = cls(GaussianMixture(1, data.shape[1], dtype=data.dtype), differences=differences,
                d_s=d_s)
    z_raw = probe.latent(data) if differences else data
    loc, scale = _standardization(z_raw)
    z = (z_raw - loc) / scale
    candidates = sorted({int(k) for k in candidates if int(k) <= z.shape[0]})
    if not candidates:
        raise ValueError(f"no candidate number of Gaussians fits {z.shape[0]} samples")
    best, scores = select_n_components(z, candidates, criterion=selection, groups=groups,
                                       folds=folds, n_folds=n_folds, patience=patience,
                                       reg_covar=reg_covar, max_iter=max_iter, tol=tol,
                                       n_init=n_init, seed=seed, progress=progress)
    model = cls(best, differences=differences, loc=loc, scale=scale, d_s=d_s, **options)
    return model, {int(k): float(v) for k, v in scores.items()}


def fit_forward_model(data: Tensor, candidates: Sequence[int], *, differences: bool = True,
                      reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-4,
                      n_init: int = 1, seed: int = 0, progress: bool = False,
                      selection: str = "bic", groups=None, folds=None, d_s: int = 1,
                      n_folds: int = N_FOLDS, patience: int | None = PATIENCE
                      ) -> tuple[ForwardModel, dict[int, float]]:
    """EM with selection of the number of Gaussians (paper sec. 4.3.2, Fig. 9: BIC).

    Parameters
    ----------
    data : Tensor, shape (M, 2 d_s + d_a)
        Rows ``[s_t, s_{t-1}, a_{t-1}]`` (:meth:`torchmosaic.task.Task.forward_rows`; the
        bottle's ``DemoSet.forward_data``).
    candidates : sequence of int
        Numbers of Gaussians to try.
    selection : {"bic", "bic_effective", "heldout", "aic"}
        The criterion of :func:`torchmosaic.gmm.select_n_components`.
    groups : Tensor, shape (M,), optional
        The segment of each row (``bic_effective``'s autocorrelation times; ``heldout``'s
        ``n_folds`` grouped folds when ``folds`` is not given).
    folds : Tensor, shape (M,), optional
        The held-out fold of each row for ``heldout`` (e.g. the repetition of its segment).
    d_s : int
        Number of state channels.
    n_folds, patience
        As in :func:`torchmosaic.gmm.select_n_components` (defaults 5 grouped folds, and a
        sweep that stops 3 candidates past the best).

    Returns
    -------
    model : ForwardModel
    scores : dict int -> float
        The selection criterion per candidate (in the standardized latent coordinates; for
        the BIC variants a constant shift from raw units).
    """
    return _fit_latent(ForwardModel, torch.as_tensor(data, dtype=torch.float64), candidates,
                       differences=differences, reg_covar=reg_covar, max_iter=max_iter,
                       tol=tol, n_init=n_init, seed=seed, progress=progress,
                       selection=selection, groups=groups, folds=folds, d_s=d_s,
                       n_folds=n_folds, patience=patience)


def fit_inverse_model(data: Tensor, candidates: Sequence[int], *, differences: bool = True,
                      reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-4,
                      n_init: int = 1, seed: int = 0, progress: bool = False,
                      selection: str = "bic", groups=None, folds=None, d_s: int = 1,
                      inputs: str = "chain", n_folds: int = N_FOLDS,
                      patience: int | None = PATIENCE) -> tuple[InverseModel, dict[int, float]]:
    """As :func:`fit_forward_model` for rows ``[s_t, s_{t+1}, a_{t-1}, a_t]``
    (:meth:`torchmosaic.task.Task.inverse_rows`), data : Tensor, shape (M, 2 d_s + 2 d_a);
    ``inputs`` is :class:`InverseModel`'s (what the command is conditioned on)."""
    return _fit_latent(InverseModel, torch.as_tensor(data, dtype=torch.float64), candidates,
                       differences=differences, reg_covar=reg_covar, max_iter=max_iter,
                       tol=tol, n_init=n_init, seed=seed, progress=progress,
                       selection=selection, groups=groups, folds=folds, d_s=d_s,
                       n_folds=n_folds, patience=patience, inputs=inputs)


def fit_internal_model(forward_data: Tensor, inverse_data: Tensor, *,
                       forward_candidates: Sequence[int], inverse_candidates: Sequence[int],
                       reference: Tensor | None = None, name: str = "",
                       inverse_reg_covar: float | None = None,
                       forward_reg_covar: float | None = None,
                       forward_groups=None, inverse_groups=None, forward_folds=None,
                       inverse_folds=None, d_s: int = 1, inverse_inputs: str = "chain",
                       **fit_kwargs) -> tuple[InternalModel, dict[str, dict[int, float]]]:
    """Fit one module's forward and inverse models by EM and a selection criterion.

    Parameters
    ----------
    forward_data : Tensor, shape (M, 2 d_s + d_a)
    inverse_data : Tensor, shape (M', 2 d_s + 2 d_a)
    reference : Tensor, shape (T, d_s + d_a), optional
    inverse_reg_covar : float, optional
        ``reg_covar`` of the inverse model only (default: the shared ``reg_covar``).
    forward_reg_covar : float, optional
        ``reg_covar`` of the forward model only (default: the shared ``reg_covar``).
    forward_groups, forward_folds : Tensor, shape (M,), optional
    inverse_groups, inverse_folds : Tensor, shape (M',), optional
        Segment and held-out fold of each row (see :func:`fit_forward_model`).
    d_s : int
        Number of state channels.
    inverse_inputs : {"chain", "state_gate", "state", "all"}
        What the inverse model's command is conditioned on (:class:`InverseModel`).
    **fit_kwargs
        ``selection``, ``reg_covar``, ``max_iter``, ... of :func:`fit_forward_model`.

    Returns
    -------
    module : InternalModel
    scores : dict with the ``"forward"`` and ``"inverse"`` criterion curves.
    """
    def with_reg(reg: float | None) -> dict:
        return fit_kwargs if reg is None else {**fit_kwargs, "reg_covar": float(reg)}

    forward_model, bic_f = fit_forward_model(forward_data, forward_candidates,
                                             groups=forward_groups, folds=forward_folds,
                                             d_s=d_s, **with_reg(forward_reg_covar))
    inverse_model, bic_i = fit_inverse_model(inverse_data, inverse_candidates,
                                             groups=inverse_groups, folds=inverse_folds,
                                             d_s=d_s, inputs=inverse_inputs,
                                             **with_reg(inverse_reg_covar))
    return InternalModel(forward_model, inverse_model, reference, name), \
        {"forward": bic_f, "inverse": bic_i}
