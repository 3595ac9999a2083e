"""MOSAIC: forward/inverse model pairs and the responsibility mixer (paper sec. 3.2.3, 3.3).

Each module (one cluster of demonstrations, one strategy) is an :class:`InternalModel`: a
:class:`ForwardModel`, a GMM over ``(s_t, s_{t-1}, a_{t-1})`` that anticipates the cap
displacement (eq. 5), and an :class:`InverseModel`, a GMM over
``(s_t, s*_{t+1}, a_{t-1}, a_t)`` that gives the command (eq. 14's expectation). The action
is ``a = (torque [N·m], grip force [N])`` and ``s`` is the cap angle (rad) since the start of
the turning cycle.

:class:`MosaicMixer` blends the modules' commands by their responsibilities (eq. 13),
low-pass filtered (sec. 4.4), plus an optional compensation torque (Algorithm 2, line 16).
The filter runs on the responsibilities, as in the paper (``filter_domain="responsibility"``),
or on the log-likelihoods before the softmax (``"log_likelihood"``); see
:class:`MosaicMixer`.
It has two paths that compute the same numbers:

- ``forward(...)``: batched and teacher-forced over whole sequences ``(B, T)``, in torch,
  differentiable in every GMM parameter (used for evaluation and gradient fine-tuning);
- ``reset()`` / ``step(...)``: online, one control step at a time, from float64 numpy arrays
  precomputed at ``reset()`` (about 30 small array operations per step, no torch dispatch),
  for a control loop at 100 Hz-1 kHz.

Features. Each model keeps its GMM in standardized *difference* coordinates: the forward
model stores ``s_t - s_{t-1}`` in place of ``s_t``; the inverse model stores
``s*_{t+1} - s_t`` and ``a_t - a_{t-1}`` in place of ``s*_{t+1}`` and ``a_t``; then every
column is standardized. This map is linear with a triangular matrix, so likelihoods and GMR
conditionals are *exactly* those of the paper's GMM on the raw columns (up to the constant
log-Jacobian, which the likelihoods include), but the covariances stay well conditioned:
at 100 Hz ``s_t`` and ``s_{t-1}`` differ by about 1e-3 rad, which ``reg_covar`` would
otherwise swamp.

Desired next displacement. The inverse models need ``s*_{t+1}``. When the caller does not
give it, the mixer follows the modules' reference trajectories (each cluster's soft-DTW
barycenter, :func:`torchmosaic.dtw.barycenter`): ``s*_{t+1} = s_t + sum_k lambda_k v_k(n)``,
where ``v_k(n)`` is module k's reference angle increment at step ``n`` since ``reset()``
(held at its last value past the reference's end) and ``lambda`` the filtered
responsibilities. ``desired="constant"`` uses ``s_t + desired_velocity * dt`` instead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from torchmosaic.gmm import GaussianMixture, select_n_components

__all__ = [
    "ForwardModel",
    "InverseModel",
    "InternalModel",
    "MosaicMixer",
    "MixerOutput",
    "Sequences",
    "fit_forward_model",
    "fit_inverse_model",
    "fit_internal_model",
    "fine_tune",
    "action_rmse",
    "sequence_rmse",
    "rollout",
]

_LOG_2PI = math.log(2.0 * math.pi)
# With filter_domain="log_likelihood", one step's log-likelihood counts at most this many
# nats below the best module's: a single outlier sample cannot shut a module out for long.
LOG_LIKELIHOOD_FLOOR = 1000.0
FILTER_DOMAINS = ("responsibility", "log_likelihood")
DESIRED = ("reference", "progress", "constant")
#: ``desired="progress"`` counts a cap as moving past this displacement (rad): under load the
#: wrist twists a few mrad on its finger contacts before the cap turns, and the
#: demonstrations' motion capture has 3.5 mrad of noise.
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
        d = gmm.n_features if hasattr(gmm, "n_features") else gmm.means.shape[-1]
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

    def regress(self, x_in: Tensor, in_idx: Sequence[int], out_idx: Sequence[int]
                ) -> tuple[Tensor, Tensor]:
        """GMR (eqs. 8-12) of the physical outputs given physical inputs.

        Parameters
        ----------
        x_in : Tensor, shape (N, len(in_idx))

        Returns
        -------
        mean : Tensor, shape (N, len(out_idx))
        covariance : Tensor, shape (N, len(out_idx), len(out_idx))
        """
        z_in = self.latent(x_in, in_idx)
        result = self.gmm.condition(list(in_idx), list(out_idx))(z_in)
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


def _marginal_log_prob(gmm: GaussianMixture, z: Tensor, cols: Sequence[int]) -> Tensor:
    """Log-density of the marginal mixture over ``cols`` (differentiable)."""
    cols = list(cols)
    means = gmm.means[:, cols]                                   # (K, d)
    cov = gmm.covariances[:, cols][:, :, cols]                   # (K, d, d)
    chol = torch.linalg.cholesky(cov)
    diff = (z.unsqueeze(-2) - means)                             # (..., K, d)
    flat = diff.reshape(-1, *diff.shape[-2:]).transpose(0, 1)    # (K, N, d)
    white = torch.linalg.solve_triangular(chol, flat.transpose(-1, -2), upper=False)  # (K,d,N)
    maha = (white ** 2).sum(-2).transpose(0, 1).reshape(diff.shape[:-1])              # (..., K)
    log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)         # (K,)
    comp = -0.5 * (len(cols) * _LOG_2PI + log_det + maha)
    return torch.logsumexp(comp + torch.log(gmm.weights), dim=-1)


# ----------------------------------------------------------------------------------------
# forward / inverse models
# ----------------------------------------------------------------------------------------

class ForwardModel(_LatentGMM):
    """Forward model: a GMM over ``(s_t, s_{t-1}, tau_{t-1}, F_{t-1})`` (paper sec. 3.2.3).

    Parameters
    ----------
    gmm : GaussianMixture
        Mixture over 4 features in the model's latent coordinates (see the module doc).
    differences : bool
        Whether the first feature is ``s_t - s_{t-1}`` (True) or ``s_t`` (False).
    loc, scale : Tensor, shape (4,), optional
        Standardization of the latent features (identity if None).
    """

    INPUTS = (1, 2, 3)
    OUTPUT = (0,)

    def __init__(self, gmm: GaussianMixture, *, differences: bool = True,
                 loc: Tensor | None = None, scale: Tensor | None = None) -> None:
        super().__init__(gmm, [1, -1, -1, -1] if differences else [-1] * 4, loc, scale)

    def predict(self, s_prev: Tensor, a_prev: Tensor) -> tuple[Tensor, Tensor]:
        """Anticipated displacement (eq. 5, by GMR eqs. 6-12).

        Parameters
        ----------
        s_prev : Tensor, shape (N,)
        a_prev : Tensor, shape (N, 2)

        Returns
        -------
        mean : Tensor, shape (N,)
            E[s_t | s_{t-1}, a_{t-1}].
        var : Tensor, shape (N,)
            Its variance (law of total variance).
        """
        x_in = torch.cat([s_prev.unsqueeze(-1), a_prev], dim=-1)        # (N, 3)
        mean, cov = self.regress(x_in, self.INPUTS, self.OUTPUT)
        return mean[..., 0], cov[..., 0, 0]

    def log_likelihood(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """Joint log-likelihood ``log p(s_t, s_{t-1}, a_{t-1})`` (eq. 13's numerator).

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (...)
        a_prev : Tensor, shape (..., 2)

        Returns
        -------
        Tensor, shape (...)
        """
        x = torch.cat([s_t.unsqueeze(-1), s_prev.unsqueeze(-1), a_prev], dim=-1)
        return self.log_prob(x)

    def conditional_log_likelihood(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """``log p(s_t | s_{t-1}, a_{t-1})``, the original MOSAIC's likelihood; shapes as above."""
        inputs = torch.cat([s_prev.unsqueeze(-1), a_prev], dim=-1)
        return self.log_likelihood(s_t, s_prev, a_prev) - self.log_prob(inputs, self.INPUTS)


class InverseModel(_LatentGMM):
    """Inverse model: a GMM over ``(s_t, s*_{t+1}, tau_{t-1}, F_{t-1}, tau_t, F_t)``.

    Parameters
    ----------
    gmm : GaussianMixture
        Mixture over 6 features in the model's latent coordinates.
    differences : bool
        Whether ``s*_{t+1}`` and ``a_t`` are stored as increments (True) or raw (False).
    loc, scale : Tensor, shape (6,), optional
        Standardization of the latent features.
    """

    INPUTS = (0, 1, 2, 3)
    OUTPUTS = (4, 5)

    def __init__(self, gmm: GaussianMixture, *, differences: bool = True,
                 loc: Tensor | None = None, scale: Tensor | None = None) -> None:
        super().__init__(gmm, [-1, 0, -1, -1, 2, 3] if differences else [-1] * 6, loc, scale)

    def command(self, s_t: Tensor, s_next_desired: Tensor, a_prev: Tensor) -> Tensor:
        """The command ``E[a_t | s_t, s*_{t+1}, a_{t-1}]`` (eq. 14's expectation, by GMR).

        Parameters
        ----------
        s_t, s_next_desired : Tensor, shape (N,)
        a_prev : Tensor, shape (N, 2)

        Returns
        -------
        Tensor, shape (N, 2)
        """
        x_in = torch.cat([s_t.unsqueeze(-1), s_next_desired.unsqueeze(-1), a_prev], dim=-1)
        return self.regress(x_in, self.INPUTS, self.OUTPUTS)[0]


class InternalModel(nn.Module):
    """One module: a forward-inverse model pair and its reference trajectory.

    Parameters
    ----------
    forward_model : ForwardModel
    inverse_model : InverseModel
    reference : Tensor, shape (T, 3), optional
        The cluster's soft-DTW barycenter in physical units, columns
        ``[angle (rad), torque (N·m), grip (N)]``, sampled at the control rate.
    name : str
        A label for figures and logs (e.g. ``"cluster 1"``).
    """

    def __init__(self, forward_model: ForwardModel, inverse_model: InverseModel,
                 reference: Tensor | None = None, name: str = "") -> None:
        super().__init__()
        self.forward_model = forward_model
        self.inverse_model = inverse_model
        self.name = name
        dtype = forward_model.loc.dtype
        self.register_buffer("reference", torch.zeros(0, 3, dtype=dtype) if reference is None
                             else torch.as_tensor(reference, dtype=dtype).clone())

    @property
    def reference_increments(self) -> Tensor:
        """Angle increment per step of the reference, shape (T,), held at its last value."""
        angle = self.reference[:, 0]
        if angle.numel() < 2:
            return angle.new_zeros(0)
        inc = angle[1:] - angle[:-1]
        return torch.cat([inc, inc[-1:]])

    @property
    def progress_table(self) -> tuple[Tensor, Tensor]:
        """The reference's increment as a function of its angle, for ``desired="progress"``.

        Returns
        -------
        angle, increment : Tensor, shape (M,)
            Strictly increasing reference angles (rad) and the angle increment per step the
            reference has there; empty without a reference.
        """
        inc = self.reference_increments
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
            "reference_length": int(self.reference.shape[0]),
        }

    @classmethod
    def from_spec(cls, spec: dict, dtype: torch.dtype = torch.float64) -> InternalModel:
        """An unfitted module with the shapes of ``spec`` (fill with ``load_state_dict``)."""
        def empty(k: int, d: int) -> GaussianMixture:
            return GaussianMixture(int(k), d, dtype=dtype)

        forward_model = ForwardModel(empty(spec["forward_components"], 4),
                                     differences=spec["differences"])
        inverse_model = InverseModel(empty(spec["inverse_components"], 6),
                                     differences=spec["differences"])
        reference = torch.zeros(int(spec["reference_length"]), 3, dtype=dtype)
        return cls(forward_model, inverse_model, reference, spec.get("name", ""))


# ----------------------------------------------------------------------------------------
# the mixer
# ----------------------------------------------------------------------------------------

@dataclass
class MixerOutput:
    """What :meth:`MosaicMixer.forward` returns.

    Attributes
    ----------
    actions : Tensor, shape (B, T, 2)
        Blended commands (eq. 14) plus the compensation torque.
    responsibilities : Tensor, shape (B, T, K)
        Filtered responsibilities used for the blend (one-hot in hard-switch mode).
    raw_responsibilities : Tensor, shape (B, T, K)
        Unfiltered responsibilities (eq. 13), a softmax of ``log_likelihoods``.
    log_likelihoods : Tensor, shape (B, T, K)
        Per-module log-likelihoods (joint or conditional).
    module_actions : Tensor, shape (B, T, K, 2)
        Each inverse model's command.
    s_next_desired : Tensor, shape (B, T)
        The desired next displacement that was used.
    """

    actions: Tensor
    responsibilities: Tensor
    raw_responsibilities: Tensor
    log_likelihoods: Tensor
    module_actions: Tensor
    s_next_desired: Tensor


class MosaicMixer(nn.Module):
    """Blend K internal models by their responsibilities (paper sec. 3.3, Algorithm 2).

    Parameters
    ----------
    internal_models : sequence of InternalModel
        The modules.
    smoothing : float
        Low-pass coefficient ``alpha`` in ``[0, 1)``:
        ``lambda_bar_t = alpha * lambda_bar_{t-1} + (1 - alpha) * lambda_t``, with
        ``lambda_bar`` starting at the first step's unfiltered value after ``reset()``.
        0 disables the filter (sec. 4.4).
    filter_domain : {"responsibility", "log_likelihood"}
        What the low-pass filter smooths. ``"responsibility"`` (the paper's sec. 4.4 and
        Algorithm 2) filters the responsibilities as above. ``"log_likelihood"`` filters the
        per-module log-likelihoods, ``L_t = alpha L_{t-1} + (1 - alpha) l_t`` (each step's
        ``l_t`` floored at ``LOG_LIKELIHOOD_FLOOR`` nats below the best module's), and the
        responsibilities are ``softmax(L_t)``: the posterior under the geometric mean of each
        module's likelihoods over about ``1 / (1 - alpha)`` steps. Evidence then accumulates
        over a stroke, so samples that fit every module alike (the stroke end, the release)
        keep the module that the stroke's earlier samples identified, where a filter on the
        responsibilities follows each sample's own posterior after ``1 / (1 - alpha)`` steps.
    responsibility : {"joint", "conditional"}
        ``"joint"`` is eq. 13, ``lambda^j ∝ p(s_t, s_{t-1}, a_{t-1} | Omega_f^j)``. It also
        weighs how typical the *inputs* ``(s_{t-1}, a_{t-1})`` are for module j.
        ``"conditional"`` uses ``p(s_t | s_{t-1}, a_{t-1}, Omega_f^j)``, the prediction
        error of the forward model only, as the original MOSAIC (Wolpert & Kawato 1998)
        does; it is the joint divided by each module's input marginal.
    compensation_torque : float
        Constant torque (N·m) added to the blended torque (Algorithm 2, line 16).
    hard_switch : bool
        Use the argmax of the filtered responsibilities (one module at a time), a baseline.
    desired : {"reference", "progress", "constant"}
        Default source of ``s*_{t+1}``; see the module docstring. ``"progress"`` takes each
        module's reference increment at the reference angle the cap has reached, not at the
        time since ``reset()``: a cap that is still stuck is asked to stay, however long the
        demonstrations took to break it.
    desired_velocity : float
        rad/s for ``desired="constant"``.
    dt : float
        Control period (s) for ``desired="constant"``.
    action_scale : Tensor, shape (2,), optional
        Typical magnitude of (torque, grip), used to normalize losses and RMSE.
    """

    def __init__(self, internal_models: Sequence[InternalModel], *, smoothing: float = 0.8,
                 responsibility: str = "joint", compensation_torque: float = 0.0,
                 hard_switch: bool = False, desired: str = "reference",
                 desired_velocity: float = 1.0, dt: float = 0.01,
                 action_scale: Tensor | None = None,
                 filter_domain: str = "responsibility") -> None:
        super().__init__()
        if not internal_models:
            raise ValueError("MosaicMixer needs at least one internal model")
        if not 0.0 <= float(smoothing) < 1.0:
            raise ValueError(f"smoothing (the low-pass coefficient) must lie in [0, 1), "
                             f"got {smoothing}")
        if responsibility not in ("joint", "conditional"):
            raise ValueError(f"responsibility must be 'joint' or 'conditional', "
                             f"got {responsibility!r}")
        if desired not in DESIRED:
            raise ValueError(f"desired must be one of {DESIRED}, got {desired!r}")
        if filter_domain not in FILTER_DOMAINS:
            raise ValueError(f"filter_domain must be 'responsibility' or 'log_likelihood', "
                             f"got {filter_domain!r}")
        self.internal_models = nn.ModuleList(internal_models)
        self.smoothing = float(smoothing)
        self.filter_domain = filter_domain
        self.responsibility = responsibility
        self.compensation_torque = float(compensation_torque)
        self.hard_switch = bool(hard_switch)
        self.desired = desired
        self.desired_velocity = float(desired_velocity)
        self.dt = float(dt)
        dtype = internal_models[0].forward_model.loc.dtype
        self.register_buffer("action_scale", torch.ones(2, dtype=dtype) if action_scale is None
                             else torch.as_tensor(action_scale, dtype=dtype).clone())
        self._fast: _FastPath | None = None
        self._state: np.ndarray | list[float] | None = None
        self._n = 0

    @property
    def n_modules(self) -> int:
        return len(self.internal_models)

    # -- configuration for checkpoints ----------------------------------------------------

    def spec(self) -> dict:
        """Plain-value description; ``MosaicMixer.from_spec(spec)`` rebuilds the shapes."""
        return {
            "modules": [m.spec() for m in self.internal_models],
            "smoothing": self.smoothing,
            "filter_domain": self.filter_domain,
            "responsibility": self.responsibility,
            "compensation_torque": self.compensation_torque,
            "hard_switch": self.hard_switch,
            "desired": self.desired,
            "desired_velocity": self.desired_velocity,
            "dt": self.dt,
        }

    @classmethod
    def from_spec(cls, spec: dict, **overrides) -> MosaicMixer:
        """An unfitted mixer with the shapes of ``spec``; fill it with ``load_state_dict``."""
        modules = [InternalModel.from_spec(s) for s in spec["modules"]]
        options = {k: v for k, v in spec.items() if k != "modules"}
        options.setdefault("filter_domain", "responsibility")  # checkpoints before the option
        options.update(overrides)
        return cls(modules, **options)

    def with_options(self, **options) -> MosaicMixer:
        """A mixer sharing these internal models, with other options (e.g. ``hard_switch``)."""
        spec = self.spec()
        kwargs = {k: v for k, v in spec.items() if k != "modules"}
        kwargs.update(options)
        return MosaicMixer(list(self.internal_models), action_scale=self.action_scale, **kwargs)

    # -- the pure tensor parts ------------------------------------------------------------

    def log_likelihoods(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """Per-module log-likelihoods.

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (...)
        a_prev : Tensor, shape (..., 2)

        Returns
        -------
        Tensor, shape (..., K)
        """
        if self.responsibility == "joint":
            parts = [m.forward_model.log_likelihood(s_t, s_prev, a_prev)
                     for m in self.internal_models]
        else:
            parts = [m.forward_model.conditional_log_likelihood(s_t, s_prev, a_prev)
                     for m in self.internal_models]
        return torch.stack(parts, dim=-1)

    @staticmethod
    def responsibilities(log_likelihoods: Tensor) -> Tensor:
        """Eq. 13 as a softmax over modules: never 0/0 even when every likelihood underflows.

        Parameters
        ----------
        log_likelihoods : Tensor, shape (..., K)

        Returns
        -------
        Tensor, shape (..., K), sums to 1 over the last axis.
        """
        return torch.softmax(log_likelihoods, dim=-1)  # eq. 13

    @staticmethod
    def floor_log_likelihoods(log_likelihoods: Tensor) -> Tensor:
        """Each value at least ``LOG_LIKELIHOOD_FLOOR`` below the best module's (finite).

        Parameters
        ----------
        log_likelihoods : Tensor, shape (..., K)
        """
        finite = torch.nan_to_num(log_likelihoods, nan=-torch.inf)
        finite = finite.clamp(min=torch.finfo(finite.dtype).min)
        best = finite.max(-1, keepdim=True).values
        return torch.maximum(finite, best - LOG_LIKELIHOOD_FLOOR)

    def filtered_responsibilities(self, log_likelihoods: Tensor) -> Tensor:
        """The responsibilities after the low-pass filter of ``filter_domain``.

        Parameters
        ----------
        log_likelihoods : Tensor, shape (B, T, K)

        Returns
        -------
        Tensor, shape (B, T, K), sums to 1 over the last axis.
        """
        if self.filter_domain == "log_likelihood":
            smoothed = self.low_pass(self.floor_log_likelihoods(log_likelihoods))
            return self.responsibilities(smoothed)
        return self.low_pass(self.responsibilities(log_likelihoods))

    def low_pass(self, raw: Tensor) -> Tensor:
        """First-order low-pass filter along time (sec. 4.4).

        Parameters
        ----------
        raw : Tensor, shape (B, T, K)

        Returns
        -------
        Tensor, shape (B, T, K): ``y_0 = x_0``, ``y_t = alpha y_{t-1} + (1 - alpha) x_t``.
        """
        alpha = self.smoothing
        if alpha == 0.0:
            return raw
        out = [raw[:, 0]]
        for t in range(1, raw.shape[1]):
            out.append(alpha * out[-1] + (1.0 - alpha) * raw[:, t])
        return torch.stack(out, dim=1)

    def _reference_increments(self, steps: int, like: Tensor) -> Tensor:
        """(T, K) reference angle increments for steps 0..T-1 since reset."""
        columns = []
        for m in self.internal_models:
            inc = m.reference_increments.to(like)
            if inc.numel() == 0:
                raise ValueError(
                    f"module {m.name or '?'} has no reference trajectory, so "
                    "s_next_desired cannot default to it; pass s_next_desired or use "
                    "desired='constant'")
            index = torch.clamp(torch.arange(steps, device=like.device), max=inc.numel() - 1)
            columns.append(inc[index])
        return torch.stack(columns, dim=-1)

    def _progress_increments(self, s_t: Tensor) -> Tensor:
        """(..., K) reference increments at the reference angle ``s_t`` has reached."""
        columns = []
        for m in self.internal_models:
            angle, inc = (v.to(s_t) for v in m.progress_table)
            if inc.numel() == 0:
                raise ValueError(f"module {m.name or '?'} has no reference trajectory; pass "
                                 "s_next_desired or use desired='constant'")
            columns.append(_interp(s_t, angle, inc))
        return torch.stack(columns, dim=-1)

    def forward(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor,
                s_next_desired: Tensor | None = None) -> MixerOutput:
        """Batched, teacher-forced mixing over whole sequences (differentiable).

        Each sequence starts from a fresh ``reset()``: this equals calling :meth:`step`
        along the time axis of each sequence.

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (B, T)
            Measured displacement now and one step before.
        a_prev : Tensor, shape (B, T, 2)
            The previous action (torque, grip).
        s_next_desired : Tensor, shape (B, T), optional
            The desired next displacement; the mixer's default (``desired``) if None.

        Returns
        -------
        MixerOutput
        """
        dtype = self.action_scale.dtype
        s_t, s_prev, a_prev = (torch.as_tensor(v, dtype=dtype) for v in (s_t, s_prev, a_prev))
        if s_t.dim() != 2 or a_prev.shape != (*s_t.shape, 2) or s_prev.shape != s_t.shape:
            raise ValueError(f"forward expects s_t, s_prev (B, T) and a_prev (B, T, 2); got "
                             f"{tuple(s_t.shape)}, {tuple(s_prev.shape)}, {tuple(a_prev.shape)}")
        log_lik = self.log_likelihoods(s_t, s_prev, a_prev)                # (B, T, K)
        raw = self.responsibilities(log_lik)
        filtered = self.filtered_responsibilities(log_lik)
        if self.hard_switch:
            filtered = nn.functional.one_hot(filtered.argmax(-1), self.n_modules).to(dtype)
        if s_next_desired is None:
            if self.desired == "reference":
                inc = self._reference_increments(s_t.shape[1], s_t)         # (T, K)
                s_next_desired = s_t + (filtered * inc).sum(-1)
            elif self.desired == "progress":
                inc = self._progress_increments(s_t)                       # (B, T, K)
                s_next_desired = s_t + (filtered * inc).sum(-1)
            else:
                s_next_desired = s_t + self.desired_velocity * self.dt
        else:
            s_next_desired = torch.as_tensor(s_next_desired, dtype=dtype)
        flat = (s_t.reshape(-1), s_next_desired.reshape(-1), a_prev.reshape(-1, 2))
        commands = torch.stack([m.inverse_model.command(*flat) for m in self.internal_models],
                               dim=-2).reshape(*s_t.shape, self.n_modules, 2)  # (B, T, K, 2)
        actions = (filtered.unsqueeze(-1) * commands).sum(-2)                # eq. 14
        if self.compensation_torque:
            actions = actions + actions.new_tensor([self.compensation_torque, 0.0])
        return MixerOutput(actions, filtered, raw, log_lik, commands, s_next_desired)

    # -- online control -------------------------------------------------------------------

    def reset(self) -> None:
        """Start a new turning cycle: clear the filter and the step counter.

        The online path takes a float64 snapshot of every model's parameters here; call
        ``reset()`` again after changing parameters.
        """
        self._fast = _FastPath(self)
        self._state = None
        self._n = 0

    def step(self, s_t, s_prev, a_prev, s_next_desired=None) -> tuple[Tensor, Tensor]:
        """One control step (Algorithm 2, lines 4-16).

        Parameters
        ----------
        s_t, s_prev : float or Tensor (scalar)
            Cap displacement now and at the previous step (rad).
        a_prev : sequence of 2 floats or Tensor, shape (2,)
            The previous action (torque N·m, grip N).
        s_next_desired : float or Tensor, optional
            Desired next displacement; the mixer's default when None.

        Returns
        -------
        action : Tensor, shape (2,), float64
            ``[torque, grip]`` to execute.
        responsibilities : Tensor, shape (K,), float64
            The filtered responsibilities used (one-hot in hard-switch mode).
        """
        if self._fast is None:
            self.reset()
        fast = self._fast
        if isinstance(a_prev, Tensor):
            tau_prev, grip_prev = a_prev.tolist()
        else:
            tau_prev, grip_prev = a_prev
        s_t = float(s_t)
        alpha = self.smoothing
        if self.filter_domain == "log_likelihood":
            # K is small: Python floats cost about 2 us here against about 6 us for numpy
            log_lik = fast.log_likelihoods(s_t, float(s_prev), float(tau_prev),
                                           float(grip_prev)).tolist()
            floor = max(log_lik) - LOG_LIKELIHOOD_FLOOR
            log_lik = [v if v > floor else floor for v in log_lik]
            state = (log_lik if self._state is None or alpha == 0.0
                     else [alpha * x + (1 - alpha) * v for x, v in zip(self._state, log_lik)])
            self._state = state
            peak = max(state)
            weights = [math.exp(v - peak) for v in state]
            total = sum(weights)
            used = np.array([w / total for w in weights])
        else:
            raw = fast.responsibilities(s_t, float(s_prev), float(tau_prev), float(grip_prev))
            state = (raw if self._state is None or alpha == 0.0
                     else alpha * self._state + (1 - alpha) * raw)
            self._state = state
            used = state
        if self.hard_switch:
            used = fast.one_hot[int(used.argmax())]
        if s_next_desired is None:
            if self.desired == "reference":
                column = fast.increments[:, min(self._n, fast.increments.shape[1] - 1)]
                s_next = s_t + float(used @ column)
            elif self.desired == "progress":
                column = np.array([np.interp(s_t, x, y) for x, y in fast.progress])
                s_next = s_t + float(used @ column)
            else:
                s_next = s_t + self.desired_velocity * self.dt
        else:
            s_next = float(s_next_desired)
        commands = fast.commands(s_t, s_next, float(tau_prev), float(grip_prev))  # (K, 2)
        action = used @ commands                                                   # eq. 14
        action[0] += self.compensation_torque
        self._n += 1
        return torch.from_numpy(action), torch.from_numpy(used.copy())


def _interp(x: Tensor, xp: Tensor, fp: Tensor) -> Tensor:
    """``numpy.interp`` in torch: piecewise linear, held at the ends.

    Parameters
    ----------
    x : Tensor, shape (...)
    xp, fp : Tensor, shape (M,)
        Increasing abscissae and their values.
    """
    if xp.numel() == 1:
        return fp.expand_as(x).clone()
    i = torch.searchsorted(xp, x.detach().contiguous()).clamp(1, xp.numel() - 1)
    x0, x1, f0, f1 = xp[i - 1], xp[i], fp[i - 1], fp[i]
    w = ((x - x0) / (x1 - x0)).clamp(0.0, 1.0)
    return f0 + w * (f1 - f0)


class _FastPath:
    """Float64 numpy snapshot of a mixer's models for :meth:`MosaicMixer.step`.

    Each component's log-density is a quadratic form in the physical query ``x`` (4
    numbers), ``log w_k N(x) = x^T Q_k x + l_k^T x + c_k``, and each inverse component's
    conditional mean (eq. 8) is affine in it. So with the features
    ``phi(x) = [vec(x x^T) (16), x (4), 1]`` every log-density and every conditional mean of
    every module is one product ``phi(x) @ W`` with a precomputed matrix ``W``. Per-module
    sums use a global maximum for the exponentials (one reduction instead of one per
    module); a module whose sum underflows falls back to exact per-module log-sum-exp.
    The result equals the torch path up to float64 rounding of the expanded quadratic.
    """

    def __init__(self, mixer: MosaicMixer) -> None:
        modules = list(mixer.internal_models)
        self.n_modules = len(modules)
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
        # inverse: columns [log beta numerator (sum i_sizes) | conditional means (2 each)]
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
        lengths = [m.reference.shape[0] for m in modules]
        self.increments = np.zeros((self.n_modules, max(max(lengths), 1)))
        for j, m in enumerate(modules):
            inc = m.reference_increments.detach().double().cpu().numpy()
            if inc.size:
                self.increments[j, :inc.size] = inc
                self.increments[j, inc.size:] = inc[-1]
            else:
                self.increments[j] = np.nan  # only used when s_next_desired is None
        self.progress = [tuple(v.detach().double().cpu().numpy() for v in m.progress_table)
                         for m in modules]
        self._phi = np.zeros(21)
        self._phi[20] = 1.0
        self._outer = self._phi[:16].reshape(4, 4)

    # -- building the matrices --------------------------------------------------------------

    @staticmethod
    def _params(model: _LatentGMM):
        gmm = model.gmm
        weights = gmm.weights.detach().double().cpu().numpy()
        means = gmm.means.detach().double().cpu().numpy()
        cov = gmm.covariances.detach().double().cpu().numpy()
        a, b = model.affine_parameters()
        return np.log(weights), means, cov, a, b

    @staticmethod
    def _quadratic(cov: np.ndarray, means: np.ndarray, a: np.ndarray, b: np.ndarray,
                   log_w: np.ndarray) -> np.ndarray:
        """Columns (21, K) of ``log w_k N(a x + b; mu_k, cov_k)`` as ``phi(x) @ W``.

        ``a`` is (d, 4): the latent coordinates of the Gaussian from the physical query.
        """
        d = cov.shape[-1]
        chol = np.linalg.cholesky(cov)                                    # (K, d, d)
        eye = np.broadcast_to(np.eye(d), cov.shape)
        inv_chol = np.linalg.solve(chol, eye)                             # L^{-1}
        # white = L^{-1} (a x + b - mu) = g x + h
        g = inv_chol @ a                                                  # (K, d, 4)
        h = np.einsum("kij,kj->ki", inv_chol, b - means)                  # (K, d)
        log_det = np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
        quad = -0.5 * np.einsum("kdi,kdj->kij", g, g)                     # (K, 4, 4)
        lin = -np.einsum("kdi,kd->ki", g, h)                              # (K, 4)
        const = log_w - log_det - 0.5 * d * _LOG_2PI - 0.5 * (h * h).sum(-1)
        k = cov.shape[0]
        return np.concatenate([quad.reshape(k, 16), lin, const[:, None]], axis=1).T

    def _forward_columns(self, model: ForwardModel) -> tuple[np.ndarray, np.ndarray]:
        log_w, means, cov, a, b = self._params(model)
        log_jac = np.log(np.abs(np.linalg.det(a)))
        joint = self._quadratic(cov, means, a, b, log_w)
        joint[20] += log_jac
        cols = list(ForwardModel.INPUTS)
        marginal = self._quadratic(cov[:, cols][:, :, cols], means[:, cols], a[cols], b[cols],
                                   log_w)
        marginal[20] += np.log(np.abs(np.linalg.det(a[np.ix_(cols, cols)])))
        return joint, marginal

    def _inverse_columns(self, model: InverseModel) -> tuple[np.ndarray, np.ndarray]:
        log_w, means, cov, a, b = self._params(model)
        ins, outs = list(InverseModel.INPUTS), list(InverseModel.OUTPUTS)
        cov_ii = cov[:, ins][:, :, ins]
        cov_oi = cov[:, outs][:, :, ins]
        a_in, b_in = a[np.ix_(ins, ins)], b[ins]         # latent inputs from physical inputs
        beta = self._quadratic(cov_ii, means[:, ins], a_in, b_in, log_w)   # eq. 12 numerator
        # eq. 8 in latent coordinates: z_out = mu_o + R (z_in - mu_i), R = S_oi S_ii^{-1}
        gain = np.linalg.solve(cov_ii, np.swapaxes(cov_oi, -1, -2)).swapaxes(-1, -2)  # (K,2,4)
        scale = model.scale.detach().double().cpu().numpy()[outs]
        loc = model.loc.detach().double().cpu().numpy()[outs]
        # physical a_t = z_out * scale + loc + x[base]: affine in the physical inputs
        matrix = np.einsum("ij,kmj->kim", a_in.T, gain) * scale               # (K, 4, 2)
        base = model.base.tolist()
        for o, c in enumerate(outs):
            if base[c] >= 0:
                matrix[:, ins.index(base[c]), o] += 1.0
        bias = (np.einsum("kmj,kj->km", gain, b_in - means[:, ins]) + means[:, outs]) * scale + loc
        k = cov.shape[0]
        mean_cols = np.zeros((21, k, 2))
        mean_cols[16:20] = np.transpose(matrix, (1, 0, 2))
        mean_cols[20] = bias
        return beta, mean_cols.reshape(21, 2 * k)

    # -- per step ---------------------------------------------------------------------------

    def _features(self, x0: float, x1: float, x2: float, x3: float) -> np.ndarray:
        phi = self._phi
        phi[16], phi[17], phi[18], phi[19] = x0, x1, x2, x3
        x = phi[16:20]
        np.multiply(x[:, None], x[None, :], out=self._outer)
        return phi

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

    def log_likelihoods(self, s_t: float, s_prev: float, tau_prev: float,
                        grip_prev: float) -> np.ndarray:
        """Per-module log-likelihoods (K,), joint (eq. 13) or conditional."""
        log_terms = self._features(s_t, s_prev, tau_prev, grip_prev) @ self.f_matrix
        n = int(self.f_offsets[-1])
        if not self.conditional:
            peak = log_terms.max()
            sums = self.f_indicator @ np.exp(log_terms - peak)
            if sums.min() > 0.0:
                return np.log(sums) + peak
            return self._log_sums(log_terms, self.f_offsets)
        return (self._log_sums(log_terms[:n], self.f_offsets)
                - self._log_sums(log_terms[n:], self.f_offsets))

    def responsibilities(self, s_t: float, s_prev: float, tau_prev: float,
                         grip_prev: float) -> np.ndarray:
        """Unfiltered responsibilities (K,) from the forward models (eq. 13)."""
        if not self.conditional:
            log_terms = self._features(s_t, s_prev, tau_prev, grip_prev) @ self.f_matrix
            # one global maximum: the best module's sum is >= 1, a module whose sum
            # underflows has a responsibility below 1e-300 anyway
            sums = self.f_indicator @ np.exp(log_terms - log_terms.max())
            return sums / sums.sum()                                       # eq. 13
        scores = self.log_likelihoods(s_t, s_prev, tau_prev, grip_prev)
        scores = np.exp(scores - scores.max())
        return scores / scores.sum()

    def commands(self, s_t: float, s_next: float, tau_prev: float, grip_prev: float) -> np.ndarray:
        """Each inverse model's GMR command (K, 2) (eqs. 8, 10, 12)."""
        out = self._features(s_t, s_next, tau_prev, grip_prev) @ self.i_matrix
        n = self.n_inverse
        log_beta = out[:n]
        means = out[n:].reshape(n, 2)
        sums, terms = self._module_sums(log_beta, self.i_indicator, self.i_offsets)
        weighted = self.i_indicator * terms                                # (M, K)
        return (weighted @ means) / sums[:, None]                          # eqs. 10, 12


# ----------------------------------------------------------------------------------------
# data and training
# ----------------------------------------------------------------------------------------

@dataclass
class Sequences:
    """Padded teacher-forcing sequences (one per demonstration segment).

    Attributes
    ----------
    s_t, s_prev, s_next : Tensor, shape (B, T)
    a_prev, a_t : Tensor, shape (B, T, 2)
    mask : Tensor, shape (B, T), bool
        True where a sample exists (sequences are padded at the end).
    """

    s_t: Tensor
    s_prev: Tensor
    s_next: Tensor
    a_prev: Tensor
    a_t: Tensor
    mask: Tensor

    @classmethod
    def from_segments(cls, segments: Sequence, dtype: torch.dtype = torch.float64) -> Sequences:
        """Build from segments with 1-D ``angle``, ``torque`` and ``grip`` (length T_i >= 3).

        Row t of a sequence is sample t + 1 of its segment: it needs one previous and one
        next sample.
        """
        lengths = [len(seg.angle) - 2 for seg in segments]
        if not segments or min(lengths) < 1:
            raise ValueError("every segment needs at least 3 samples")
        b, t = len(segments), max(lengths)
        s = torch.zeros(b, t + 2, dtype=dtype)
        a = torch.zeros(b, t + 2, 2, dtype=dtype)
        mask = torch.zeros(b, t, dtype=torch.bool)
        for i, seg in enumerate(segments):
            n = lengths[i] + 2
            s[i, :n] = torch.as_tensor(seg.angle, dtype=dtype)
            a[i, :n, 0] = torch.as_tensor(seg.torque, dtype=dtype)
            a[i, :n, 1] = torch.as_tensor(seg.grip, dtype=dtype)
            # pad by repeating the last sample (padding never reaches the loss)
            s[i, n:] = s[i, n - 1]
            a[i, n:] = a[i, n - 1]
            mask[i, :lengths[i]] = True
        return cls(s[:, 1:-1], s[:, :-2], s[:, 2:], a[:, :-2], a[:, 1:-1], mask)

    def __len__(self) -> int:
        return self.s_t.shape[0]

    def subset(self, index) -> Sequences:
        return Sequences(*(getattr(self, f)[index] for f in
                           ("s_t", "s_prev", "s_next", "a_prev", "a_t", "mask")))


def rollout(mixer: MosaicMixer, sequences: Sequences) -> Tensor:
    """Generate each sequence's actions with the controller's own previous actions.

    The states are the demonstrated ones (``s_t``, ``s_{t-1}`` and ``s*_{t+1} = s_{t+1}``),
    but from the second step on ``a_{t-1}`` is the mixer's previous output, as in the
    control loop (Algorithm 2 feeds the executed command back). The first step uses the
    demonstrated ``a_prev``. Runs :meth:`MosaicMixer.step` (one ``reset()`` per sequence).

    Parameters
    ----------
    sequences : Sequences, (B, T)

    Returns
    -------
    Tensor, shape (B, T, 2): the generated actions (zeros past each sequence's end).
    """
    out = torch.zeros_like(sequences.a_t)
    s_t, s_prev, s_next = (getattr(sequences, f).detach().numpy() for f in
                           ("s_t", "s_prev", "s_next"))
    lengths = sequences.mask.sum(1).tolist()
    for b, n in enumerate(lengths):
        mixer.reset()
        tau, grip = sequences.a_prev[b, 0].tolist()
        for t in range(int(n)):
            action, _ = mixer.step(s_t[b, t], s_prev[b, t], (tau, grip), s_next[b, t])
            tau, grip = float(action[0]), float(action[1])
            out[b, t, 0], out[b, t, 1] = tau, grip
    mixer.reset()
    return out


def action_rmse(mixer: MosaicMixer, sequences: Sequences, *, mode: str = "rollout",
                normalized: bool = True) -> tuple[float, list[float]]:
    """Action RMSE over the valid samples of ``sequences``.

    Parameters
    ----------
    mode : {"rollout", "teacher"}
        ``"rollout"``: actions generated with the mixer's own previous actions
        (:func:`rollout`), the error that matters in the control loop; ``"teacher"``:
        one-step predictions with the demonstrated previous actions (:meth:`forward`).
    normalized : bool
        Divide each channel's error by ``mixer.action_scale`` before pooling.

    Returns
    -------
    rmse : float
        Pooled over both channels (normalized if asked).
    per_channel : list of 2 floats
        Torque (N·m) and grip (N) RMSE in physical units.
    """
    if mode == "rollout":
        actions = rollout(mixer, sequences)
    elif mode == "teacher":
        with torch.no_grad():
            actions = mixer(sequences.s_t, sequences.s_prev, sequences.a_prev,
                            sequences.s_next).actions
    else:
        raise ValueError(f"mode must be 'rollout' or 'teacher', got {mode!r}")
    return sequence_rmse(actions, sequences, mixer.action_scale if normalized else None)


def sequence_rmse(actions: Tensor, sequences: Sequences, scale: Tensor | None = None,
                  rows: Tensor | None = None) -> tuple[float | None, list[float]]:
    """RMSE of ``actions`` (B, T, 2) against ``sequences.a_t`` over the valid samples.

    Parameters
    ----------
    scale : Tensor, shape (2,), optional
        Divide each channel's error by it before pooling.
    rows : Tensor of bool, shape (B,), optional
        Only these sequences.

    Returns
    -------
    rmse : float or None
        Pooled over both channels (scaled if asked); None if no sample is selected.
    per_channel : list of 2 floats
        Torque and grip RMSE in physical units (NaN if no sample is selected).
    """
    mask = sequences.mask if rows is None else sequences.mask & rows.unsqueeze(-1)
    err = (actions - sequences.a_t)[mask]                                 # (N, 2)
    per_channel = err.pow(2).mean(0).sqrt().tolist()
    pooled = err if scale is None else err / scale
    return (float(pooled.pow(2).mean().sqrt()) if err.numel() else None), per_channel


def _standardization(z_raw: Tensor) -> tuple[Tensor, Tensor]:
    loc = z_raw.mean(0)
    scale = z_raw.std(0)
    scale = torch.where(scale > 1e-12, scale, torch.ones_like(scale))
    return loc, scale


def _fit_latent(cls, data: Tensor, candidates: Sequence[int], *, differences: bool,
                reg_covar: float, max_iter: int, tol: float, n_init: int, seed: int,
                progress: bool, selection: str = "bic", groups=None, folds=None):
    probe = cls(GaussianMixture(1, data.shape[1], dtype=data.dtype), differences=differences)
    z_raw = probe.latent(data) if differences else data
    loc, scale = _standardization(z_raw)
    z = (z_raw - loc) / scale
    candidates = sorted({int(k) for k in candidates if int(k) <= z.shape[0]})
    if not candidates:
        raise ValueError(f"no candidate number of Gaussians fits {z.shape[0]} samples")
    best, scores = select_n_components(z, candidates, criterion=selection, groups=groups,
                                       folds=folds, reg_covar=reg_covar, max_iter=max_iter,
                                       tol=tol, n_init=n_init, seed=seed, progress=progress)
    model = cls(best, differences=differences, loc=loc, scale=scale)
    return model, {int(k): float(v) for k, v in scores.items()}


def fit_forward_model(data: Tensor, candidates: Sequence[int], *, differences: bool = True,
                      reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-4,
                      n_init: int = 1, seed: int = 0, progress: bool = False,
                      selection: str = "bic", groups=None, folds=None
                      ) -> tuple[ForwardModel, dict[int, float]]:
    """EM with selection of the number of Gaussians (paper sec. 4.3.2, Fig. 9: BIC).

    Parameters
    ----------
    data : Tensor, shape (M, 4)
        Rows ``[s_t, s_{t-1}, tau_{t-1}, F_{t-1}]`` (``DemoSet.forward_data``).
    candidates : sequence of int
        Numbers of Gaussians to try.
    selection : {"bic", "bic_effective", "heldout", "aic"}
        The criterion of :func:`torchmosaic.gmm.select_n_components`.
    groups : Tensor, shape (M,), optional
        The segment of each row (``bic_effective``'s autocorrelation times; ``heldout``'s
        folds when ``folds`` is not given).
    folds : Tensor, shape (M,), optional
        The held-out fold of each row for ``heldout`` (e.g. the repetition of its segment).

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
                       selection=selection, groups=groups, folds=folds)


def fit_inverse_model(data: Tensor, candidates: Sequence[int], *, differences: bool = True,
                      reg_covar: float = 1e-6, max_iter: int = 100, tol: float = 1e-4,
                      n_init: int = 1, seed: int = 0, progress: bool = False,
                      selection: str = "bic", groups=None, folds=None
                      ) -> tuple[InverseModel, dict[int, float]]:
    """As :func:`fit_forward_model` for rows ``[s_t, s_{t+1}, tau_{t-1}, F_{t-1}, tau_t, F_t]``
    (``DemoSet.inverse_data``), data : Tensor, shape (M, 6)."""
    return _fit_latent(InverseModel, torch.as_tensor(data, dtype=torch.float64), candidates,
                       differences=differences, reg_covar=reg_covar, max_iter=max_iter,
                       tol=tol, n_init=n_init, seed=seed, progress=progress,
                       selection=selection, groups=groups, folds=folds)


def fit_internal_model(forward_data: Tensor, inverse_data: Tensor, *,
                       forward_candidates: Sequence[int], inverse_candidates: Sequence[int],
                       reference: Tensor | None = None, name: str = "",
                       inverse_reg_covar: float | None = None,
                       forward_reg_covar: float | None = None,
                       forward_groups=None, inverse_groups=None, forward_folds=None,
                       inverse_folds=None, **fit_kwargs
                       ) -> tuple[InternalModel, dict[str, dict[int, float]]]:
    """Fit one module's forward and inverse models by EM and a selection criterion.

    Parameters
    ----------
    forward_data : Tensor, shape (M, 4)
    inverse_data : Tensor, shape (M', 6)
    reference : Tensor, shape (T, 3), optional
    inverse_reg_covar : float, optional
        ``reg_covar`` of the inverse model only (default: the shared ``reg_covar``).
    forward_reg_covar : float, optional
        ``reg_covar`` of the forward model only (default: the shared ``reg_covar``).
    forward_groups, forward_folds : Tensor, shape (M,), optional
    inverse_groups, inverse_folds : Tensor, shape (M',), optional
        Segment and held-out fold of each row (see :func:`fit_forward_model`).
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
                                             **with_reg(forward_reg_covar))
    inverse_model, bic_i = fit_inverse_model(inverse_data, inverse_candidates,
                                             groups=inverse_groups, folds=inverse_folds,
                                             **with_reg(inverse_reg_covar))
    return InternalModel(forward_model, inverse_model, reference, name), \
        {"forward": bic_f, "inverse": bic_i}


def fine_tune(mixer: MosaicMixer, train: Sequences, *, steps: int = 100, lr: float = 3e-3,
              batch_size: int = 16, seed: int = 0, progress: bool = False,
              callback=None) -> list[float]:
    """Gradient training: fine-tune every GMM jointly through the mixer.

    Minimizes the teacher-forced action-prediction loss (mean squared error of the blended
    command, each channel divided by ``mixer.action_scale``) with Adam on all GMM
    parameters. The forward models receive gradient through the responsibilities, the
    inverse models through their commands.

    Parameters
    ----------
    train : Sequences
        Training sequences (B, T).
    callback : callable(step, loss), optional

    Returns
    -------
    list of float : the loss at each step.
    """
    from torchmosaic.progress import progress as _progress

    params = [p for p in mixer.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the mixer has no trainable parameters")
    optimizer = torch.optim.Adam(params, lr=lr)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    for step in _progress(range(steps), enabled=progress, desc="fine-tune"):
        index = torch.randperm(len(train), generator=generator)[:batch_size]
        batch = train.subset(index)
        out = mixer(batch.s_t, batch.s_prev, batch.a_prev, batch.s_next)
        err = ((out.actions - batch.a_t) / mixer.action_scale)[batch.mask]
        loss = err.pow(2).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"fine-tuning diverged at step {step} (loss {loss.item()});"
                                     " lower model.gradient_lr")
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        if callback is not None:
            callback(step, float(loss))
    mixer._fast = None
    return losses
