"""The MOSAIC mixer: modules blended by their responsibilities (paper sec. 3.3, Algorithm 2).

:class:`MosaicMixer` blends the modules' commands by their responsibilities (eq. 13),
low-pass filtered (sec. 4.4), plus an optional constant offset per action channel (the
task's; the bottle's is its compensation torque, Algorithm 2, line 16). The filter runs on the responsibilities, as in
the paper (``filter_domain="responsibility"``), or on the log-likelihoods before the
softmax (``"log_likelihood"``); see :class:`MosaicMixer`. It has two paths that compute the
same numbers:

- ``forward(...)``: batched and teacher-forced over whole sequences ``(B, T)``, in torch,
  differentiable in every GMM parameter (used for evaluation and gradient fine-tuning);
- ``reset()`` / ``step(...)``: online, one control step at a time, from float64 numpy arrays
  (:mod:`torchmosaic.mosaic.online`: every module's models compiled into two queries of
  :mod:`torchmosaic.gmm.quadratic`, about 20 small array operations per step, no torch
  dispatch), for a control loop at 100 Hz-1 kHz.

Desired next state. The inverse models need ``s*_{t+1}``. When the caller does not give
it, the mixer follows the modules' reference trajectories (each cluster's soft-DTW
barycenter, :func:`torchmosaic.dtw.barycenter`): ``s*_{t+1} = s_t + sum_k lambda_k v_k``,
with ``lambda`` the filtered responsibilities and ``v_k`` module k's reference state
increment (a ``d_s`` vector): at step ``n`` since ``reset()`` (``desired="reference"``,
held at its last value past the reference's end), or where the state has got to
(``"progress"``: for ``d_s = 1`` at the reference angle reached, for ``d_s > 1`` at the
reference sample nearest to ``s_t``, Euclidean). ``desired="constant"`` uses
``s_t + desired_velocity * dt`` on every state channel.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain

import numpy as np
import torch
from torch import Tensor, nn

from torchmosaic.mosaic.models import InternalModel, as_states
from torchmosaic.mosaic.online import DESIRED_CODES, _FastPath, interp_float
from torchmosaic.task import Task

__all__ = ["MosaicMixer", "MixerOutput", "fine_tune", "LOG_LIKELIHOOD_FLOOR",
           "FILTER_DOMAINS", "RESPONSIBILITIES", "DESIRED"]

# With filter_domain="log_likelihood", one step's log-likelihood counts at most this many
# nats below the best module's: a single outlier sample cannot shut a module out for long.
LOG_LIKELIHOOD_FLOOR = 1000.0
#: what the low-pass filter runs on (the app's ``mixer.filter_domain``)
FILTER_DOMAINS = ("log_likelihood", "responsibility")
#: the likelihood behind the responsibilities (``mixer.responsibility``)
RESPONSIBILITIES = ("joint", "conditional")
_VERSION = operator.attrgetter("_version")   # a tensor's in-place version counter
#: where the desired next state comes from (``mixer.desired``)
DESIRED = ("progress", "reference", "constant")


@dataclass
class MixerOutput:
    """What :meth:`MosaicMixer.forward` returns.

    Attributes
    ----------
    actions : Tensor, shape (B, T, d_a)
        Blended commands (eq. 14) plus the action offset.
    responsibilities : Tensor, shape (B, T, K)
        Filtered responsibilities used for the blend (one-hot in hard-switch mode).
    raw_responsibilities : Tensor, shape (B, T, K)
        Unfiltered responsibilities (eq. 13), a softmax of ``log_likelihoods``.
    log_likelihoods : Tensor, shape (B, T, K)
        Per-module log-likelihoods (joint or conditional).
    module_actions : Tensor, shape (B, T, K, d_a)
        Each inverse model's command.
    s_next_desired : Tensor, shape (B, T, d_s), or (B, T) for states given as (B, T)
        The desired next state that was used.
    """

    actions: Tensor
    responsibilities: Tensor
    raw_responsibilities: Tensor
    log_likelihoods: Tensor
    module_actions: Tensor
    s_next_desired: Tensor


class MosaicMixer(nn.Module):
    """Blend K internal models by their responsibilities (paper sec. 3.3, Algorithm 2).

    The defaults are the app's (``conf/mixer/default.yaml``,
    :class:`torchmosaic.config.MixerConfig`).

    Parameters
    ----------
    internal_models : sequence of InternalModel
        The modules, all over the same ``d_s`` and ``d_a``.
    smoothing : float
        Low-pass coefficient ``alpha`` in ``[0, 1)``:
        ``lambda_bar_t = alpha * lambda_bar_{t-1} + (1 - alpha) * lambda_t``, with
        ``lambda_bar`` starting at the first step's unfiltered value after ``reset()``.
        0 disables the filter (sec. 4.4).
    filter_domain : {"log_likelihood", "responsibility"}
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
    action_offset : sequence of float, shape (d_a,), optional
        A constant added to the blend, one value per action channel (the bottle's task sets
        its compensation torque on the torque channel, N·m, Algorithm 2 line 16); none if
        None.
    hard_switch : bool
        Use the argmax of the filtered responsibilities (one module at a time), a baseline.
    desired : {"progress", "reference", "constant"}
        Default source of ``s*_{t+1}``; see the module docstring. ``"progress"`` takes each
        module's reference increment where the state has got to, not at the time since
        ``reset()``: a cap that is still stuck is asked to stay, however long the
        demonstrations took to break it.
    desired_velocity : float
        State units per second for ``desired="constant"`` (every state channel).
    dt : float
        Control period (s) for ``desired="constant"``.
    action_scale : Tensor, shape (d_a,), optional
        Typical magnitude of each action channel, used to normalize losses and RMSE.
    task : Task, optional
        The channel names and units (stored in checkpoints); a generic one of the models'
        ``d_s``, ``d_a`` if None.
    """

    def __init__(self, internal_models: Sequence[InternalModel], *, smoothing: float = 0.8,
                 responsibility: str = "joint", action_offset: Sequence[float] | None = None,
                 hard_switch: bool = False, desired: str = "progress",
                 desired_velocity: float = 1.0, dt: float = 0.01,
                 action_scale: Tensor | None = None,
                 filter_domain: str = "log_likelihood", task: Task | None = None) -> None:
        super().__init__()
        if not internal_models:
            raise ValueError("MosaicMixer needs at least one internal model")
        if not 0.0 <= float(smoothing) < 1.0:
            raise ValueError(f"smoothing (the low-pass coefficient) must lie in [0, 1), "
                             f"got {smoothing}")
        if responsibility not in RESPONSIBILITIES:
            raise ValueError(f"responsibility must be one of {RESPONSIBILITIES}, "
                             f"got {responsibility!r}")
        if desired not in DESIRED:
            raise ValueError(f"desired must be one of {DESIRED}, got {desired!r}")
        if filter_domain not in FILTER_DOMAINS:
            raise ValueError(f"filter_domain must be one of {FILTER_DOMAINS}, "
                             f"got {filter_domain!r}")
        dims = {(m.d_s, m.d_a) for m in internal_models}
        if len(dims) != 1:
            raise ValueError(f"all internal models need the same (d_s, d_a); got {sorted(dims)}")
        ((d_s, d_a),) = dims
        if task is None:
            task = Task.generic(d_s, d_a)
        elif (task.d_s, task.d_a) != (d_s, d_a):
            raise ValueError(f"task {task.name!r} has d_s={task.d_s}, d_a={task.d_a} but the "
                             f"internal models have d_s={d_s}, d_a={d_a}")
        self.task = task
        self.internal_models = nn.ModuleList(internal_models)
        self.smoothing = float(smoothing)
        self.filter_domain = filter_domain
        self.responsibility = responsibility
        offset = None if action_offset is None else [float(v) for v in action_offset]
        if offset is not None and len(offset) != d_a:
            raise ValueError(f"action_offset has {len(offset)} values; give one per action "
                             f"channel ({d_a}: {list(task.action_names)})")
        self.action_offset = None if offset is None or not any(offset) else offset
        self._offset_np = (None if self.action_offset is None
                           else np.asarray(self.action_offset, dtype=np.float64))
        self.hard_switch = bool(hard_switch)
        self.desired = desired
        self.desired_velocity = float(desired_velocity)
        self.dt = float(dt)
        dtype = internal_models[0].forward_model.loc.dtype
        scale = (torch.ones(d_a, dtype=dtype) if action_scale is None
                 else torch.as_tensor(action_scale, dtype=dtype).clone())
        if scale.shape != (d_a,):
            raise ValueError(f"action_scale must have shape ({d_a},), one per action channel; "
                             f"got {tuple(scale.shape)}")
        self.register_buffer("action_scale", scale)
        self._fast: _FastPath | None = None
        self._fast_key = None
        self._fast_parameters: list[Tensor] = []
        self._fast_versions = 0
        self._memory = _StepMemory()

    @property
    def n_modules(self) -> int:
        return len(self.internal_models)

    @property
    def d_s(self) -> int:
        """Number of state channels."""
        return self.internal_models[0].d_s

    @property
    def d_a(self) -> int:
        """Number of action channels."""
        return self.internal_models[0].d_a

    # -- configuration for checkpoints ----------------------------------------------------

    def spec(self) -> dict:
        """Plain-value description; ``MosaicMixer.from_spec(spec)`` rebuilds the shapes."""
        return {
            "modules": [m.spec() for m in self.internal_models],
            "smoothing": self.smoothing,
            "filter_domain": self.filter_domain,
            "responsibility": self.responsibility,
            "action_offset": self.action_offset,
            "hard_switch": self.hard_switch,
            "desired": self.desired,
            "desired_velocity": self.desired_velocity,
            "dt": self.dt,
            "task": self.task.spec(),
        }

    @classmethod
    def from_spec(cls, spec: dict, **overrides) -> MosaicMixer:
        """An unfitted mixer with the shapes of ``spec``; fill it with ``load_state_dict``.

        A spec written before ``filter_domain`` existed gets the paper's filter on the
        responsibilities; one written before tasks existed is upgraded by
        :mod:`torchmosaic.checkpoint`, which reads the files.
        """
        modules = [InternalModel.from_spec(s) for s in spec["modules"]]
        options = {k: v for k, v in spec.items() if k != "modules"}
        options.setdefault("filter_domain", "responsibility")  # checkpoints before the option
        if "task" in options:
            options["task"] = Task.from_spec(options["task"])
        options.update(overrides)
        return cls(modules, **options)

    def with_options(self, **options) -> MosaicMixer:
        """A mixer sharing these internal models, with other options (e.g. ``hard_switch``)."""
        spec = self.spec()
        kwargs = {k: v for k, v in spec.items() if k not in ("modules", "task")}
        kwargs["task"] = self.task
        kwargs.update(options)
        return MosaicMixer(list(self.internal_models), action_scale=self.action_scale, **kwargs)

    # -- the pure tensor parts ------------------------------------------------------------

    def log_likelihoods(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor) -> Tensor:
        """Per-module log-likelihoods.

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (..., d_s), or (...) when d_s = 1
        a_prev : Tensor, shape (..., d_a)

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

    def _no_reference(self, m: InternalModel) -> ValueError:
        return ValueError(f"module {m.name or '?'} has no reference trajectory, so "
                          "s_next_desired cannot default to it; pass s_next_desired or use "
                          "desired='constant'")

    def _reference_increments(self, steps: int, like: Tensor) -> Tensor:
        """(T, K, d_s) reference state increments for steps 0..T-1 since reset."""
        columns = []
        for m in self.internal_models:
            inc = m.reference_increments.to(like)                          # (L, d_s)
            if inc.shape[0] == 0:
                raise self._no_reference(m)
            index = torch.clamp(torch.arange(steps, device=like.device), max=inc.shape[0] - 1)
            columns.append(inc[index])
        return torch.stack(columns, dim=-2)

    def _progress_increments(self, s_t: Tensor) -> Tensor:
        """(..., K, d_s) reference increments where the state ``s_t`` (..., d_s) has got to."""
        columns = []
        for m in self.internal_models:
            if m.reference.shape[0] < 2:
                raise self._no_reference(m)
            if self.d_s == 1:
                angle, inc = (v.to(s_t) for v in m.progress_table)
                columns.append(_interp(s_t[..., 0], angle, inc).unsqueeze(-1))
            else:   # the increment at the reference sample nearest to s_t
                states = m.reference[:, :self.d_s].to(s_t)                 # (L, d_s)
                inc = m.reference_increments.to(s_t)
                dist = (s_t.detach().unsqueeze(-2) - states).pow(2).sum(-1)  # (..., L)
                columns.append(inc[dist.argmin(-1)])
        return torch.stack(columns, dim=-2)

    def forward(self, s_t: Tensor, s_prev: Tensor, a_prev: Tensor,
                s_next_desired: Tensor | None = None) -> MixerOutput:
        """Batched, teacher-forced mixing over whole sequences (differentiable).

        Each sequence starts from a fresh ``reset()``: this equals calling :meth:`step`
        along the time axis of each sequence.

        Parameters
        ----------
        s_t, s_prev : Tensor, shape (B, T, d_s), or (B, T) when d_s = 1
            Measured state now and one step before.
        a_prev : Tensor, shape (B, T, d_a)
            The previous action.
        s_next_desired : Tensor, shape like s_t, optional
            The desired next state; the mixer's default (``desired``) if None.

        Returns
        -------
        MixerOutput
        """
        dtype = self.action_scale.dtype
        s_t, s_prev, a_prev = (torch.as_tensor(v, dtype=dtype) for v in (s_t, s_prev, a_prev))
        if a_prev.dim() != 3 or a_prev.shape[-1] != self.d_a:
            raise ValueError(f"forward expects a_prev of shape (B, T, {self.d_a}); got "
                             f"{tuple(a_prev.shape)}")
        batch = a_prev.shape[:-1]
        s_t, flat = as_states(s_t, self.d_s, batch, "s_t")
        s_prev = as_states(s_prev, self.d_s, batch, "s_prev")[0]
        log_lik = self.log_likelihoods(s_t, s_prev, a_prev)                # (B, T, K)
        raw = self.responsibilities(log_lik)
        filtered = self.filtered_responsibilities(log_lik)
        if self.hard_switch:
            filtered = nn.functional.one_hot(filtered.argmax(-1), self.n_modules).to(dtype)
        if s_next_desired is None:
            if self.desired == "reference":
                inc = self._reference_increments(s_t.shape[1], s_t)         # (T, K, d_s)
                s_next = s_t + (filtered.unsqueeze(-1) * inc).sum(-2)
            elif self.desired == "progress":
                inc = self._progress_increments(s_t)                       # (B, T, K, d_s)
                s_next = s_t + (filtered.unsqueeze(-1) * inc).sum(-2)
            else:
                s_next = s_t + self.desired_velocity * self.dt
        else:
            s_next = as_states(torch.as_tensor(s_next_desired, dtype=dtype), self.d_s, batch,
                               "s_next_desired")[0]
        rows = (s_t.reshape(-1, self.d_s), s_next.reshape(-1, self.d_s),
                a_prev.reshape(-1, self.d_a))
        commands = torch.stack([m.inverse_model.command(*rows) for m in self.internal_models],
                               dim=-2).reshape(*batch, self.n_modules, self.d_a)  # (B,T,K,d_a)
        actions = (filtered.unsqueeze(-1) * commands).sum(-2)                # eq. 14
        if self.action_offset is not None:
            actions = actions + actions.new_tensor(self.action_offset)
        return MixerOutput(actions, filtered, raw, log_lik, commands,
                           s_next[..., 0] if flat else s_next)

    # -- online control -------------------------------------------------------------------

    def _snapshot_key(self) -> tuple:
        """What the online snapshot depends on: every parameter and buffer (identity and
        in-place version) and the option that changes its matrices."""
        tensors = list(chain(self.parameters(), self.buffers()))
        return (tuple(map(id, tensors)), sum(map(_VERSION, tensors)), self.responsibility,
                tuple(m.inverse_model.inputs for m in self.internal_models))

    def _fast_path(self) -> _FastPath:
        """The online snapshot, rebuilt if any parameter or buffer changed since it was taken
        (``load_state_dict``, an optimizer step, an in-place edit, ``.to(...)``)."""
        key = self._snapshot_key()
        if self._fast is None or key != self._fast_key:
            self._fast = _FastPath(self, LOG_LIKELIHOOD_FLOOR)
            self._fast_key = key
            self._fast_parameters = list(self.parameters())
            self._fast_versions = sum(map(_VERSION, self._fast_parameters))
        return self._fast

    def _current_fast_path(self) -> _FastPath:
        """:meth:`_fast_path` with a cheaper check per step (about 3 us): the versions of the
        parameters the snapshot was taken from. A buffer edited in place (``loc``,
        ``scale``, ``reference``) between two steps is seen at the next ``reset()``."""
        fast = self._fast
        if (fast is not None and sum(map(_VERSION, self._fast_parameters)) == self._fast_versions
                and self.responsibility == self._fast_key[2]):
            return fast
        return self._fast_path()

    def __getstate__(self) -> dict:
        """Pickle and deepcopy without the online snapshot (the compiled step is not
        picklable); the copy takes its own at its first step."""
        state = self.__dict__.copy()
        state["_fast"] = state["_fast_key"] = None
        return state

    def _apply(self, fn, *args, **kwargs):
        self._fast = None                     # .to(...), .double(), ...: new tensors
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args, **kwargs):
        self._fast = None                     # also with assign=True (new tensors)
        super()._load_from_state_dict(*args, **kwargs)

    def reset(self) -> None:
        """Start a new turning cycle: clear the filter and the step counter.

        The online path works on a float64 snapshot of every model's parameters; it is
        retaken whenever they change (``load_state_dict``, an optimizer step, any in-place
        edit of a parameter, ``.to(...)``), so no call to ``reset()`` is needed for that;
        ``reset()`` also checks every buffer.
        """
        self._fast_path()
        self._memory = _StepMemory()

    def step(self, s_t, s_prev, a_prev, s_next_desired=None) -> tuple[Tensor, Tensor]:
        """One control step (Algorithm 2, lines 4-16).

        Parameters
        ----------
        s_t, s_prev : float or array/Tensor, shape (d_s,)
            State now and at the previous step (a float, 0-d or shape (1,) when d_s = 1).
        a_prev : sequence of d_a floats or Tensor, shape (d_a,)
            The previous action (the bottle: torque N·m, grip N).
        s_next_desired : float or array/Tensor, shape (d_s,), optional
            Desired next state; the mixer's default when None.

        Returns
        -------
        action : Tensor, shape (d_a,), float64
            The command to execute.
        responsibilities : Tensor, shape (K,), float64
            The filtered responsibilities used (one-hot in hard-switch mode).

        Raises
        ------
        ValueError
            An argument holds a NaN or inf (or a value whose square overflows float64); the
            message names the argument and the channel. It is raised before the filter or
            the step counter changes, so the caller can skip the sample: the next step gives
            what it would have given without it.
        """
        self._memory.calls += 1
        fast = self._current_fast_path()
        # one query buffer: (s_t, s_prev, a_prev) for the forward models, then s_prev's
        # place takes s*_{t+1} for the inverse ones
        _put(fast.s_t, s_t, "s_t")
        _put(fast.middle, s_prev, "s_prev")
        _put(fast.a_prev, a_prev, "a_prev")
        given = s_next_desired is not None
        if given:
            _put(fast.s_next, s_next_desired, "s_next_desired")
        kernel = fast.kernel
        if kernel is not None:           # the whole step in compiled code (online.py)
            code = DESIRED_CODES["given" if given else self.desired]
            if not given and self.desired == "constant":
                np.add(fast.s_t, self.desired_velocity * self.dt, out=fast.s_next)
            memory = self._memory
            state = memory.state
            if state is None or state.shape[0] != fast.n_modules:
                state = memory.state = np.zeros(fast.n_modules)
                memory.filtered = None
            out = kernel.step(state, memory.filtered is not None, memory.n, self.smoothing,
                              self.filter_domain == "log_likelihood", self.hard_switch, code)
            if out is None:
                self._reject_non_finite(fast, given)
            memory.filtered = state
            memory.n += 1
            action, weights = out
            if self._offset_np is not None:
                action += self._offset_np
            return torch.from_numpy(action), torch.from_numpy(weights)
        # one dot product per query, before anything the next step depends on changes: it
        # is finite exactly when every quadratic feature x_i x_j is (no NaN, no inf, none
        # whose square overflows)
        x = fast.x
        if not math.isfinite(np.dot(x, x)) or (given and not math.isfinite(
                np.dot(fast.s_next, fast.s_next))):
            self._reject_non_finite(fast, given)
        # K is small: the filter runs in Python floats (about 2 us against 6 us in numpy)
        log_lik = fast.log_likelihoods()
        alpha = self.smoothing
        memory = self._memory
        previous = memory.filtered
        if self.filter_domain == "log_likelihood":
            floor = max(log_lik) - LOG_LIKELIHOOD_FLOOR
            log_lik = [v if v > floor else floor for v in log_lik]
            state = (log_lik if previous is None or alpha == 0.0
                     else [alpha * p + (1 - alpha) * v for p, v in zip(previous, log_lik)])
            used = _softmax(state)
        else:
            raw = _softmax(log_lik)                                                # eq. 13
            state = used = (raw if previous is None or alpha == 0.0
                            else [alpha * p + (1 - alpha) * v for p, v in zip(previous, raw)])
        memory.filtered = state
        if self.hard_switch:
            best = used.index(max(used))
            used = [0.0] * len(used)
            used[best] = 1.0
        weights = np.array(used)
        if given:
            np.copyto(fast.middle, fast.s_next)
        elif self.desired == "constant":
            np.add(fast.s_t, self.desired_velocity * self.dt, out=fast.middle)
        elif fast.d_s == 1 and self.desired == "reference":
            column = fast.increment_lists[min(memory.n, len(fast.increment_lists) - 1)]
            fast.middle[0] = fast.s_t[0] + sum(map(operator.mul, used, column))
        elif fast.d_s == 1:                                     # progress, in floats
            s = float(fast.s_t[0])
            column = [interp_float(s, angles, inc) for angles, inc in fast.progress]
            fast.middle[0] = s + sum(map(operator.mul, used, column))
        else:
            column = (fast.increments[min(memory.n, fast.increments.shape[0] - 1)]
                      if self.desired == "reference" else self._progress_column(fast))
            np.add(fast.s_t, np.dot(weights, column), out=fast.middle)
        action = fast.action(weights)                                              # eq. 14
        if self._offset_np is not None:
            action += self._offset_np
        memory.n += 1
        return torch.from_numpy(action), torch.from_numpy(weights)

    @property
    def desired_state(self) -> Tensor | None:
        """The desired next state ``s*_{t+1}`` (shape ``(d_s,)``, float64) that the last
        :meth:`step` fed the inverse models: the one given, or the mixer's own (``desired``).

        None after :meth:`reset` and after a step that raised. A robot can track it with its
        own impedance, as a person's hand follows the motion it plans (the wrist's
        ``rendered_damping``, :mod:`torchmosaic.robot.wrist`).
        """
        memory, fast = self._memory, self._fast
        if fast is None or memory.n == 0 or memory.calls != memory.n:
            return None
        return torch.from_numpy(fast.middle.copy())

    def _reject_non_finite(self, fast: _FastPath, given: bool) -> None:
        """Raise the ValueError of :meth:`step` for the first NaN or inf among its
        arguments (already in the snapshot's query buffers), else for the largest value."""
        names = self.task.state_names, self.task.action_names
        arguments = [("s_t", fast.s_t, names[0]), ("s_prev", fast.middle, names[0]),
                     ("a_prev", fast.a_prev, names[1])]
        if given:
            arguments.append(("s_next_desired", fast.s_next, names[0]))
        bad = [(argument, j, channels[j], values[j]) for argument, values, channels in arguments
               for j in np.flatnonzero(~np.isfinite(values))]
        detail = ""
        if not bad:   # finite, but too large for the quadratic features
            bad = [max(((argument, j, channels[j], values[j])
                        for argument, values, channels in arguments for j in range(len(values))),
                       key=lambda item: abs(item[3]))]
            detail = ", too large: its square overflows float64"
        argument, j, channel, value = bad[0]
        raise ValueError(f"step: {argument} channel {j} ({channel!r}) is {value}{detail}; it "
                         f"would make every later action NaN. The mixer's state is unchanged: "
                         f"skip this sample (or stop safely) and call step() again with finite "
                         f"values")

    @staticmethod
    def _progress_column(fast: _FastPath) -> np.ndarray:
        """(K, d_s) reference increments where ``s_t`` has got to (``desired="progress"``,
        ``d_s > 1``: the increment at the nearest reference sample)."""
        s_t = fast.s_t
        columns = []
        for states, inc in fast.progress:
            if inc.shape[0] == 0:
                columns.append(np.full(fast.d_s, np.nan))
                continue
            columns.append(inc[int(((states - s_t) ** 2).sum(-1).argmin())])
        return np.array(columns)


def _softmax(values: list[float]) -> list[float]:
    """``softmax`` of a few Python floats (eq. 13 over the modules)."""
    peak = max(values)
    weights = [math.exp(v - peak) for v in values]
    total = sum(weights)
    return [w / total for w in weights]


class _StepMemory:
    """What :meth:`MosaicMixer.step` carries from one step to the next (a plain object: an
    attribute write on an ``nn.Module`` costs about 1 us)."""

    __slots__ = ("filtered", "n", "calls", "state")

    def __init__(self) -> None:
        self.filtered: list[float] | np.ndarray | None = None   # the filter's state
        self.n = 0                                               # steps since reset()
        self.calls = 0                            # step() calls since reset(), raised or not
        self.state: np.ndarray | None = None   # the compiled step's filter state (K,)


def _put(out: np.ndarray, value, name: str) -> None:
    """Write a step argument (a float when ``out`` has one entry, else an array, sequence or
    Tensor of ``out.size`` values) into the float64 view ``out``."""
    size = out.shape[0]
    kind = type(value)
    if size == 1 and (kind is float or kind is int or isinstance(value, np.floating)):
        out[0] = value
        return
    if (kind is tuple or kind is list) and len(value) == size:
        out[:] = value
        return
    if isinstance(value, Tensor):
        if value.numel() == size:                  # tolist/item: no numpy round trip
            if size == 1:
                out[0] = value.item()
            else:
                out[:] = (value if value.dim() == 1 else value.reshape(size)).tolist()
            return
        value = value.detach().cpu().numpy()
    array = np.asarray(value, dtype=np.float64)
    if array.size != size:
        raise ValueError(f"step: {name} must have {size} value(s) (shape ({size},)"
                         f"{', or a float' if size == 1 else ''}), got shape {array.shape}")
    out[:] = array.reshape(size)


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


def fine_tune(mixer: MosaicMixer, train, *, steps: int = 100, lr: float = 3e-3,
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
