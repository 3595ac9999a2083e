"""Held-out evaluation: teacher-forcing sequences, the online rollout and action RMSE."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchmosaic.mosaic.mixer import MosaicMixer

__all__ = ["Sequences", "rollout", "action_rmse", "sequence_rmse"]


@dataclass
class Sequences:
    """Padded teacher-forcing sequences (one per demonstration episode).

    Attributes
    ----------
    s_t, s_prev, s_next : Tensor, shape (B, T, d_s)
    a_prev, a_t : Tensor, shape (B, T, d_a)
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
    def from_episodes(cls, episodes: Sequence, dtype: torch.dtype = torch.float64
                      ) -> Sequences:
        """Build from episodes ``(states (T_i, d_s), actions (T_i, d_a))`` with T_i >= 3.

        A 1-D ``states`` is read as ``(T_i, 1)``. Row t of a sequence is sample t + 1 of
        its episode: it needs one previous and one next sample.
        """
        episodes = [(_matrix(s, dtype), _matrix(a, dtype)) for s, a in episodes]
        if not episodes:
            raise ValueError("Sequences needs at least one episode")
        dims = {(s.shape[1], a.shape[1]) for s, a in episodes}
        if len(dims) != 1:
            raise ValueError(f"every episode needs the same (d_s, d_a); got {sorted(dims)}")
        ((d_s, d_a),) = dims
        for s, a in episodes:
            if s.shape[0] != a.shape[0]:
                raise ValueError(f"an episode has {s.shape[0]} states but {a.shape[0]} actions")
        lengths = [s.shape[0] - 2 for s, _ in episodes]
        if min(lengths) < 1:
            raise ValueError("every episode needs at least 3 samples")
        b, t = len(episodes), max(lengths)
        s = torch.zeros(b, t + 2, d_s, dtype=dtype)
        a = torch.zeros(b, t + 2, d_a, dtype=dtype)
        mask = torch.zeros(b, t, dtype=torch.bool)
        for i, (states, actions) in enumerate(episodes):
            n = lengths[i] + 2
            s[i, :n] = states
            a[i, :n] = actions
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


def _matrix(x, dtype: torch.dtype) -> Tensor:
    x = torch.as_tensor(x, dtype=dtype)
    if x.dim() == 1:
        x = x.unsqueeze(-1)
    if x.dim() != 2:
        raise ValueError(f"episode arrays must have shape (T,) or (T, D), got {tuple(x.shape)}")
    return x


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
    Tensor, shape (B, T, d_a): the generated actions (zeros past each sequence's end).
    """
    out = torch.zeros_like(sequences.a_t)
    s_t, s_prev, s_next = (getattr(sequences, f).detach().numpy() for f in
                           ("s_t", "s_prev", "s_next"))
    lengths = sequences.mask.sum(1).tolist()
    for b, n in enumerate(lengths):
        mixer.reset()
        a_prev = sequences.a_prev[b, 0].detach().numpy()
        for t in range(int(n)):
            action, _ = mixer.step(s_t[b, t], s_prev[b, t], a_prev, s_next[b, t])
            a_prev = action.numpy()
            out[b, t] = action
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
        Pooled over the action channels (normalized if asked).
    per_channel : list of d_a floats
        Each action channel's RMSE in physical units (the bottle: torque N·m, grip N).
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
    """RMSE of ``actions`` (B, T, d_a) against ``sequences.a_t`` over the valid samples.

    Parameters
    ----------
    scale : Tensor, shape (d_a,), optional
        Divide each channel's error by it before pooling.
    rows : Tensor of bool, shape (B,), optional
        Only these sequences.

    Returns
    -------
    rmse : float or None
        Pooled over the channels (scaled if asked); None if no sample is selected.
    per_channel : list of d_a floats
        Each channel's RMSE in physical units (NaN if no sample is selected).
    """
    mask = sequences.mask if rows is None else sequences.mask & rows.unsqueeze(-1)
    err = (actions - sequences.a_t)[mask]                                 # (N, d_a)
    per_channel = err.pow(2).mean(0).sqrt().tolist()
    pooled = err if scale is None else err / scale
    return (float(pooled.pow(2).mean().sqrt()) if err.numel() else None), per_channel
