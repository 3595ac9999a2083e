"""What the robot evaluation measures beyond success: the strategy, against the human's.

Plain numpy/torch functions on :class:`~torchmosaic.robot.controller.EpisodeResult` turns
and on the demonstrator's cycles (:func:`torchmosaic.data.synthesize.demonstrate`):

- :func:`tracking`: how well the arm put the commanded torque and grip on the cap (RMS of
  command minus sensed, over the RMS of the command, pooled over every turning step);
- :func:`grip_statistics`: peak and mean grip and the grip impulse (N·s) per cycle;
- :func:`profile_distance`: the pipeline's own distance (the clustering's soft-DTW
  divergence on the same scaled ``[angle, torque, grip]`` series) between the robot's
  per-cycle profiles and the human's on the same bottle;
- :func:`out_of_data_share`: the share of control steps whose forward-model inputs the
  single GMM (all training data) finds less likely than 99.9 % of its training samples;
- :func:`module_agreement`: per cycle, whether the module with the highest mean
  responsibility is the cluster of the human's segment of the same cycle and phase.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from torchmosaic.tasks.bottle.reference import joint_log_likelihood

__all__ = ["turn_profile", "human_profile", "tracking", "grip_statistics",
           "profile_distance", "out_of_data_share",
           "module_agreement"]


def turn_profile(turn: dict) -> np.ndarray:
    """A robot turning phase as the demonstrations record it, shape (T, 3).

    Columns ``[angle (rad, wrist encoder), torque (N·m, bottle F/T), grip (N, fingertips)]``,
    the sensed values at the control rate.
    """
    return np.stack([np.asarray(turn["s"], dtype=float),
                     np.asarray(turn["torque_measured"], dtype=float),
                     np.asarray(turn["grip_measured"], dtype=float)], axis=1)


def human_profile(cycle, rate: float = 100.0, sim_rate: float = 500.0) -> np.ndarray:
    """A demonstrated cycle averaged down to ``rate`` (Hz), shape (T, 3), like
    :func:`turn_profile`."""
    k = max(1, int(round(sim_rate / rate)))
    data = np.stack([cycle.angle, cycle.torque, cycle.grip], axis=1)
    n = len(data) // k
    return data[: n * k].reshape(n, k, 3).mean(axis=1)


def tracking(turns: Sequence[dict]) -> dict:
    """Tracking ratios of torque and grip over all turning steps of ``turns``.

    Returns
    -------
    dict
        ``{"torque": rms(cmd - sensed) / rms(cmd), "grip": ..., "steps": n}``; None where no
        step was turned.
    """
    def ratio(cmd_key: str, meas_key: str) -> float | None:
        cmd = np.concatenate([np.asarray(t[cmd_key], float) for t in turns]) if turns else []
        if len(cmd) == 0:
            return None
        meas = np.concatenate([np.asarray(t[meas_key], float) for t in turns])
        denominator = math.sqrt(float(np.mean(cmd**2)))
        return math.sqrt(float(np.mean((cmd - meas) ** 2))) / denominator if denominator else None

    return {"torque": ratio("torque", "torque_measured"), "grip": ratio("grip", "grip_measured"),
            "steps": int(sum(len(t["s"]) for t in turns))}


def grip_statistics(profiles: Sequence[np.ndarray], dt: float) -> dict:
    """Peak and mean grip (N), grip impulse per cycle (N·s) and peak torque (N·m).

    Parameters
    ----------
    profiles : list of ndarray, each shape (T, 3)
        ``[angle, torque, grip]`` per cycle (:func:`turn_profile`, :func:`human_profile`).
    dt : float
        Sample period (s).
    """
    if not profiles:
        return {"peak_grip": None, "mean_grip": None, "grip_impulse": None,
                "peak_torque": None}
    grip = np.concatenate([p[:, 2] for p in profiles])
    return {"peak_grip": float(grip.max()), "mean_grip": float(grip.mean()),
            "grip_impulse": float(np.mean([p[:, 2].sum() * dt for p in profiles])),
            "peak_torque": float(max(np.abs(p[:, 1]).max() for p in profiles))}


def profile_distance(robot: Sequence[Sequence[np.ndarray]], human: Sequence[Sequence[np.ndarray]],
                     feature_scale: Sequence[float], *, n_cycles: int = 4, gamma: float = 0.1,
                     method: str = "divergence", normalize: str | None = "path",
                     exclude_self: bool = False) -> list[float]:
    """Distance of each robot episode's cycles to the human's same cycles.

    Parameters
    ----------
    robot : list (episodes) of lists (cycles) of ndarray, shape (T, 3)
    human : list (human runs) of lists (cycles) of ndarray, shape (T, 3)
    feature_scale : 3 floats
        What ``[angle, torque, grip]`` are divided by (the data config's, as the clustering).
    n_cycles : int
        Cycles compared (the training data's first ``n_cycles``).
    gamma, method, normalize : float, str, str or None
        The distance of :func:`torchmosaic.dtw.pairwise`: pass the clustering's
        (``cluster.gamma``, ``cluster.method``, ``cluster.normalize`` of the checkpoint's
        config; the defaults are those of ``conf/cluster/default.yaml``).
    exclude_self : bool
        ``robot`` is ``human``: compare each run with the other runs only.

    Returns
    -------
    list of float
        Per robot episode: the mean over its first ``n_cycles`` cycles and over the human
        runs of the clustering's distance. NaN for an episode without cycles.
    """
    from torchmosaic.dtw import pairwise

    scale = np.asarray(feature_scale, dtype=float)
    # one matrix per cycle, over that cycle's robot and human profiles only: the distances
    # compared are those of the same cycle, and each pair's value is pairwise's own
    values: list[list[float]] = [[] for _ in robot]
    for c in range(n_cycles):
        series, owner = [], []
        for side, runs in ((0, robot), (1, human)):
            for r, cycles in enumerate(runs):
                if c < len(cycles[:n_cycles]) and len(cycles[c]) >= 2:
                    series.append(torch.as_tensor(cycles[c] / scale, dtype=torch.float64))
                    owner.append((side, r))
        if not any(side == 0 for side, _ in owner) or not any(side == 1 for side, _ in owner):
            continue
        matrix = pairwise(series, method=method, gamma=gamma, normalize=normalize).numpy()
        for i, (side_i, r_i) in enumerate(owner):
            if side_i != 0:
                continue
            for j, (side_j, r_j) in enumerate(owner):
                if side_j == 1 and not (exclude_self and r_j == r_i):
                    values[r_i].append(matrix[i, j])
    out = []
    for r in range(len(robot)):
        out.append(float(np.mean(values[r])) if values[r] else math.nan)
    return out


def out_of_data_share(single, turns: Sequence[dict], threshold: float) -> float | None:
    """Share of control steps whose forward inputs ``(s_t, s_{t-1}, a_{t-1})`` fall below
    ``threshold`` (:func:`torchmosaic.tasks.bottle.reference.log_likelihood_threshold`) under the single GMM's joint density
    (one definition, whatever the mixer's ``responsibility`` option)."""
    rows = []
    for turn in turns:
        s = np.asarray(turn["s"], float)
        if len(s) < 2:
            continue
        a = np.stack([turn["torque_measured"], turn["grip_measured"]], axis=1)[:-1]
        rows.append(np.column_stack([s[1:], s[:-1], a]))
    if not rows:
        return None
    x = torch.as_tensor(np.concatenate(rows), dtype=torch.float64)
    return float((joint_log_likelihood(single, x) < threshold).double().mean())


def module_agreement(turns: Sequence[dict], expected: dict[int, int], dt: float,
                     moved: float = 0.2) -> dict:
    """Share of turning time whose cycle's most responsible module is the expected one.

    The robot's cycles are matched to the human's by phase, not by number: phase I lasts
    up to and including the first cycle whose stroke turned the cap at least ``moved`` rad
    (the seal broke in it) and is matched with the human's cycle 1; the cycles after it
    are matched with the human's cycles 2, 3, ... A robot that never breaks the seal stays
    in phase I.

    Parameters
    ----------
    turns : list of dict
        The turns of one or more episodes in order (a turn with ``cycle`` 1 starts an
        episode), each with ``s`` and ``responsibilities``.
    expected : dict
        Human cycle number -> expected module index (0-based); cycles past the largest key
        take that key's module (phase II repeats).
    dt : float
        Control period (s).
    moved : float
        Turn (rad) that counts as the cap having moved.

    Returns
    -------
    dict
        ``{"share": agreeing time / turning time, "cycles": [[cycle, human cycle, chosen,
        expected], ...]}``.
    """
    last = max(expected) if expected else 0
    agree = total = 0.0
    rows = []
    phase_two = 0  # phase II cycles so far in this episode
    broken = False  # whether an earlier cycle of this episode broke the seal
    for turn in turns:
        if int(turn["cycle"]) == 1:
            broken, phase_two = False, 0
        if broken:
            phase_two += 1
        human_cycle = 1 + phase_two if broken else 1
        s = np.asarray(turn["s"], dtype=float)
        if not broken and s.size and s.max() >= moved:
            broken = True
        resp = np.asarray(turn["responsibilities"], dtype=float)
        if resp.ndim != 2 or resp.shape[0] == 0 or resp.shape[1] == 0:
            continue
        chosen = int(resp.mean(axis=0).argmax())
        want = expected.get(human_cycle, expected.get(last))
        duration = resp.shape[0] * dt
        total += duration
        agree += duration if chosen == want else 0.0
        rows.append([int(turn["cycle"]), human_cycle, chosen, want])
    return {"share": agree / total if total else None, "cycles": rows}
