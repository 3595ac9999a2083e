"""A synthetic human demonstrator: a feedback policy on the cap physics, with raw sensor streams.

The paper's recordings (sec. 4.1) are not public, so this module stands in for the person and
the three sensor rigs. It is *not* a template per cluster: a simulated hand and wrist turn the
cap of :class:`torchmosaic.data.bottle.CapFriction` under a human-like feedback policy, and no code
branches on a bottle, setup or cluster. The Table 2 membership, however, is a calibration
target: several bottle parameters (b1's seal, the kinetic torques, the seal drag) were tuned
until the clustering reproduced it, and with the sourced values it does not appear
(docs/calibration.md, benchmarks/table2_sensitivity.py). The policy:

- **Load.** The person grips with a small preload, then ramps the wrist torque until the cap
  moves (they do not know the tightness in advance, paper sec. 4).
- **Grip.** The grip force follows the load with a safety margin over the slip limit
  ``mu * F * r`` (Johansson & Westling 1984; margins of 10-40 %, IJARS 2021), so a smaller
  cap is squeezed harder, and it leads the load slightly (anticipatory grip-load coupling).
- **Turn.** Once the cap moves, a delayed velocity loop drives the wrist at a comfortable
  speed (about 1.6 rad/s, Carse et al. 2011) for one wrist stroke of about 90-110 deg.
  The wrist is a Hill-type torque source (its torque drops with shortening speed), so the
  hand "jumps" when a seal breaks, as real hands do.
- **Release and regrasp.** At the end of the stroke the person stops, unloads, releases and
  turns the wrist back, then regrasps. The cycles repeat until the thread runs out.

Trial-to-trial variability (ramp rate, margin, speed, stroke, timing, finger shares) makes
the three repetitions of a setup look like a person's, not like copies.

Sensor streams, each on its own clock with an offset and jitter (sec. 4.1.2):

- ``ft.csv``: an ATI Mini45 (SI-145-5: +/-5 N·m about z, 290 N along z; ATI Mini45 data
  sheet), at ~1 kHz. Its torque range covers b4's 3 N·m seal (a Mini40's 2 N·m would
  saturate); the reading is clipped at the range anyway. Noise and a zero offset (bias).
- ``mocap.csv``: OptiTrack at ~120 Hz (8.3 ms frames): the cap's 3x3 rotation matrix (about
  a slightly tilted bottle axis) and the hand position, with 0.2 deg / 0.1 mm noise
  (PrimeX/Vicon figures) and occasional dropped frames.
- ``tactile.csv``: two Tekscan Grip sets (front and side surfaces of the hand, 2 x 18
  patches) at ~100 Hz, 8-bit, in kPa, with per-patch bias and a small gain error. Only the
  patches of the grasp carry pressure: 2 digits on c1 up to 5 on c4 (:attr:`Cap.fingers`).

Before turning, the person taps the cap three times: pulses in the F/T force z, the hand
height and the tapping fingertip's patch, used to synchronise the channels (sec. 4.1.2).

Command line::

    python -m torchmosaic.data.synthesize out=DIR seed=N [repetitions=3] [setups=b1c3,b2c1]
"""

from __future__ import annotations

import math
import sys
import types
from dataclasses import dataclass

import numpy as np

from torchmosaic.data.bottle import CAPS, Bottle, Cap, CapFriction, load_bottle
from torchmosaic.progress import progress

from .recording import (
    DEFAULT_SETUPS,
    FORMATS,
    FT_COLUMNS,
    MOCAP_COLUMNS,
    TACTILE_COLUMNS,
    TRUTH_COLUMNS,
    Recording,
)

__all__ = ["DEFAULT_SETUPS", "Demonstrator", "DemonstratedCycle", "demonstrate", "synthesize",
           "synthesize_one", "main"]

_SIM_RATE = 500.0  # Hz, physics and policy step
_TRUTH_RATE = 100.0  # Hz, truth.csv

# Sensor constants -----------------------------------------------------------------------
# ATI Mini45, calibration SI-145-5 (ATI's Mini45 specification, quoted from memory, not
# re-checked here): Tz range 5 N·m, Fz 290 N, resolution about 1/752 N·m and 1/16 N; the
# noise is about one resolution step. A Mini40 SI-40-2 (2 N·m) would saturate on b4.
_FT_TORQUE_RANGE = 5.0
_FT_FORCE_RANGE = 290.0
_FT_TORQUE_NOISE = 1.3e-3
_FT_FORCE_NOISE = 0.06
# OptiTrack: 120 Hz frames; rotation noise ~0.2 deg, position noise ~0.1 mm [E], from the
# PrimeX22 (arXiv 2502.21189) and Vicon (Sensors 17:1591) accuracy figures.
_MOCAP_ROT_NOISE = math.radians(0.2)
_MOCAP_POS_NOISE = 1.0e-4
# Tekscan Grip: 8-bit sensels (Zvyagin 2022, Sensors 22:7290); full scale 345 kPa (50 psi)
# [E]; each of the 18 regions holds ~19 of the 349 sensels of ~0.16 cm^2, i.e. ~3 cm^2
# (the palm regions are larger); calibrated units leave a ~2 % gain error [E] (the raw
# spread is 5-32 %, Morin et al. 2000, which the paper's calibration removes).
_TACTILE_FULL_SCALE = 345.0
_TACTILE_NOISE = 0.5
_FINGER_AREA = 3.0e-4
_PALM_AREA = 8.0e-4


@dataclass(frozen=True)
class Demonstrator:
    """The person: hand, wrist and habits that do not change between trials.

    Parameters
    ----------
    hand_inertia : float
        Rotational inertia (kg·m²) of hand and forearm about the pronation axis, which the
        cap's axis is aligned with while turning. About 1e-3 from segment masses and radii of
        gyration (de Leva 1996 tables) [E].
    wrist_stiffness, wrist_damping : float
        Intrinsic stiffness (N·m/rad) and damping (N·m·s/rad) of the forearm rotation about
        its reference while turning; a few N·m/rad for a co-contracted forearm [E].
    max_speed : float
        Unloaded maximum pronation/supination speed (rad/s) of the Hill force-velocity law
        ``(1 - w/w_max) / (1 + 4 w/w_max)`` [E].
    muscle_lag : float
        Activation time constant (s) of the wrist torque (~40 ms, typical excitation-
        contraction dynamics) [E].
    reaction_delay : float
        Delay (s) of the visual/proprioceptive velocity feedback (~100 ms) [E].
    grip_rise, grip_fall : float
        Time constants (s) with which the grip force follows its command up and down; grip is
        released more slowly than it is raised after a load drop [E].
    """

    hand_inertia: float = 1.0e-3
    wrist_stiffness: float = 8.0
    wrist_damping: float = 0.12
    max_speed: float = 12.0
    muscle_lag: float = 0.04
    reaction_delay: float = 0.10
    grip_rise: float = 0.05
    grip_fall: float = 0.25


@dataclass(frozen=True)
class _TrialStyle:
    """What varies from one demonstration to the next (drawn per trial)."""

    ramp_rate: float  # N·m/s, torque ramp while the cap is stuck
    margin: float  # grip safety margin over the slip limit
    speed: float  # rad/s, comfortable turning speed
    stroke: float  # rad, wrist stroke per cycle
    preload: float  # N, grip before loading
    finger_share: np.ndarray  # (n_digits,), share of the grip on each digit
    side_share: float  # share of each digit's force on the side patches


def _hill(velocity: float, max_speed: float) -> float:
    """Hill force-velocity factor of the wrist torque (1 at rest, 0 at ``max_speed``)."""
    x = max(velocity, 0.0) / max_speed
    return max(0.0, (1.0 - x) / (1.0 + 4.0 * x))


def _hill_slope(velocity: float, max_speed: float) -> float:
    """-d(hill)/d(velocity), >= 0, for the semi-implicit integration."""
    x = max(velocity, 0.0) / max_speed
    if x >= 1.0:
        return 0.0
    return 5.0 / (max_speed * (1.0 + 4.0 * x) ** 2)


def _draw_style(rng: np.random.Generator, cap: Cap) -> _TrialStyle:
    n_digits = cap.fingers
    # Kinoshita et al. 1996: the thumb carries at least 38 % and opposes the other digits.
    thumb = rng.uniform(0.40, 0.50)
    others = rng.dirichlet(np.full(n_digits - 1, 8.0)) * (1.0 - thumb)
    return _TrialStyle(
        ramp_rate=rng.uniform(2.0, 3.2),
        margin=rng.uniform(0.15, 0.40),  # IJARS 2021: 10-40 %
        speed=rng.uniform(1.8, 2.6),  # peak; Carse 2011: 1.59 rad/s mean opening speed (young)
        stroke=math.radians(rng.uniform(95.0, 110.0)),
        preload=rng.uniform(3.0, 6.0),
        finger_share=np.concatenate([[thumb], others]),
        side_share=rng.uniform(0.25, 0.35),
    )


def _turn_cycle(
    friction: CapFriction,
    cap: Cap,
    person: Demonstrator,
    style: _TrialStyle,
    rng: np.random.Generator,
    angle: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Simulate one grasp-load-turn-release cycle at ``_SIM_RATE`` (500 Hz).

    The wrist torque is ``u * hill(w) + K (theta_ref - theta) + B (w_ref - w)``: a feedforward
    activation ``u`` (ramped while the cap is stuck, then adapted to the torque felt, with a
    reaction delay) plus the muscles' intrinsic impedance about a minimum-jerk reference of
    one wrist stroke (equilibrium-point control, Flash 1987), which needs no feedback delay.

    Returns
    -------
    cap_angle, torque, reaction, grip : ndarray, shape (T,)
        Cap angle (rad, accumulated), torque the hand applies to the cap (N·m), the thread's
        reaction torque that the F/T sensor under the cap measures (the applied torque minus
        the cap's inertia times its acceleration) and the grip force (N), from first contact
        to release.
    angle : float
        Cap angle at the end of the cycle.
    """
    dt = 1.0 / _SIM_RATE
    mu = cap.finger_friction
    radius = cap.radius
    inertia = person.hand_inertia + cap.inertia
    stiffness, damping = person.wrist_stiffness, person.wrist_damping
    delay = int(round(person.reaction_delay * _SIM_RATE))
    # per-cycle variation on top of the trial's style
    peak_speed = style.speed * rng.uniform(0.92, 1.08)
    stroke = style.stroke * rng.uniform(0.97, 1.03)
    ramp = style.ramp_rate * rng.uniform(0.9, 1.1)
    margin = style.margin * rng.uniform(0.9, 1.1)

    n_max = int(12.0 * _SIM_RATE)
    cap_angles = [0.0] * n_max
    torques = [0.0] * n_max
    reactions = [0.0] * n_max
    grips = [0.0] * n_max
    velocities = [0.0] * (n_max + delay + 1)

    start = angle
    velocity = 0.0
    feedforward = 0.0  # commanded activation (N·m at zero speed)
    activation = 0.0
    grip = 0.0
    stage, stage_time = "grasp", 0.0
    transmitted = 0.0
    ref_start = ref_angle = ref_velocity = 0.0
    ref_duration = 1.0
    perceived = False
    i = 0
    for i in range(n_max):
        stage_time += dt
        seen_velocity = velocities[i]  # what the person perceives: `delay` steps old
        felt = torques[i - delay] if i >= delay else 0.0
        # ---- policy ------------------------------------------------------------------
        if stage == "grasp":  # close the hand on the cap to a light preload
            if stage_time > 0.12:
                stage, stage_time = "load", 0.0
        elif stage == "load":  # ramp the torque until the cap is felt to move
            feedforward += ramp * dt
            if not friction.stuck or friction.is_open(angle):
                # the cap gives: the planned stroke starts (the muscles' impedance acts at
                # once; the feedforward only adapts once the motion is perceived)
                stage, stage_time = "turn", 0.0
                ref_start = angle
                distance = max(start + stroke - angle, 0.05)
                ref_duration = 1.875 * distance / peak_speed  # min-jerk peak speed
                perceived = False
        elif stage == "turn":  # follow the stroke; the feedforward learns the friction
            perceived = perceived or seen_velocity > 0.2
            if perceived:
                target = abs(felt) / max(_hill(velocity, person.max_speed), 0.2)
                feedforward += (target - feedforward) * dt / 0.08
            if stage_time >= ref_duration:
                stage, stage_time = "unload", 0.0
        elif stage == "unload":  # stop pushing, relax the wrist, then let go
            feedforward = max(feedforward - 12.0 * dt, 0.0)
            ref_angle = max(ref_angle, angle)
            if feedforward <= 0.0 and stage_time > 0.08:
                stage, stage_time = "release", 0.0
        if stage == "turn":
            s = min(stage_time / ref_duration, 1.0)
            distance = max(start + stroke - ref_start, 0.05)
            ref_angle = ref_start + distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
            ref_velocity = distance * (30 * s**2 - 60 * s**3 + 30 * s**4) / ref_duration
        elif stage == "unload":
            ref_velocity = 0.0
        # anticipatory grip: the load the person expects a short time ahead
        if stage == "grasp":
            grip_command = style.preload
        elif stage == "release":
            grip_command = 0.0
        else:
            expected = max(abs(felt), abs(transmitted))
            if stage == "load":  # stuck: the torque is the wrist's, known a little ahead
                expected = max(expected, feedforward + ramp * 0.05)
            grip_command = style.preload + (1.0 + margin) * expected / (mu * radius)
        tau = person.grip_rise if grip_command > grip else person.grip_fall
        if stage == "release":
            tau = 0.04
        grip += (grip_command - grip) * dt / tau
        # ---- wrist and cap (semi-implicit in the velocity terms) ----------------------
        activation += (feedforward - activation) * dt / person.muscle_lag
        hill = _hill(velocity, person.max_speed)
        wrist = activation * hill
        slope = activation * _hill_slope(velocity, person.max_speed)
        if stage in ("turn", "unload"):
            wrist += stiffness * (ref_angle - angle) + damping * (ref_velocity - velocity)
            slope += damping
        else:
            wrist -= damping * velocity
            slope += damping
        if velocity == 0.0 and wrist < 0.0:
            wrist = 0.0  # a person relaxes at the end of a stroke; they do not tighten it back
        slip = mu * grip * radius
        if abs(wrist) > slip and velocity == 0.0:
            # the fingers slip before the cap breaks: the cap only sees mu*F*r
            wrist = math.copysign(slip, wrist)
        effective = inertia + dt * slope
        new_angle, new_velocity = friction.step(wrist, angle, velocity, effective, dt)
        acceleration = (new_velocity - velocity) / dt
        # torque through the sensor (cap side): the hand's torque minus what accelerates it
        transmitted = wrist - slope * (new_velocity - velocity) - person.hand_inertia * acceleration
        angle, velocity = new_angle, new_velocity
        velocities[i + delay + 1] = velocity
        cap_angles[i] = angle
        torques[i] = transmitted
        reactions[i] = transmitted - cap.inertia * acceleration  # thread torque (F/T reads it)
        grips[i] = grip
        if stage == "release" and grip < 0.05:
            break
    n = i + 1
    return (np.array(cap_angles[:n]), np.array(torques[:n]), np.array(reactions[:n]),
            np.array(grips[:n]), angle)


@dataclass
class DemonstratedCycle:
    """One turning cycle of :func:`demonstrate` at the simulation rate (500 Hz).

    Attributes
    ----------
    angle : ndarray, shape (T,)
        Cap angle since the start of this cycle (rad).
    torque : ndarray, shape (T,)
        Thread torque the F/T sensor under the bottle reads (N·m).
    grip : ndarray, shape (T,)
        Grip force (N).
    start : float
        Time (s) of first contact since the demonstration began (reach and release of
        the earlier cycles included).
    """

    angle: np.ndarray
    torque: np.ndarray
    grip: np.ndarray
    start: float

    @property
    def duration(self) -> float:
        return len(self.angle) / _SIM_RATE


def demonstrate(bottle, cap: Cap, rng: np.random.Generator, *,
                person: Demonstrator | None = None, max_cycles: int = 12
                ) -> tuple[list[DemonstratedCycle], bool]:
    """The demonstrator opening one bottle, as physics only (no sensor streams).

    The same feedback policy and trial variability as :func:`synthesize_one`, on a given
    (possibly unseen or randomized) :class:`~torchmosaic.data.bottle.Bottle`: the reference
    strategy ("the human") the robot evaluation compares its controllers with.

    Parameters
    ----------
    bottle : Bottle
    cap : Cap
    rng : numpy.random.Generator
    person : Demonstrator, optional
    max_cycles : int
        Give up after this many cycles.

    Returns
    -------
    cycles : list of DemonstratedCycle
    opened : bool
        Whether the thread ran out within ``max_cycles``.
    """
    person = person or Demonstrator()
    style = _draw_style(rng, cap)
    friction = CapFriction(bottle)
    angle, clock = 0.0, 0.0
    cycles = []
    while not friction.is_open(angle) and len(cycles) < max_cycles:
        clock += rng.uniform(0.6, 0.8) if not cycles else rng.uniform(0.35, 0.5)
        start_angle = angle
        a, _, reaction, grip, angle = _turn_cycle(friction, cap, person, style, rng, angle)
        cycles.append(DemonstratedCycle(a - start_angle, reaction, grip, clock))
        clock += len(a) / _SIM_RATE + rng.uniform(0.05, 0.15)
    return cycles, bool(friction.is_open(angle))


def _min_jerk(n: int) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _sample_times(rng, start, stop, rate, jitter):
    """Irregular sample times on [start, stop) with relative interval jitter."""
    n = int((stop - start) * rate * 1.2) + 10
    intervals = (1.0 / rate) * np.clip(1.0 + jitter * rng.standard_normal(n), 0.3, 3.0)
    times = start + rng.uniform(0.0, 1.0 / rate) + np.cumsum(intervals)
    return times[times < stop]


def _rotation_z(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    rot = np.zeros(theta.shape + (3, 3))
    rot[..., 0, 0], rot[..., 0, 1] = c, -s
    rot[..., 1, 0], rot[..., 1, 1] = s, c
    rot[..., 2, 2] = 1.0
    return rot


def _small_rotations(vectors: np.ndarray) -> np.ndarray:
    """Rotation matrices (Rodrigues) of rotation vectors, shape (..., 3) -> (..., 3, 3)."""
    angle = np.linalg.norm(vectors, axis=-1, keepdims=True)
    axis = vectors / np.maximum(angle, 1e-300)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(vectors.shape[:-1] + (3, 3))
    a = angle[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + np.sin(a) * k + (1.0 - np.cos(a)) * (k @ k)


def synthesize_one(setup: str, repetition: int, rng: np.random.Generator,
                   person: Demonstrator | None = None, bottle: Bottle | None = None
                   ) -> Recording:
    """Simulate one demonstration of ``setup`` (e.g. ``"b2c3"``) and its sensor streams.

    ``bottle`` replaces the setup's bottle from ``conf/bottle/`` (e.g. with other friction
    values, for a sensitivity study); its name must match the setup's."""
    person = person or Demonstrator()
    bottle_name, cap_name = setup[:2], setup[2:]
    if bottle is None:
        bottle = load_bottle(bottle_name)
    elif bottle.name != bottle_name:
        raise ValueError(f"setup {setup!r} needs bottle {bottle_name!r}, got {bottle.name!r}")
    if cap_name not in CAPS:
        raise ValueError(f"setup {setup!r}: unknown cap {cap_name!r}; caps are {sorted(CAPS)}")
    cap = CAPS[cap_name]
    # the bottle is re-tightened before each demonstration (Bottle.seal_spread, the one
    # source of the spread; the robot evaluation draws its episodes from it too)
    bottle = bottle.retightened(rng)[0]
    style = _draw_style(rng, cap)
    friction = CapFriction(bottle)
    dt = 1.0 / _SIM_RATE

    # ---- the timeline on the true clock (simulation grid) --------------------------------
    rest = rng.uniform(0.6, 0.9)
    tap_gaps = rng.uniform(0.35, 0.55, size=2)
    taps = rest + np.concatenate([[0.0], np.cumsum(tap_gaps)])
    taps = np.round(taps * _SIM_RATE) / _SIM_RATE  # on the simulation grid: truth samples hit it
    angle_parts, torque_parts, reaction_parts, grip_parts, contact = [], [], [], [], []
    t_cursor = taps[-1] + rng.uniform(0.5, 0.8)  # pause after the taps, then reach
    angle = 0.0
    first = True
    while not friction.is_open(angle) and len(contact) < 12:
        reach = rng.uniform(0.6, 0.8) if first else rng.uniform(0.35, 0.5)
        t_cursor += reach
        a, tq, rq, g, angle = _turn_cycle(friction, cap, person, style, rng, angle)
        contact.append((t_cursor, t_cursor + len(a) * dt))
        angle_parts.append(a)
        torque_parts.append(tq)
        reaction_parts.append(rq)
        grip_parts.append(g)
        t_cursor += len(a) * dt + rng.uniform(0.05, 0.15)  # let go, then turn the wrist back
        first = False
    duration = t_cursor + rng.uniform(0.6, 1.0)  # lift the cap off, stop the recording
    n = int(math.ceil(duration * _SIM_RATE)) + 1
    t = np.arange(n) * dt
    cap_angle = np.zeros(n)
    torque = np.zeros(n)
    reaction = np.zeros(n)
    grip = np.zeros(n)
    hand_turn = np.zeros(n)  # wrist angle (rad), follows the cap in contact, returns after
    prev_end_angle = 0.0
    prev_end = 0
    for (t0, _t1), a, tq, rq, g in zip(contact, angle_parts, torque_parts, reaction_parts,
                                       grip_parts):
        i0 = int(round(t0 * _SIM_RATE))
        i1 = i0 + len(a)
        cap_angle[prev_end:i0] = prev_end_angle
        cap_angle[i0:i1] = a
        torque[i0:i1] = tq
        reaction[i0:i1] = rq
        grip[i0:i1] = g
        hand_turn[i0:i1] = a - a[0]
        # return stroke of the wrist, from the end of contact to the next reach
        ret = hand_turn[i1 - 1]
        n_ret = int(0.35 * _SIM_RATE)
        seg = ret * (1.0 - _min_jerk(n_ret))
        hand_turn[i1:i1 + n_ret] = seg[: max(0, min(n_ret, n - i1))]
        prev_end_angle, prev_end = a[-1], i1
    cap_angle[prev_end:] = prev_end_angle
    amplitudes = rng.uniform(6.0, 12.0, size=3)  # N, fingertip taps
    dips = rng.uniform(0.015, 0.025, size=3)  # m, hand dips for the taps

    def tap_force(times):  # N, the finger's impacts (12 ms wide)
        return sum(a * np.exp(-0.5 * ((times - tk) / 0.012) ** 2) for tk, a in zip(taps, amplitudes))

    # hand height above the cap: dips for the taps, goes down to the grasp height in contact
    in_contact = grip > 0.0
    height = np.where(in_contact, 0.045, 0.10)
    width = int(0.15 * _SIM_RATE) | 1
    height = np.convolve(np.pad(height, width // 2, mode="edge"), np.ones(width) / width,
                         mode="valid")  # smooth reach and withdrawal
    axial = np.where(in_contact, 2.0 + 0.1 * grip, 0.0)  # push down while turning (Carse 2011)

    def hand_height(times):
        dip = sum(d * np.exp(-0.5 * ((times - tk) / 0.05) ** 2) for tk, d in zip(taps, dips))
        return np.interp(times, t, height) - dip

    # ---- truth at 100 Hz, t = 0 at the last tap ------------------------------------------
    step = int(round(_SIM_RATE / _TRUTH_RATE))
    i_zero = int(round(taps[-1] * _SIM_RATE))
    idx = np.arange(i_zero % step, n, step)
    truth = {
        "time": np.round(t[idx] - taps[-1], 6),
        "angle": cap_angle[idx],
        "torque": torque[idx],
        "grip": grip[idx],
    }

    # ---- F/T sensor (~1 kHz) -------------------------------------------------------------
    ft_offset = rng.uniform(0.5, 5.0)
    ft_t = _sample_times(rng, 0.0, duration, 1000.0, 0.05)
    # the sensor sits between bottle and cap: it reads the thread's torque; with the cap's
    # small inertia this is the applied torque ("zero angular momentum", paper sec. 4.1.2)
    torque_z = np.interp(ft_t, t, reaction) + rng.normal(0, 0.01) \
        + _FT_TORQUE_NOISE * rng.standard_normal(ft_t.size)
    force_z = -(np.interp(ft_t, t, axial) + tap_force(ft_t)) + rng.normal(0, 0.3) \
        + _FT_FORCE_NOISE * rng.standard_normal(ft_t.size)
    ft = {
        "time": np.round(ft_t + ft_offset, 6),
        "torque_z": np.clip(torque_z, -_FT_TORQUE_RANGE, _FT_TORQUE_RANGE),
        "force_z": np.clip(force_z, -_FT_FORCE_RANGE, _FT_FORCE_RANGE),
    }

    # ---- motion capture (~120 Hz, dropped frames) ----------------------------------------
    mc_offset = rng.uniform(10.0, 100.0)
    mc_t = _sample_times(rng, 0.0, duration, 120.0, 0.02)
    keep = rng.random(mc_t.size) > 0.01
    for start in np.flatnonzero(rng.random(mc_t.size) < 0.004):  # short occlusions
        keep[start:start + rng.integers(2, 6)] = False
    keep[:3] = True
    mc_t = mc_t[keep]
    theta0 = rng.uniform(-math.pi, math.pi)
    tilt = _small_rotations(rng.normal(0.0, math.radians(2.0), size=3))  # bottle axis in the room
    mount = _small_rotations(rng.normal(0.0, math.radians(5.0), size=3))  # marker stick mount
    cap_rot = tilt @ _rotation_z(np.interp(mc_t, t, cap_angle) + theta0) @ mount
    cap_rot = cap_rot @ _small_rotations(_MOCAP_ROT_NOISE * rng.standard_normal((mc_t.size, 3)))
    centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.8, 0.9)])
    phi = np.interp(mc_t, t, hand_turn) + theta0
    hand = np.stack([0.03 * np.cos(phi), 0.03 * np.sin(phi), hand_height(mc_t)], -1)
    hand = centre + hand + _MOCAP_POS_NOISE * rng.standard_normal(hand.shape)
    mocap = {"time": np.round(mc_t + mc_offset, 6)}
    for i in range(3):
        for j in range(3):
            mocap[f"r{i}{j}"] = cap_rot[:, i, j]
    for k, axis in enumerate("xyz"):
        mocap[f"hand_{axis}"] = hand[:, k]

    # ---- tactile glove (~100 Hz, 2 x 18 patches, kPa) ------------------------------------
    tk_offset = rng.uniform(0.0, 3.0)
    tk_t = _sample_times(rng, 0.0, duration, 100.0, 0.08)
    digits = ["thumb", "index", "middle", "ring", "little"][: cap.fingers]
    areas = {c: (_PALM_AREA if "palm" in c else _FINGER_AREA) for c in TACTILE_COLUMNS}
    used = [f"{side}_{d}_distal" for d in digits for side in ("front", "side")]
    grip_at = np.interp(tk_t, t, grip)
    tap_at = tap_force(tk_t)
    tactile = {"time": np.round(tk_t + tk_offset, 6)}
    for column in TACTILE_COLUMNS:
        force = np.zeros(tk_t.size)
        side, region = column.split("_", 1)
        digit = region.split("_")[0]
        if column in used:
            share = style.finger_share[digits.index(digit)]
            share *= style.side_share if side == "side" else 1.0 - style.side_share
            force = force + share * grip_at
        if column == "front_index_distal":  # the tapping fingertip
            force = force + tap_at
        gain = 1.0 + rng.normal(0.0, 0.02)
        pressure = gain * force / areas[column] / 1000.0  # kPa
        pressure += rng.uniform(0.0, 2.0) + _TACTILE_NOISE * rng.standard_normal(tk_t.size)
        lsb = _TACTILE_FULL_SCALE / 255.0
        tactile[column] = np.clip(np.round(pressure / lsb), 0, 255) * lsb
    meta = {
        "format": "torchmosaic-recording",
        "version": 1,
        "setup": setup,
        "bottle": bottle_name,
        "cap": cap_name,
        "repetition": int(repetition),
        "used_patches": used,
        "patch_area": {c: areas[c] for c in TACTILE_COLUMNS},
        "units": {
            "ft.time": "s", "ft.torque_z": "N·m", "ft.force_z": "N",
            "mocap.time": "s", "mocap.r": "1", "mocap.hand": "m",
            "tactile.time": "s", "tactile.pressure": "kPa", "patch_area": "m^2",
            "truth.time": "s", "truth.angle": "rad", "truth.torque": "N·m", "truth.grip": "N",
        },
        "sensors": {
            "ft": "ATI Mini45 SI-145-5 (synthetic), torque about the bottle axis, + opening",
            "mocap": "OptiTrack (synthetic), cap rotation matrix and hand position",
            "tactile": "2 x Tekscan Grip (synthetic), front and side patches",
        },
        "synthetic": True,
        "physics": {"seal_torque": bottle.seal_torque, "kinetic_torque": bottle.kinetic_torque,
                    "restiction_torque": bottle.restiction_torque,
                    "seal_drag": bottle.seal_drag, "cap_radius": cap.radius,
                    "finger_friction": cap.finger_friction},
    }
    for name, cols in (("ft", FT_COLUMNS), ("mocap", MOCAP_COLUMNS),
                       ("tactile", ("time",) + TACTILE_COLUMNS), ("truth", TRUTH_COLUMNS)):
        table = {"ft": ft, "mocap": mocap, "tactile": tactile, "truth": truth}[name]
        assert tuple(table) == tuple(cols), (name, tuple(table))
    return Recording(meta=meta, ft=ft, mocap=mocap, tactile=tactile, truth=truth)


def synthesize(setups=DEFAULT_SETUPS, *, repetitions: int = 3, seed: int = 0,
               progress: bool = False, person: Demonstrator | None = None,
               bottles: dict[str, Bottle] | None = None) -> list[Recording]:
    """Simulate ``repetitions`` demonstrations of each setup.

    Parameters
    ----------
    setups : sequence of str
        Setup names ``"b<bottle>c<cap>"``, e.g. the paper's :data:`DEFAULT_SETUPS`.
    repetitions : int
        Demonstrations per setup (3 in the paper).
    seed : int
        Seed of the whole data set; the same seed gives the same recordings.
    progress : bool
        Show a progress bar.
    person : Demonstrator, optional
        The simulated person (defaults to :class:`Demonstrator`).
    bottles : dict name -> Bottle, optional
        Bottles that replace those of ``conf/bottle/`` (``{"b4": load_bottle("b4",
        kinetic_torque=0.8)}``); the random draws stay the same, so a change to one
        bottle leaves the other setups' recordings identical.

    Returns
    -------
    list of Recording
        In setup order, repetitions 1..``repetitions`` within each setup.
    """
    if isinstance(setups, str):
        setups = (setups,)
    if repetitions < 1:
        raise ValueError(f"repetitions must be >= 1, got {repetitions}")
    jobs = [(s, r) for s in setups for r in range(1, repetitions + 1)]
    streams = np.random.SeedSequence(seed).spawn(len(jobs))
    out = []
    for (setup, rep), stream in _progress(zip(jobs, streams), progress, len(jobs)):
        bottle = None if bottles is None else bottles.get(setup[:2])
        out.append(synthesize_one(setup, rep, np.random.default_rng(stream), person, bottle))
    return out


def _progress(iterable, enabled, total):
    return progress(iterable, enabled=enabled, desc="synthesize", total=total, unit="demo")


def main(argv: list[str] | None = None) -> int:
    """``python -m torchmosaic.data.synthesize out=DIR seed=N [repetitions=R] [setups=a,b]
    [format=csv|rosbag] [bag_version=ros2|ros2-mcap|ros1]``."""
    from .recording import RecordingError, write_dataset

    argv = sys.argv[1:] if argv is None else argv
    options = {"out": None, "seed": "0", "repetitions": "3", "setups": ",".join(DEFAULT_SETUPS),
               "format": "csv", "bag_version": "ros2"}
    for arg in argv:
        key, sep, value = arg.partition("=")
        key = key.lstrip("-")
        if not sep or key not in options:
            print(f"synthesize: bad argument {arg!r}; usage: python -m torchmosaic.data.synthesize "
                  "out=DIR seed=N [repetitions=3] [setups=b1c3,b2c1,...] [format=csv|rosbag] "
                  "[bag_version=ros2|ros2-mcap|ros1]", file=sys.stderr)
            return 2
        options[key] = value
    if not options["out"]:
        print("synthesize: out=DIR is required", file=sys.stderr)
        return 2
    if options["format"] not in FORMATS:
        print(f"synthesize: format must be one of {', '.join(FORMATS)}, got "
              f"{options['format']!r}",
              file=sys.stderr)
        return 2
    try:
        seed, reps = int(options["seed"]), int(options["repetitions"])
    except ValueError:
        print("synthesize: seed and repetitions must be integers", file=sys.stderr)
        return 2
    setups = tuple(s for s in options["setups"].split(",") if s)
    recordings = synthesize(setups, repetitions=reps, seed=seed, progress=True)
    try:
        if options["format"] == "rosbag":
            from .rosbag import write_bag_dataset

            folders = write_bag_dataset(recordings, options["out"],
                                        version=options["bag_version"], progress=True)
        else:
            folders = write_dataset(recordings, options["out"], progress=True)
    except RecordingError as error:
        print(f"synthesize: {error}", file=sys.stderr)
        return 2
    print(f"wrote {len(folders)} demonstrations to {options['out']}")
    return 0


class _CallableModule(types.ModuleType):
    """This module, callable as :func:`synthesize`.

    Importing ``torchmosaic.data.synthesize`` binds the name ``synthesize`` of the
    ``torchmosaic.data`` package to this module, over the function the package exports
    lazily; calling the module keeps ``from torchmosaic.data import synthesize`` working
    whichever of the two it finds.
    """

    def __call__(self, *args, **kwargs):
        return synthesize(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule

if __name__ == "__main__":
    raise SystemExit(main())
