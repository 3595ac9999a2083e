"""A manipulation task: its state and action channels, in one place (the data layer).

A :class:`Task` names the ``d_s`` state channels ``s`` and the ``d_a`` action channels ``a``
with their units and scales, and it owns the column layout that every learning stage
uses. An *episode* is a pair ``(states, actions)`` of tensors, shapes ``(T, d_s)`` and
``(T, d_a)``, sampled at the control rate. From episodes the task builds:

- the forward-model rows ``[s_t (d_s), s_{t-1} (d_s), a_{t-1} (d_a)]`` (paper sec. 3.2.3,
  the inputs of eq. 5 and eq. 13), :meth:`Task.forward_rows`;
- the inverse-model rows ``[s_t (d_s), s*_{t+1} (d_s), a_{t-1} (d_a), a_t (d_a)]``
  (eq. 14's GMM), :meth:`Task.inverse_rows`;
- the series that soft-DTW compares (sec. 4.3.1), ``[states, actions] / scale`` of shape
  ``(T, d_s + d_a)``, :meth:`Task.series`.

A task's own channels live with its data (the bottle's :data:`torchmosaic.data.BOTTLE`,
LASA's :data:`torchmosaic.data.lasa.LASA`). Nothing here imports Hydra or any model code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Task", "StatesActions",
           "MIN_EPISODE_LENGTH", "check_heldout_split"]

#: One episode's ``(states (T, d_s), actions (T, d_a))``. (The robot's run of one episode
#: is another thing: :class:`torchmosaic.robot.controller.Episode`.)
StatesActions = tuple[Tensor, Tensor]
#: The fewest samples an episode may have: an inverse-model row ``[s_t, s_{t+1}, a_{t-1},
#: a_t]`` needs a previous and a next sample.
MIN_EPISODE_LENGTH = 3


@dataclass(frozen=True)
class Task:
    """The state and action channels of a task, and the row layout built from them.

    Parameters
    ----------
    name : str
        A label (``"bottle"``, ``"lasa"``).
    state_names, action_names : sequence of str
        One name per state channel (``d_s >= 1``) and per action channel (``d_a >= 1``).
    state_units, action_units : sequence of str, optional
        Units, one per channel (empty strings if not given).
    scale : sequence of float, optional
        What :meth:`series` divides ``[states, actions]`` by, one positive number per
        channel (``d_s + d_a``); all ones if not given.

    Examples
    --------
    >>> task = Task("reach", ("x", "y", "z"), ("fx", "fy", "fz", "mx", "my", "mz"))
    >>> task.d_s, task.d_a, task.forward_width, task.inverse_width
    (3, 6, 12, 18)
    """

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    state_units: tuple[str, ...] = ()
    action_units: tuple[str, ...] = ()
    scale: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        def names(value, what: str) -> tuple[str, ...]:
            if isinstance(value, str):
                value = (value,)
            value = tuple(str(v) for v in value)
            if not value:
                raise ValueError(f"task {self.name!r}: {what} must name at least one channel")
            return value

        states = names(self.state_names, "state_names")
        actions = names(self.action_names, "action_names")
        channels = states + actions
        if len(set(channels)) != len(channels):
            raise ValueError(f"task {self.name!r}: channel names must be unique, got "
                             f"{list(channels)}")
        object.__setattr__(self, "state_names", states)
        object.__setattr__(self, "action_names", actions)
        for field_, n, what in ((self.state_units, len(states), "state_units"),
                                (self.action_units, len(actions), "action_units")):
            units = tuple(str(u) for u in ((field_,) if isinstance(field_, str) else field_))
            if units and len(units) != n:
                raise ValueError(f"task {self.name!r}: {what} has {len(units)} entries for "
                                 f"{n} channels; give one unit per channel")
            object.__setattr__(self, what, units or ("",) * n)
        scale = tuple(float(s) for s in self.scale) or (1.0,) * len(channels)
        if len(scale) != len(channels) or not all(math.isfinite(s) and s > 0 for s in scale):
            raise ValueError(f"task {self.name!r}: scale must be {len(channels)} positive "
                             f"numbers (one per channel of {list(channels)}), got {scale}")
        object.__setattr__(self, "scale", scale)

    # -- sizes and layout -------------------------------------------------------------------

    @property
    def d_s(self) -> int:
        """Number of state channels."""
        return len(self.state_names)

    @property
    def d_a(self) -> int:
        """Number of action channels."""
        return len(self.action_names)

    @property
    def channel_names(self) -> tuple[str, ...]:
        """States then actions, the columns of :meth:`series` and of a reference."""
        return self.state_names + self.action_names

    @property
    def forward_width(self) -> int:
        """Columns of a forward row, ``2 d_s + d_a``."""
        return 2 * self.d_s + self.d_a

    @property
    def inverse_width(self) -> int:
        """Columns of an inverse row, ``2 d_s + 2 d_a``."""
        return 2 * self.d_s + 2 * self.d_a

    def forward_columns(self) -> dict[str, slice]:
        """Where ``s_t``, ``s_prev`` and ``a_prev`` sit in a forward row."""
        ds, da = self.d_s, self.d_a
        return {"s_t": slice(0, ds), "s_prev": slice(ds, 2 * ds),
                "a_prev": slice(2 * ds, 2 * ds + da)}

    def inverse_columns(self) -> dict[str, slice]:
        """Where ``s_t``, ``s_next``, ``a_prev`` and ``a_t`` sit in an inverse row."""
        ds, da = self.d_s, self.d_a
        return {"s_t": slice(0, ds), "s_next": slice(ds, 2 * ds),
                "a_prev": slice(2 * ds, 2 * ds + da), "a_t": slice(2 * ds + da, 2 * ds + 2 * da)}

    # -- episodes ---------------------------------------------------------------------------

    def episode(self, states, actions, *, index: int | None = None,
                name: str | None = None) -> StatesActions:
        """Check one episode and return it as tensors ``(T, d_s)``, ``(T, d_a)``.

        A 1-D ``states`` of length T is read as ``(T, 1)`` when ``d_s = 1`` (and a 1-D
        ``actions`` as ``(T, 1)`` when ``d_a = 1``). The dtype is kept if floating point.
        An episode needs ``T >= 3`` samples (an inverse row uses the previous and the next
        sample) and finite values.

        Parameters
        ----------
        states : Tensor, shape (T, d_s)
        actions : Tensor, shape (T, d_a)
        index, name : int and str, optional
            Where the episode sits in its sequence and what it is called, for the messages.

        Raises
        ------
        ValueError
            A wrong shape, fewer than 3 samples, or a NaN or inf; the message names the
            episode, the channel and the sample.
        """
        where = f"task {self.name!r}: {_episode_name(index, name)}"
        states, actions = torch.as_tensor(states), torch.as_tensor(actions)
        if not states.is_floating_point():
            states = states.to(torch.float64)
        if not actions.is_floating_point():
            actions = actions.to(torch.float64)
        if states.dim() == 1 and self.d_s == 1:
            states = states.unsqueeze(-1)
        if actions.dim() == 1 and self.d_a == 1:
            actions = actions.unsqueeze(-1)
        if states.dim() != 2 or states.shape[1] != self.d_s:
            raise ValueError(f"{where}: states must have shape (T, {self.d_s}) "
                             f"(channels {list(self.state_names)}), got {tuple(states.shape)}")
        if actions.dim() != 2 or actions.shape[1] != self.d_a:
            raise ValueError(f"{where}: actions must have shape (T, {self.d_a}) "
                             f"(channels {list(self.action_names)}), got "
                             f"{tuple(actions.shape)}")
        if states.shape[0] != actions.shape[0]:
            raise ValueError(f"{where} has {states.shape[0]} states but {actions.shape[0]} "
                             "actions; give one action per sample")
        if states.shape[0] < MIN_EPISODE_LENGTH:
            raise ValueError(f"{where} has {states.shape[0]} sample(s); an episode needs at "
                             f"least {MIN_EPISODE_LENGTH} (each inverse-model row uses the "
                             "previous and the next sample). Drop it or pass a longer one")
        for values, names, what in ((states, self.state_names, "states"),
                                    (actions, self.action_names, "actions")):
            bad = ~torch.isfinite(values)
            if bool(bad.any()):
                sample, column = (int(v) for v in bad.nonzero()[0])
                more = int(bad.sum()) - 1
                raise ValueError(
                    f"{where}: {what} channel {names[column]!r} (column {column}) is "
                    f"{float(values[sample, column])} at sample {sample}"
                    + (f" ({more} more non-finite value(s) in the episode)" if more else "")
                    + "; repair the reading (interpolate it) or drop the episode")
        return states, actions

    def episodes(self, episodes: Sequence, names: Sequence[str] | None = None
                 ) -> list[StatesActions]:
        """:meth:`episode` for each ``(states, actions)`` pair; a message names episode
        ``i`` by its index and ``names[i]`` (optional, one name per episode)."""
        episodes = list(episodes)
        if names is not None and len(names) != len(episodes):
            raise ValueError(f"names has {len(names)} entries for {len(episodes)} episodes; "
                             "give one name per episode")
        out = []
        for i, episode in enumerate(episodes):
            try:
                states, actions = episode
            except (TypeError, ValueError):
                raise ValueError(f"task {self.name!r}: {_episode_name(i, _at(names, i))} must "
                                 "be a pair (states, actions)") from None
            out.append(self.episode(states, actions, index=i, name=_at(names, i)))
        return out

    def forward_rows(self, episodes: Sequence) -> Tensor:
        """Forward-model rows ``[s_t, s_{t-1}, a_{t-1}]``, shape (M, 2 d_s + d_a).

        Parameters
        ----------
        episodes : sequence of (states (T_i, d_s), actions (T_i, d_a))
            Each gives ``T_i - 1`` rows, t = 1 .. T_i - 1, in order.
        """
        rows = [torch.cat([s[1:], s[:-1], a[:-1]], dim=-1) for s, a in self.episodes(episodes)]
        return _cat(rows, self.forward_width)

    def inverse_rows(self, episodes: Sequence) -> Tensor:
        """Inverse-model rows ``[s_t, s_{t+1}, a_{t-1}, a_t]``, shape (M, 2 d_s + 2 d_a).

        Parameters
        ----------
        episodes : sequence of (states (T_i, d_s), actions (T_i, d_a))
            Each gives ``T_i - 2`` rows, t = 1 .. T_i - 2, in order (the demonstrated
            ``s_{t+1}`` stands for the desired ``s*_{t+1}``).
        """
        rows = [torch.cat([s[1:-1], s[2:], a[:-2], a[1:-1]], dim=-1)
                for s, a in self.episodes(episodes)]
        return _cat(rows, self.inverse_width)

    def series(self, episodes: Sequence, scale=None) -> list[Tensor]:
        """``[states, actions] / scale`` per episode, each shape (T_i, d_s + d_a).

        Parameters
        ----------
        scale : sequence of float or Tensor, shape (d_s + d_a,), optional
            Defaults to the task's :attr:`scale`.
        """
        scale = torch.as_tensor(self.scale if scale is None else scale, dtype=torch.float64)
        if scale.shape != (self.d_s + self.d_a,):
            raise ValueError(f"task {self.name!r}: scale must have {self.d_s + self.d_a} "
                             f"entries, got shape {tuple(scale.shape)}")
        return [self.stacked(s, a) / scale for s, a in self.episodes(episodes)]

    def stacked(self, states, actions) -> Tensor:
        """One episode as ``[states, actions]`` in physical units, shape (T, d_s + d_a)."""
        states, actions = self.episode(states, actions)
        return torch.cat([states, actions], dim=-1)

    # -- checkpoints ------------------------------------------------------------------------

    def spec(self) -> dict:
        """Plain values (for checkpoints, ``weights_only`` loading)."""
        return {"name": self.name, "state_names": list(self.state_names),
                "action_names": list(self.action_names),
                "state_units": list(self.state_units),
                "action_units": list(self.action_units), "scale": list(self.scale)}

    @classmethod
    def from_spec(cls, spec: dict) -> Task:
        """Inverse of :meth:`spec`."""
        return cls(str(spec.get("name", "")), tuple(spec["state_names"]),
                   tuple(spec["action_names"]), tuple(spec.get("state_units", ())),
                   tuple(spec.get("action_units", ())), tuple(spec.get("scale", ())))

    @classmethod
    def generic(cls, d_s: int, d_a: int, name: str = "task") -> Task:
        """A task with channels ``s0..`` and ``a0..`` (unit scales)."""
        if int(d_s) < 1 or int(d_a) < 1:
            raise ValueError(f"a task needs d_s >= 1 and d_a >= 1, got d_s={d_s}, d_a={d_a}")
        return cls(name, tuple(f"s{i}" for i in range(int(d_s))),
                   tuple(f"a{i}" for i in range(int(d_a))))


def _episode_name(index: int | None, name: str | None) -> str:
    """``"episode 3 ('Angle d6')"``, as the messages name an episode."""
    text = "an episode" if index is None else f"episode {index}"
    return text + (f" ({name!r})" if name is not None else "")


def _at(names: Sequence[str] | None, i: int) -> str | None:
    return None if names is None else str(names[i])


def check_heldout_split(episodes: Sequence, train_indices: Sequence[int],
                        heldout_indices: Sequence[int], names: Sequence[str] | None = None
                        ) -> None:
    """Check that no held-out episode is also a training one, by index or as a copy.

    A copy (the same states and actions under another index: a file listed twice, a
    recording copied into the folder twice) would let the models see the demonstration
    they are scored on.

    Parameters
    ----------
    episodes : sequence of (states, actions)
    train_indices, heldout_indices : sequence of int
    names : sequence of str, optional
        One name per episode, for the message.

    Raises
    ------
    ValueError
        Naming the held-out episode and its training twin.
    """
    def label(i: int) -> str:
        return _episode_name(i, _at(names, i))

    train = [int(i) for i in train_indices]
    both = sorted(set(train) & {int(i) for i in heldout_indices})
    if both:
        raise ValueError(f"{label(both[0])} is both held out and in the training set; a "
                         "held-out episode must never be trained on")

    def key(i: int) -> bytes:
        s, a = (torch.as_tensor(x).detach().cpu().contiguous() for x in episodes[i])
        return repr((tuple(s.shape), tuple(a.shape))).encode() + s.numpy().tobytes() \
            + a.numpy().tobytes()

    seen: dict[bytes, int] = {}
    for i in train:
        seen.setdefault(key(i), i)
    for i in heldout_indices:
        twin = seen.get(key(int(i)))
        if twin is not None:
            raise ValueError(f"held-out {label(int(i))} is a copy of training {label(twin)} "
                             "(the same states and actions); a held-out episode must never "
                             "be trained on. Give each demonstration once")


def _cat(rows: list[Tensor], width: int) -> Tensor:
    if not rows:
        return torch.empty(0, width, dtype=torch.float64)
    return torch.cat(rows, dim=0)
