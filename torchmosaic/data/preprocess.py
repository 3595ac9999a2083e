"""The paper's data analysis (sec. 4.2): raw channels -> synchronised 100 Hz turning segments.

For each recording:

1. **Check** every channel: no NaN/inf, strictly increasing time stamps.
2. **Synchronise** (sec. 4.2.3): find the 3 tap pulses in each channel (F/T force z, the
   hand's height in the motion capture, the largest tactile patch deviation) and put the
   last one at t = 0.
3. **Derive** the task variables per channel: the cap angle as the accumulated (unwrapped)
   rotation about the bottle axis from the rotation matrices (sec. 4.2.1); the torque about
   z, zeroed on the rest before the taps (sec. 4.2.2); the grip force as the sum over the
   used patches of (pressure - rest pressure) x patch area (sec. 4.2.3).
4. **Resample** each to 100 Hz and low-pass filter it with a zero-phase Butterworth filter
   (``scipy.signal.filtfilt``), after a linear resampling to a uniform grid at the
   channel's own rate (which also serves as the anti-alias filter for the 1 kHz F/T data).
5. **Trim** the turning cycles by the contact (grip) force with hysteresis: a cycle is a
   run where the grip exceeds ``contact_off`` that reaches ``contact_on`` and lasts at least
   ``min_contact`` seconds. Keep the first ``n_cycles`` (the paper keeps 4).
6. **Label** each segment as the paper does: ``b1c3_1`` is cycle 1 of b1c3; the repetition
   is kept separately. Phase I is cycle 1, phase II the later cycles.

The paper segments the cycles by hand (footnote 5); the contact rule is the automatic
equivalent of its "only the sequence with non-zero contact force will be kept".
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from torchmosaic.progress import progress as _progress
from torchmosaic.task import Task

from .recording import (
    _GRIP_HINT,
    FT_COLUMNS,
    MOCAP_COLUMNS,
    PHYSICAL_RANGES,
    UNIT_HINTS,
    Recording,
    RecordingError,
    _check_on_error,
    check_meta,
    handle_errors,
)

__all__ = ["Segment", "DemoSet", "AlignedRecording", "preprocess", "BOTTLE", "DEFAULT_FEATURE_SCALE",
           "detect_pulses"]

#: Feature scaling of :meth:`DemoSet.series` (divides [angle rad, torque N·m, grip N]).
#: Torque is "the essential variable" (sec. 4.1.2) and the one the strategies differ in, so
#: it stays in N·m. The grip force follows the torque through the slip limit
#: ``F ~ (1 + margin) tau / (mu r)``: it repeats the friction information and adds the cap
#: size (a c1 cap needs 3x the grip of a c4 cap for the same torque). Dividing it by 500 N
#: (about twice the largest demonstrated grip, b4 on c3) keeps the cap size the weaker
#: effect, as the paper found ("the size of the cap turns out to be playing a less important
#: role", sec. 4.3.1; checked in tests/data/test_data.py). The angle (~1.8 rad per stroke) is
#: divided by 2 pi, so it orders the alignment without dominating it.
#: The bottle task's channels: state the cap angle, actions the torque and the grip force.
BOTTLE = Task("bottle", ("angle",), ("torque", "grip"), ("rad",), ("N·m", "N"),
              (2.0 * math.pi, 1.0, 500.0))
DEFAULT_FEATURE_SCALE = BOTTLE.scale  # (2 pi, 1, 500)


@dataclass
class Segment:
    """One turning cycle at 100 Hz.

    Attributes
    ----------
    label : str
        ``"<setup>_<cycle>"``, e.g. ``"b1c3_1"``.
    setup, bottle, cap : str
    repetition, cycle, phase : int
        Repetition 1..3, cycle 1.., phase 1 for cycle 1 else 2.
    t : Tensor, shape (T,)
        Time (s) since the last synchronisation tap.
    angle : Tensor, shape (T,)
        Cap displacement since the start of this cycle (rad, + opening).
    torque : Tensor, shape (T,)
        Torque on the cap about the bottle axis (N·m, + opening).
    grip : Tensor, shape (T,)
        Grip force (N).
    angle_offset : float
        Accumulated cap angle at the start of the cycle (rad).
    source : str
        The recording it comes from.
    """

    label: str
    setup: str
    bottle: str
    cap: str
    repetition: int
    cycle: int
    phase: int
    t: torch.Tensor
    angle: torch.Tensor
    torque: torch.Tensor
    grip: torch.Tensor
    angle_offset: float = 0.0
    source: str = ""

    def __len__(self) -> int:
        return int(self.t.numel())

    def stacked(self) -> torch.Tensor:
        """``[angle, torque, grip]`` in physical units, shape (T, 3)."""
        return torch.stack([self.angle, self.torque, self.grip], dim=-1)

    def episode(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(states (T, 1), actions (T, 2))`` of :data:`BOTTLE`."""
        return self.angle.unsqueeze(-1), torch.stack([self.torque, self.grip], dim=-1)


@dataclass
class AlignedRecording:
    """A whole recording after synchronisation, derivation, resampling and filtering.

    Attributes
    ----------
    name, setup : str
    repetition : int
    t : ndarray, shape (T,)
        Time (s) since the last tap, at ``rate``.
    angle, torque, grip : ndarray, shape (T,)
        Accumulated cap angle (rad), torque (N·m), grip force (N).
    pulses : dict of str -> ndarray, shape (3,)
        The tap times found in each channel, on the channel's own clock.
    cycles : list of (int, int)
        Index ranges ``[start, stop)`` of all turning cycles found.
    """

    name: str
    setup: str
    repetition: int
    t: np.ndarray
    angle: np.ndarray
    torque: np.ndarray
    grip: np.ndarray
    pulses: dict
    cycles: list


class DemoSet:
    """The training segments of a set of demonstrations.

    Parameters
    ----------
    segments : list of Segment
    feature_scale : sequence of 3 floats, optional
        What :meth:`series` divides ``[angle, torque, grip]`` by (defaults to
        :data:`DEFAULT_FEATURE_SCALE`).
    aligned : list of AlignedRecording, optional
        The continuous aligned recordings the segments were cut from.

    Attributes
    ----------
    task : Task
        :data:`BOTTLE`: it builds the rows and series from the segments'
        episodes (:meth:`Segment.episode`).
    """

    task = BOTTLE

    def __init__(self, segments, feature_scale=None, aligned=None):
        self.segments: list[Segment] = list(segments)
        scale = DEFAULT_FEATURE_SCALE if feature_scale is None else feature_scale
        self.feature_scale = torch.as_tensor(scale, dtype=torch.float64).reshape(3)
        if not bool(torch.all(self.feature_scale > 0)):
            raise ValueError(f"feature_scale must be 3 positive numbers, got {scale}")
        self.aligned: list[AlignedRecording] = list(aligned or [])

    # -- container -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.segments)

    def __getitem__(self, index: int) -> Segment:
        return self.segments[index]

    def __iter__(self):
        return iter(self.segments)

    def __repr__(self) -> str:
        setups = sorted({s.setup for s in self.segments})
        return f"DemoSet({len(self)} segments, setups={setups})"

    @property
    def labels(self) -> list[str]:
        """Segment labels (``"b1c3_1"`` ...), one per segment."""
        return [s.label for s in self.segments]

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(len(self.segments)))
        if isinstance(indices, torch.Tensor):
            indices = indices.tolist()
        return [int(i) for i in indices]

    def subset(self, indices) -> DemoSet:
        """A DemoSet of the segments at ``indices`` (same feature scaling)."""
        return DemoSet([self.segments[i] for i in self._indices(indices)], self.feature_scale,
                       self.aligned)

    def select(self, repetitions=None, setups=None, phases=None) -> DemoSet:
        """The segments whose repetition, setup and phase are in the given collections."""
        def keep(s: Segment) -> bool:
            return ((repetitions is None or s.repetition in _as_set(repetitions))
                    and (setups is None or s.setup in _as_set(setups))
                    and (phases is None or s.phase in _as_set(phases)))
        return self.subset([i for i, s in enumerate(self.segments) if keep(s)])

    # -- views for the learning stages ---------------------------------------------------
    def episodes(self, indices=None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``(states (T, 1), actions (T, 2))`` per segment (:meth:`Segment.episode`)."""
        return [self.segments[i].episode() for i in self._indices(indices)]

    def series(self, indices=None) -> list[torch.Tensor]:
        """Scaled ``[angle, torque, grip] / feature_scale`` per segment, each shape (T, 3)."""
        return self.task.series(self.episodes(indices), scale=self.feature_scale)

    def groups(self) -> torch.Tensor:
        """Group ids, shape (N,): equal for the same setup and the same cycle (sec. 4.3.1)."""
        keys = sorted({(s.setup, s.cycle) for s in self.segments})
        lookup = {k: i for i, k in enumerate(keys)}
        return torch.tensor([lookup[(s.setup, s.cycle)] for s in self.segments],
                            dtype=torch.long)

    def phases(self) -> torch.Tensor:
        """Phase (1 or 2) per segment, shape (N,)."""
        return torch.tensor([s.phase for s in self.segments], dtype=torch.long)

    def forward_data(self, indices=None) -> torch.Tensor:
        """Forward-model samples ``[s_t, s_{t-1}, tau_{t-1}, F_{t-1}]``, shape (M, 4).

        Physical units; rows come from consecutive samples within each segment
        (:meth:`torchmosaic.task.Task.forward_rows`).
        """
        return self.task.forward_rows(self.episodes(indices))

    def inverse_data(self, indices=None) -> torch.Tensor:
        """Inverse-model samples ``[s_t, s_{t+1}, tau_{t-1}, F_{t-1}, tau_t, F_t]``, (M, 6).

        Physical units; rows come from consecutive samples within each segment
        (:meth:`torchmosaic.task.Task.inverse_rows`).
        """
        return self.task.inverse_rows(self.episodes(indices))


def _as_set(values) -> set:
    if isinstance(values, (str, int)):
        return {values}
    return set(values)


# ---- checks ----------------------------------------------------------------------------

def _check_table(rec: Recording, name: str, required) -> dict:
    table = getattr(rec, name, None)
    file = f"{name}.csv"
    if table is None:
        raise RecordingError("missing channel file", folder=rec.name, file=file)
    for column in required:
        if column not in table:
            raise RecordingError("missing column", folder=rec.name, file=file, column=column)
    lengths = {len(np.asarray(v)) for v in table.values()}
    if len(lengths) != 1:
        raise RecordingError(f"columns of different lengths {sorted(lengths)}", folder=rec.name,
                             file=file)
    for column, values in table.items():
        values = np.asarray(values, dtype=np.float64)
        bad = ~np.isfinite(values)
        if bad.any():
            rows = np.flatnonzero(bad)
            runs = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1)
            where = ", ".join(f"{r[0] + 2}-{r[-1] + 2}" if len(r) > 1 else f"{r[0] + 2}"
                              for r in runs[:5])
            raise RecordingError(
                f"{bad.sum()} NaN/inf value(s) in {len(runs)} run(s), at line(s) {where}"
                f"{' ...' if len(runs) > 5 else ''}; drop the rows of lost samples instead "
                "(gaps in time are interpolated)", folder=rec.name, file=file, column=column)
    time = np.asarray(table["time"], dtype=np.float64)
    if time.size < 10:
        raise RecordingError(f"only {time.size} samples", folder=rec.name, file=file,
                             column="time")
    steps = np.diff(time)
    if (steps <= 0).any():
        k = int(np.flatnonzero(steps <= 0)[0])
        raise RecordingError(
            f"time stamps go backwards or repeat at line {k + 3} ({float(time[k])!r} -> "
            f"{float(time[k + 1])!r}); time must increase strictly", folder=rec.name, file=file,
            column="time")
    return {k: np.asarray(v, dtype=np.float64) for k, v in table.items()}


# ---- synchronisation -------------------------------------------------------------------

def detect_pulses(time, signal, *, rest=0.3, k_sigma=8.0, max_width=0.35, n=3):
    """Tap pulses of a channel: short excursions from the rest level before the first contact.

    The rest level and noise come from the first ``rest`` seconds (the person keeps still
    before tapping). Excursions beyond ``k_sigma`` robust standard deviations shorter than
    ``max_width`` seconds count as pulses, up to the first longer one (the grasp). Pulses
    below 30 % of the largest are ignored.

    Parameters
    ----------
    time, signal : ndarray, shape (N,)

    Returns
    -------
    ndarray, shape (k,)
        Peak times (on the channel's clock, refined by a parabola through 3 samples) of the
        last ``n`` pulses found (fewer when fewer exist).
    """
    time = np.asarray(time, dtype=np.float64)
    signal = np.asarray(signal, dtype=np.float64)
    quiet = time < time[0] + rest
    if quiet.sum() < 3:
        quiet = np.arange(time.size) < 3
    base = np.median(signal[quiet])
    scale = max(float(np.max(np.abs(signal - base))), 1e-300)
    # robust noise level; a quantised sensor at rest may have no spread at all
    sigma = 1.4826 * float(np.median(np.abs(signal[quiet] - base)))
    sigma = sigma or float(np.std(signal[quiet])) or 1e-3 * scale
    deviation = np.abs(signal - base)
    above = deviation > k_sigma * sigma
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    peaks, heights = [], []
    for a, b in zip(starts, stops):
        if time[b - 1] - time[a] > max_width:
            break  # the first long excursion: manipulation has started
        k = a + int(np.argmax(deviation[a:b]))
        peaks.append(_refine_peak(time, deviation, k))
        heights.append(deviation[k])
    if not peaks:
        return np.empty(0)
    heights = np.asarray(heights)
    peaks = np.asarray(peaks)[heights >= 0.3 * heights.max()]
    return peaks[-n:]


def _refine_peak(time, y, k) -> float:
    if k == 0 or k == y.size - 1:
        return float(time[k])
    t0, t1, t2 = time[k - 1], time[k], time[k + 1]
    y0, y1, y2 = y[k - 1], y[k], y[k + 1]
    # parabola through the three samples (non-uniform spacing)
    d0, d2 = t0 - t1, t2 - t1
    denom = d0 * d2 * (d0 - d2)
    if denom == 0:
        return float(t1)
    a = (d2 * (y0 - y1) - d0 * (y2 - y1)) / denom
    b = (d0 * d0 * (y2 - y1) - d2 * d2 * (y0 - y1)) / denom
    if a >= 0:
        return float(t1)
    offset = -b / (2 * a)
    return float(t1 + np.clip(offset, d0, d2))


# ---- channel derivations ---------------------------------------------------------------

def _cap_angle(mocap: dict, rest_mask: np.ndarray) -> np.ndarray:
    """Accumulated rotation (rad) of the cap about the bottle axis, per mocap frame."""
    from scipy.spatial.transform import Rotation  # here: scipy's import costs every start-up

    mats = np.stack([mocap[f"r{i}{j}"] for i in range(3) for j in range(3)], -1).reshape(-1, 3, 3)
    rot = Rotation.from_matrix(mats)
    rel = rot[0].inv() * rot  # relative to the first frame
    rotvec = rel.as_rotvec()
    size = np.linalg.norm(rotvec, axis=1)
    moving = (size > 0.2) & (size < 2.8)
    if moving.sum() >= 3:
        # the bottle axis (in the cap's first-frame coordinates): the dominant rotation axis
        unit = rotvec[moving] / size[moving, None]
        _, _, vt = np.linalg.svd(unit, full_matrices=False)
        axis = vt[0]
    else:
        axis = np.array([0.0, 0.0, 1.0])
    quat = rel.as_quat()  # (x, y, z, w)
    twist = 2.0 * np.arctan2(quat[:, :3] @ axis, quat[:, 3])
    twist = np.unwrap(np.mod(twist + np.pi, 2 * np.pi) - np.pi)
    if twist[-1] - twist[0] < 0:  # + is the net (opening) direction
        twist = -twist
    return twist - np.median(twist[rest_mask])


def _lowpass_resample(time, values, grid, cutoff_hz):
    """Resample an irregular channel to ``grid`` with a zero-phase low-pass filter."""
    from scipy.signal import butter, filtfilt  # here: scipy.signal's import takes about 1 s

    dt = float(np.median(np.diff(time)))
    uniform = np.arange(time[0], time[-1], dt)
    x = np.interp(uniform, time, values)
    nyquist = 0.5 / dt
    if cutoff_hz < nyquist * 0.99 and x.size > 15:
        b, a = butter(2, cutoff_hz / nyquist)
        x = filtfilt(b, a, x, padlen=min(3 * max(len(a), len(b)), x.size - 1))
    return np.interp(grid, uniform, x)


def _range_errors(rec: Recording, signals: dict) -> list[RecordingError]:
    """A RecordingError for each channel with readings outside :data:`PHYSICAL_RANGES`.

    Parameters
    ----------
    signals : dict of (file, column) -> ndarray
        The raw readings (``("tactile.csv", "grip")``: the total grip force in N).
    """
    errors = []
    for (file, column), values in signals.items():
        low, high, unit, what = PHYSICAL_RANGES[(file, column)]
        values = np.asarray(values, dtype=np.float64)
        outside = (values < low) | (values > high)
        if not outside.any():
            continue
        worst = float(values[np.argmax(np.abs(values))])
        hint = _GRIP_HINT if column == "grip" else UNIT_HINTS.get(unit, "a unit error?")
        errors.append(RecordingError(
            f"{int(outside.sum())} of {values.size} readings lie outside [{low:g}, {high:g}] "
            f"{unit}, {what} (largest {worst:.4g} {unit}); likely cause: {hint} Fix the "
            "units, or pass accept_out_of_range=True to use the data anyway",
            folder=rec.name, file=file, column=column,
            fix="fix the units, or accept_out_of_range=True to use the data anyway"))
    return errors


def _align(rec: Recording, rate: float, cutoff_hz: float, rest: float,
           accept_out_of_range: bool = False) -> AlignedRecording:
    if not isinstance(rec, Recording):
        raise RecordingError(f"expected a Recording, got {type(rec).__name__}")
    check_meta(rec.meta, folder=rec.name)
    used = list(rec.meta["used_patches"])
    ft = _check_table(rec, "ft", FT_COLUMNS)
    mocap = _check_table(rec, "mocap", MOCAP_COLUMNS)
    tactile = _check_table(rec, "tactile", ["time"] + used)
    area = rec.meta["patch_area"]
    areas = np.array([area[p] if isinstance(area, dict) else area for p in used], dtype=float)

    # tap pulses in each channel -> t = 0 at the last one
    patches = np.stack([tactile[c] for c in tactile if c != "time"], -1)
    t_rest = tactile["time"] < tactile["time"][0] + rest
    patch_rest = np.median(patches[t_rest] if t_rest.sum() >= 3 else patches[:3], axis=0)
    tap_signal = np.max(patches - patch_rest, axis=1)
    sources = {
        ("ft.csv", "force_z"): (ft["time"], ft["force_z"]),
        ("mocap.csv", "hand_z"): (mocap["time"], mocap["hand_z"]),
        ("tactile.csv", "max patch pressure"): (tactile["time"], tap_signal),
    }
    pulses = {}
    for (file, column), (time, signal) in sources.items():
        found = detect_pulses(time, signal, rest=rest)
        if found.size < 3:
            raise RecordingError(
                f"found {found.size} synchronisation tap pulse(s) before the first contact, "
                "need 3; the recording must start with the hand still, then 3 taps on the "
                "cap, then the grasp", folder=rec.name, file=file, column=column)
        pulses[file] = found
    zero = {f: p[-1] for f, p in pulses.items()}

    # task variables on each channel's own samples (t relative to its last pulse)
    t_ft = ft["time"] - zero["ft.csv"]
    rest_ft = ft["time"] < ft["time"][0] + rest
    torque = ft["torque_z"] - np.median(ft["torque_z"][rest_ft])
    t_mc = mocap["time"] - zero["mocap.csv"]
    angle = _cap_angle(mocap, mocap["time"] < mocap["time"][0] + rest)
    t_tk = tactile["time"] - zero["tactile.csv"]
    used_idx = [list(c for c in tactile if c != "time").index(p) for p in used]
    pressure = patches[:, used_idx] - patch_rest[used_idx]  # kPa above rest
    grip = (pressure * 1000.0) @ areas  # N

    out_of_range = _range_errors(rec, {
        ("ft.csv", "torque_z"): ft["torque_z"], ("ft.csv", "force_z"): ft["force_z"],
        ("mocap.csv", "hand_x"): mocap["hand_x"], ("mocap.csv", "hand_y"): mocap["hand_y"],
        ("mocap.csv", "hand_z"): mocap["hand_z"], ("tactile.csv", "grip"): grip})
    if out_of_range and not accept_out_of_range:
        raise out_of_range[0]
    for error in out_of_range:
        warnings.warn(f"using out-of-range data (accept_out_of_range=True): {error}",
                      stacklevel=3)

    start = max(t_ft[0], t_mc[0], t_tk[0])
    stop = min(t_ft[-1], t_mc[-1], t_tk[-1])
    grid = np.arange(math.ceil(start * rate), math.floor(stop * rate) + 1) / rate
    return AlignedRecording(
        name=rec.name, setup=rec.meta["setup"], repetition=int(rec.meta["repetition"]),
        t=grid,
        angle=_lowpass_resample(t_mc, angle, grid, cutoff_hz),
        torque=_lowpass_resample(t_ft, torque, grid, cutoff_hz),
        grip=_lowpass_resample(t_tk, grip, grid, cutoff_hz),
        pulses=pulses, cycles=[])


def _contact_cycles(aligned: AlignedRecording, on: float, off: float, min_contact: float,
                    rate: float) -> list[tuple[int, int]]:
    grip, t = aligned.grip, aligned.t
    above = (grip > off) & (t > 0.0)
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(a, b) for a, b in zip(starts, stops)
            if (b - a) / rate >= min_contact and grip[a:b].max() > on]


def preprocess(recordings, *, rate: float = 100.0, cutoff_hz: float = 10.0, n_cycles: int = 4,
               on_error: str = "raise", contact_on: float = 3.0, contact_off: float = 1.0,
               min_contact: float = 0.3, rest: float = 0.3, feature_scale=None,
               progress: bool = False, accept_out_of_range: bool = False) -> DemoSet:
    """Turn recordings into 100 Hz training segments (paper sec. 4.2).

    Parameters
    ----------
    recordings : list of Recording
    rate : float
        Output sample rate (Hz); the paper resamples to 100 Hz.
    cutoff_hz : float
        Cut-off of the zero-phase low-pass filter (Hz), below ``rate / 2``.
    n_cycles : int
        Turning cycles kept per demonstration (the paper: the first 4).
    on_error : {"raise", "skip"}
        ``"raise"`` fails with one :class:`RecordingError` listing every bad recording;
        ``"skip"`` leaves them out with a warning naming each.
    contact_on, contact_off : float
        Grip force (N) hysteresis of the contact detection.
    min_contact : float
        Shortest contact (s) that counts as a turning cycle.
    rest : float
        Length (s) of the still period at the start of each channel, used for the rest levels.
    feature_scale : sequence of 3 floats, optional
        See :data:`DEFAULT_FEATURE_SCALE`.
    progress : bool
        Show a progress bar.
    accept_out_of_range : bool
        Use recordings with readings outside their channel's physical range
        (:data:`~torchmosaic.data.recording.PHYSICAL_RANGES`: torque in N·mm instead of
        N·m, say) with a warning, instead of failing on them.

    Returns
    -------
    DemoSet
        ``n_cycles`` segments per good recording, in input order.
    """
    _check_on_error(on_error)
    if not 0 < cutoff_hz < rate / 2:
        raise ValueError(f"cutoff_hz must be in (0, rate/2) = (0, {rate / 2}), got {cutoff_hz}")
    if n_cycles < 1:
        raise ValueError(f"n_cycles must be >= 1, got {n_cycles}")
    if not 0 < contact_off <= contact_on:
        raise ValueError(f"need 0 < contact_off <= contact_on, got {contact_off}, {contact_on}")
    recordings = list(recordings)
    segments, aligned_all, errors = [], [], []
    for rec in _progress(recordings, enabled=progress, desc="preprocess", total=len(recordings),
                         unit="demo"):
        try:
            aligned = _align(rec, rate, cutoff_hz, rest, accept_out_of_range)
            cycles = _contact_cycles(aligned, contact_on, contact_off, min_contact, rate)
            aligned.cycles = cycles
            column = "+".join(rec.meta["used_patches"])
            if not cycles:
                raise RecordingError(
                    f"no contact: the grip force never exceeds {contact_on} N for "
                    f"{min_contact} s after the taps, so there are no turning cycles",
                    folder=rec.name, file="tactile.csv", column=column)
            if len(cycles) < n_cycles:
                raise RecordingError(
                    f"found {len(cycles)} turning cycle(s), need n_cycles={n_cycles}; record "
                    "until the cap is open or lower n_cycles", folder=rec.name,
                    file="tactile.csv", column=column)
        except RecordingError as exc:
            errors.append(exc)
            continue
        aligned_all.append(aligned)
        meta = rec.meta
        for cycle, (a, b) in enumerate(cycles[:n_cycles], start=1):
            angle = aligned.angle[a:b]
            segments.append(Segment(
                label=f"{meta['setup']}_{cycle}", setup=meta["setup"], bottle=meta["bottle"],
                cap=meta["cap"], repetition=int(meta["repetition"]), cycle=cycle,
                phase=1 if cycle == 1 else 2,
                t=torch.from_numpy(aligned.t[a:b].copy()),
                # departure: s restarts at 0 each cycle (the paper's s accumulates over the
                # cycles), so every cycle's models see the same displacement range
                angle=torch.from_numpy(angle - angle[0]),
                torque=torch.from_numpy(aligned.torque[a:b].copy()),
                grip=torch.from_numpy(aligned.grip[a:b].copy()),
                angle_offset=float(angle[0]), source=rec.name))
    handle_errors(segments, errors, on_error, "preprocessing")
    return DemoSet(segments, feature_scale, aligned_all)

