"""Algorithm 2 on the simulated iiwa: REACHING, TURNING, RELEASING cycles, then LIFTCAP.

One :class:`Episode` opens (or fails to open) one cap. The turning policy is a
:class:`MixerPolicy` (a :class:`~torchmosaic.mosaic.MosaicMixer`: MOSAIC, the single-module
baseline or hard switching) or the fixed :class:`RampPolicy`. At the 100 Hz control rate the
policy gives ``[torque N·m, grip N]`` on the cap.

What the controller sees is what a real rig senses (:class:`~torchmosaic.robot.scene.Sensors`):
the joint encoders, the F/T sensor under the bottle and the fingertip sensors, each with its
noise. It never reads the simulator's cap state: the cap displacement ``s`` is the wrist
joint's turn (the paper's "assuming that there is no slip"), the previous action ``a_{t-1}``
is the F/T torque and the fingertip grip as sensed (Algorithm 2 line 4; ``commanded`` is an
option), the thread running out is felt as the F/T torque vanishing while the wrist turns,
and LIFTCAP feels whether the cap comes with the hand. The ground truth
(:meth:`~torchmosaic.robot.scene.Scene.truth`) is logged beside, for evaluation only.

The commanded cap torque goes through the pytorch-kinematics Jacobian
(:class:`~torchmosaic.robot.kinematics.CapTorqueMapper`: ``tau = J^T w``, joint impedance,
gravity + Coriolis ``qfrc_bias`` to hold the arm), and between control ticks the wrist's
cap-torque controller (:class:`~torchmosaic.robot.wrist.CapTorqueController`, Algorithm 2
line 16's compensation) adds joint 7's own inertia and damping so that the cap receives the
commanded torque. A PI loop on the fingertip forces does the same for the grip.

A measured fault (a NaN reading, a non-finite action from the policy, a MuJoCo instability
warning, no contact, a timeout, too many cycles) ends the episode with a recorded reason: the
episode ran, and failed. A NaN or inf from any sensor, at the control rate or in the wrist's
physics-rate loop, is such a fault: the hand lets go (:meth:`Episode._safe_stop`) and the
reason, ``nan_reading (<sensor> read nan)``, names the sensor. An exception (in MuJoCo, the kinematics, the controller or the
policy) is not a measured fault: :meth:`Episode.run` lets it through, and
:func:`~torchmosaic.robot.episodes.run_episode` turns it into an
:class:`~torchmosaic.robot.errors.EpisodeError` that stops the evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.kinematics import ArmKinematics, CapTorqueMapper, ClampCounter
from torchmosaic.robot.wrist import CapTorqueController, WristGains

__all__ = ["MixerPolicy", "RampPolicy", "EpisodeResult", "Episode", "PHASES"]

PHASES = ("reaching", "turning", "releasing", "restoring", "lifting")
#: Grasp pose of joint 7 at the start of each turn (rad). Opening turns the wrist toward the
#: lower limit (the flange axis points down), so the start sits near the upper one.
Q7_START = 2.7
#: A turn ends once the cap has stopped and the command has fallen below this share of the
#: mean command while the cap turned: the policy has unloaded, as a person does at the end of
#: a stroke (chosen on data seed 1's b4 traces, a trained bottle).
UNLOAD_SHARE = 0.5
#: Cumulative finger-cap slip (rad) per counted slip event.
SLIP_EVENT = 0.05


class MixerPolicy:
    """A MosaicMixer as a turning policy (one ``reset()`` per turning cycle)."""

    def __init__(self, mixer) -> None:
        self.mixer = mixer
        self.n_modules = int(mixer.n_modules)

    def reset(self) -> None:
        self.mixer.reset()

    def step(self, s_t: float, s_prev: float, a_prev: np.ndarray, t: float
             ) -> tuple[np.ndarray, np.ndarray]:
        action, responsibilities = self.mixer.step(s_t, s_prev, (float(a_prev[0]),
                                                                 float(a_prev[1])))
        return np.asarray(action, dtype=float), np.asarray(responsibilities, dtype=float)

    def planned_speed(self, s_t: float) -> float:
        """The cap speed (rad/s) the last step planned: ``(s*_{t+1} - s_t) / dt``, from the
        mixer's desired next state (learned from the demonstrations' motion)."""
        desired = self.mixer.desired_state
        # through numpy: indexing the tensor costs about 1 us, a fifth of the step
        return 0.0 if desired is None else (float(desired.numpy()[0]) - s_t) / self.mixer.dt


class RampPolicy:
    """Fixed torque-ramp baseline: torque rises at ``rate`` to ``max_torque``, grip follows.

    ``grip = max(min_grip, grip_ratio * torque)``; with ``grip_ratio`` N per N·m the hand
    holds ``mu * grip * r`` above the torque for the cap it was tuned on (b2c3).
    """

    n_modules = 0

    def __init__(self, rate: float, max_torque: float, grip_ratio: float,
                 min_grip: float = 5.0) -> None:
        self.rate, self.max_torque = float(rate), float(max_torque)
        self.grip_ratio, self.min_grip = float(grip_ratio), float(min_grip)

    def reset(self) -> None:
        pass

    def step(self, s_t: float, s_prev: float, a_prev: np.ndarray, t: float
             ) -> tuple[np.ndarray, np.ndarray]:
        torque = min(self.max_torque, self.rate * t)
        return np.array([torque, max(self.min_grip, self.grip_ratio * torque)]), np.zeros(0)


@dataclass
class EpisodeResult:
    """Outcome and traces of one episode (plain values, picklable across processes).

    ``success`` is the ground truth (the cap is off its thread and came up with the hand);
    ``detected`` is what the controller concluded from its sensors. ``turns`` holds one
    entry per turning phase at the control rate: the measured displacement ``s``, the
    commanded ``torque``/``grip``, the sensed ``torque_measured``/``grip_measured`` over the
    following control period (what a demonstration records) and the ``responsibilities``.
    """

    success: bool = False
    detected: bool = False
    reason: str = ""
    cycles: int = 0
    time_to_open: float | None = None
    sim_time: float = 0.0
    peak_joint_torques: list = field(default_factory=lambda: [0.0] * 7)
    peak_grip: float = 0.0
    peak_grip_measured: float = 0.0
    peak_cap_torque: float = 0.0
    peak_cap_torque_measured: float = 0.0
    slip_events: int = 0
    total_slip: float = 0.0
    clamps: dict = field(default_factory=dict)
    cap_angle: float = 0.0
    wall_time: float = 0.0
    timings: dict = field(default_factory=dict)
    turns: list = field(default_factory=list)
    trace: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _nan_reading(sensor: str, value: float) -> str:
    """The failure reason of a non-finite sensor reading, naming the sensor."""
    return f"nan_reading ({sensor} read {value})"


def _first_non_finite(sensors) -> tuple[str, float]:
    """The first sensor of a :class:`~torchmosaic.robot.scene.Sensors` whose reading is NaN
    or inf, and that reading (joints and fingers numbered from 1)."""
    channels = [(f"joint {j + 1} encoder", v) for j, v in enumerate(sensors.q)]
    channels += [(f"joint {j + 1} velocity", v) for j, v in enumerate(sensors.qd)]
    channels += [(f"fingertip sensor {j + 1}", v) for j, v in enumerate(sensors.pad_forces)]
    channels += [("F/T torque", sensors.bottle_torque), ("F/T force", sensors.bottle_force_z)]
    channels += [(f"finger {j + 1} encoder", v) for j, v in enumerate(sensors.finger_q)]
    return next((name, float(v)) for name, v in channels if not math.isfinite(v))


class Episode:
    """One run of Algorithm 2 on a plant (a :class:`~torchmosaic.robot.scene.Scene`).

    Parameters
    ----------
    plant : Scene or an object with the same robot-side methods
        The controller uses only ``read()`` (:class:`~torchmosaic.robot.scene.Sensors`:
        encoders, F/T, fingertips), ``read_wrist()``, ``step(arm_torque, finger_force)``,
        ``pad_total()``, ``bias()``, ``instability()``, ``safe_stop()``,
        ``wrist_dynamics()``, ``time`` and
        the constants ``torque_limits``, ``joint_range`` and ``finger_range``.
    policy : MixerPolicy or RampPolicy
    cfg : RobotConfig
    cycle_angle : float
        Turning angle (rad) per cycle (the demonstrated mean).
    kinematics : ArmKinematics
        The pytorch-kinematics chain (shared between episodes of a process).
    rng : numpy.random.Generator
        Sensor noise.
    q_grasp : ndarray, shape (7,)
        The initial (grasp) pose, where each cycle starts.
    truth : callable, optional
        Returns the simulator's :class:`~torchmosaic.robot.scene.Truth` for the logs and the
        result (the true cap angle, slip, whether the cap really came off). The controller
        never reads it; without it the result has no ground truth (``success`` is then what
        the controller detected).
    fault_time : float, optional
        Inject a NaN wrist-angle reading from this simulated time on (tests the safety stop).
    record : bool
        Keep the per-tick traces.
    frame_callback : callable, optional
        Called with no argument at every control tick (video frames, the viewer).
    """

    def __init__(self, plant, policy, cfg: RobotConfig, *, cycle_angle: float,
                 kinematics: ArmKinematics, rng: np.random.Generator,
                 q_grasp: np.ndarray, truth=None, fault_time: float | None = None,
                 record: bool = True, frame_callback=None) -> None:
        self.plant, self.policy, self.cfg = plant, policy, cfg
        self.truth = truth
        self.cycle_angle = float(cycle_angle)
        self.rng = rng
        self.fault_time = fault_time
        self.record = record
        self.frame_callback = frame_callback
        self.q_grasp = np.array(q_grasp, dtype=float)
        self.mapper = CapTorqueMapper(kinematics, plant.torque_limits,
                                      stiffness=cfg.joint_stiffness, damping=cfg.joint_damping,
                                      jacobian_tolerance=cfg.jacobian_tolerance)
        self.counter: ClampCounter = self.mapper.counter
        self._limit7 = float(plant.torque_limits[6])
        self.substeps = int(round(1.0 / (cfg.control_rate_hz * cfg.physics_dt)))
        self.control_dt = self.substeps * cfg.physics_dt
        wrist = plant.wrist_dynamics()
        jac = self.mapper.jacobian(self.q_grasp)
        # joint 7 turns the hand about the cap axis by J[5, 6] (about -1: the flange points down)
        self._axis7 = float(jac[5, 6])
        self.wrist = CapTorqueController(wrist.inertia / self._axis7**2,
                                         wrist.damping / self._axis7**2, cfg.physics_dt,
                                         WristGains(rendered_inertia=cfg.rendered_inertia,
                                                    rendered_damping=cfg.rendered_damping))
        self.result = EpisodeResult()
        self._finger_force = np.zeros(2)
        self._grip_target = 0.0      # total squeeze (N) the hand is asked for
        self._opening = False        # fingers driven open (releasing)
        self._grip_integral = 0.0
        self._arm_torque = np.zeros(7)
        self._cap_command = 0.0
        self._cap_previous = 0.0
        self._planned_speed = 0.0    # rad/s, the policy's plan (rendered_damping)
        self._turning_now = False
        self._period_torque = 0.0
        self._period_grip = 0.0
        self._last_applied = 0.0
        self._trace: dict[str, list] = {k: [] for k in (
            "t", "phase", "cycle", "angle", "true_angle", "torque", "grip", "grip_measured",
            "bottle_torque", "applied_torque", "responsibilities")}
        self._timing = {"physics": 0.0, "policy": 0.0, "kinematics": 0.0}
        self._slip_acc = 0.0
        self._peak_tau = np.zeros(7)
        self._rise0 = 0.0

    # -- low level ------------------------------------------------------------------------

    def _advance(self) -> None:
        """Run the physics for one control period.

        Every physics step, the wrist controller turns the commanded cap torque (first-order
        hold between ticks) into joint 7's torque, and the PI loop on the fingertip sensors
        sets the finger forces.
        """
        import time
        start = time.perf_counter()
        plant, cfg = self.plant, self.cfg
        n = self.substeps
        max_change = 1500.0 * cfg.physics_dt   # fingers ramp gently (fast pads tunnel)
        torque_sum = grip_sum = 0.0
        limit7 = self._limit7
        # F/T and joint 7 velocity, as Python floats: numpy scalars are slow in this loop
        noise = self.rng.normal(0.0, 1.0, size=(n, 2)).tolist()
        tau = self._arm_torque.copy()
        base7 = float(tau[6])
        finger = float(self._finger_force[0])
        pads = self._period_grip
        # what stays fixed over the control period, looked up once (500 Hz loop below)
        turning, opening, compensation = self._turning_now, self._opening, cfg.compensation
        torque_noise, velocity_noise, axis7 = cfg.torque_noise, cfg.velocity_noise, self._axis7
        previous, change = self._cap_previous, self._cap_command - self._cap_previous
        planned = self._planned_speed
        grip_target, grip_integral = self._grip_target, self._grip_integral
        grip_gain = cfg.grip_integral_gain * cfg.physics_dt
        read_wrist, step, pad_total, wrist = plant.read_wrist, plant.step, plant.pad_total, \
            self.wrist
        for i in range(n):
            _, qd7, ft = read_wrist()
            if not math.isfinite(qd7):
                raise _Stop(_nan_reading("joint 7 velocity", qd7))
            if not math.isfinite(ft):
                raise _Stop(_nan_reading("F/T torque", ft))
            ft_read = ft + torque_noise * noise[i][0]
            if turning:
                command = previous + change * ((i + 1) / n)
                speed = axis7 * qd7 + velocity_noise * noise[i][1]
                applied = (wrist(command, speed, ft_read, planned) if compensation
                           else command)
                tau[6] = min(max(base7 + axis7 * (applied - command), -limit7), limit7)
                self._last_applied = applied
            if opening:
                force = -10.0
            else:
                if turning:
                    grip_integral += grip_gain * (grip_target - pads) / 2.0
                    grip_integral = min(max(grip_integral, -20.0), 20.0)
                    self._grip_integral = grip_integral
                force = grip_target / 2.0 + grip_integral
            finger += min(max(force - finger, -max_change), max_change)
            step(tau, (finger, finger))
            pads = pad_total()
            if not math.isfinite(pads):
                raise _Stop(_nan_reading("fingertip sensors (their sum)", pads))
            torque_sum += ft_read
            grip_sum += pads
        self._finger_force[:] = finger
        self._period_torque = torque_sum / n
        self._period_grip = grip_sum / n
        self._timing["physics"] += time.perf_counter() - start
        unstable = plant.instability()
        if unstable is not None:
            raise _Stop(f"mujoco_instability ({unstable})")
        if plant.time > cfg.episode_timeout:
            raise _Stop("episode_timeout")

    def _read(self):
        sensors = self.plant.read()
        if self.fault_time is not None and self.plant.time >= self.fault_time:
            sensors.q = sensors.q.copy()
            sensors.q[6] = math.nan
        values = np.concatenate([sensors.q, sensors.qd, sensors.pad_forces,
                                 [sensors.bottle_torque, sensors.bottle_force_z],
                                 sensors.finger_q])
        if not np.all(np.isfinite(values)):
            raise _Stop(_nan_reading(*_first_non_finite(sensors)))
        return sensors

    def _hold(self, sensors, q_ref: np.ndarray, k7: float = 0.0, d7: float = 0.0,
              cap_torque: float = 0.0, qd7_ref: float = 0.0) -> None:
        """Arm torques: cap torque through J^T, impedance to ``q_ref``, bias; clamped.

        The bias (MuJoCo's gravity + Coriolis ``qfrc_bias``) holds the arm up; it is not
        Algorithm 2 line 16's compensation, which :class:`CapTorqueController` adds.
        """
        import time
        start = time.perf_counter()
        extra = np.zeros(7)
        extra[6] = k7 * (q_ref[6] - sensors.q[6]) + d7 * (qd7_ref - sensors.qd[6])
        tau = self.mapper(sensors.q, sensors.qd, q_ref, cap_torque, self.plant.bias() + extra)
        self._timing["kinematics"] += time.perf_counter() - start
        self._arm_torque = tau
        self._peak_tau = np.maximum(self._peak_tau, np.abs(tau))

    def _truth(self):
        return self.truth() if self.truth is not None else None

    def _log(self, phase: str, cycle: int, angle: float, action, sensors,
             responsibilities, true_angle: float = math.nan) -> None:
        if not self.record:
            return
        tr = self._trace
        tr["t"].append(self.plant.time)
        tr["phase"].append(PHASES.index(phase))
        tr["cycle"].append(cycle)
        tr["angle"].append(angle)
        tr["true_angle"].append(true_angle)
        tr["torque"].append(float(action[0]))
        tr["grip"].append(float(action[1]))
        tr["grip_measured"].append(float(sensors.pad_forces.sum()))
        tr["bottle_torque"].append(sensors.bottle_torque)
        tr["applied_torque"].append(float(getattr(self, "_last_applied", action[0]))
                                    if phase == "turning" else float(action[0]))
        tr["responsibilities"].append([float(r) for r in responsibilities])
        if self.frame_callback is not None:
            self.frame_callback()

    # -- phases ---------------------------------------------------------------------------

    def _reaching(self, cycle: int) -> float:
        """Hold the initial pose and close the fingers until both pads touch the cap."""
        cfg = self.cfg
        self._opening = False
        self._grip_target = 12.0
        self._grip_integral = 0.0
        deadline = self.plant.time + 1.5
        while True:
            sensors = self._read()
            self._hold(sensors, self.q_grasp, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
            self._log("reaching", cycle, 0.0, (0.0, self._grip_target), sensors, [])
            if np.all(sensors.pad_forces > 2.0):
                break
            if self.plant.time > deadline:
                raise _Stop("no_contact")
            self._advance()
        # contact: settle the squeeze at the policy's minimum before turning
        self._grip_target = cfg.min_grip
        for _ in range(5):
            self._advance()
            sensors = self._read()
            self._hold(sensors, self.q_grasp, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
        return float(sensors.pad_forces.sum())

    def _measured_action(self) -> np.ndarray:
        """a_{t-1} as sensed (Algorithm 2 line 4): F/T torque and fingertip grip, noisy."""
        return np.array([self._period_torque,
                         self._period_grip + self.rng.normal(0.0, self.cfg.grip_noise)])

    def _turning(self, cycle: int, grip0: float) -> None:
        """Algorithm 2 TURNING: the policy at the control rate, the wrist loop in between."""
        import time
        cfg = self.cfg
        sensors = self._read()
        q7_start = sensors.q[6] + self.rng.normal(0.0, cfg.angle_noise)
        truth0 = self._truth()
        lower = self.plant.joint_range[6, 0] + cfg.wrist_margin
        self.policy.reset()
        self.wrist.reset()
        self._grip_integral = 0.0
        s_prev = 0.0
        self._period_torque = sensors.bottle_torque + self.rng.normal(0.0, cfg.torque_noise)
        self._period_grip = float(sensors.pad_forces.sum())
        a_prev = (self._measured_action() if cfg.previous_action == "measured"
                  else np.array([0.0, grip0]))
        t0 = self.plant.time
        wrist_prev = sensors.q[6]
        true_prev = truth0.cap_angle if truth0 is not None else 0.0
        truth = truth0
        turn = {k: [] for k in ("s", "torque", "grip", "torque_measured", "grip_measured",
                                "responsibilities")}
        free_ticks = release_ticks = turning_ticks = 0
        turning_torque = 0.0   # sum of the commands while the cap turned (speed > 0.3 rad/s)
        self._cap_previous = 0.0
        self._planned_speed = 0.0
        # a policy that plans the motion (planned_speed) gets the rendered hand's damping
        planner = (getattr(self.policy, "planned_speed", None) if cfg.rendered_damping > 0.0
                   else None)
        self._turning_now = True
        try:
            while True:
                q7_read = sensors.q[6] + self.rng.normal(0.0, cfg.angle_noise)
                s_t = q7_start - q7_read
                start = time.perf_counter()
                # an exception here is a crash, not a failure: it goes to the caller
                action, responsibilities = self.policy.step(s_t, s_prev, a_prev,
                                                            self.plant.time - t0)
                self._timing["policy"] += time.perf_counter() - start
                if not np.all(np.isfinite(action)):
                    raise _Stop("nan_action")
                torque, grip = float(action[0]), float(action[1])
                if abs(torque) > cfg.max_cap_torque:
                    self.counter.cap_torque += 1
                    torque = math.copysign(cfg.max_cap_torque, torque)
                if torque < 0.0:  # opening never tightens: no person's torque in the data did
                    self.counter.negative_torque += 1
                    torque = 0.0
                if grip > cfg.max_grip:
                    self.counter.grip += 1
                grip = min(max(grip, cfg.min_grip), cfg.max_grip)
                self.result.peak_grip = max(self.result.peak_grip, grip)
                self.result.peak_cap_torque = max(self.result.peak_cap_torque, abs(torque))
                self._grip_target = grip
                self._cap_previous = self._cap_command
                self._cap_command = torque
                if planner is not None:
                    self._planned_speed = float(planner(s_t))
                q_ref = self.q_grasp.copy()
                q_ref[6] = sensors.q[6]
                self._hold(sensors, q_ref, cap_torque=torque)
                self._log("turning", cycle, s_t, (torque, grip), sensors, responsibilities,
                          true_angle=(truth.cap_angle - truth0.cap_angle) if truth else math.nan)
                self._advance()
                s_prev = s_t
                sensors = self._read()
                measured = self._measured_action()
                a_prev = measured if cfg.previous_action == "measured" else np.array(
                    [torque, grip])
                for key, value in (("s", s_t), ("torque", torque), ("grip", grip),
                                   ("torque_measured", measured[0]),
                                   ("grip_measured", measured[1])):
                    turn[key].append(float(value))
                turn["responsibilities"].append([float(r) for r in responsibilities])
                self.result.peak_grip_measured = max(self.result.peak_grip_measured,
                                                     float(sensors.pad_forces.sum()))
                self.result.peak_cap_torque_measured = max(
                    self.result.peak_cap_torque_measured, abs(measured[0]))
                truth = self._truth()  # once per tick: the next tick's log reads it too
                if truth is not None:  # slip (evaluation only): the wrist turned, the cap did not
                    slip = abs((wrist_prev - sensors.q[6]) - (truth.cap_angle - true_prev))
                    true_prev = truth.cap_angle
                    self.result.total_slip += slip
                    self._slip_acc += slip
                    while self._slip_acc >= SLIP_EVENT:
                        self._slip_acc -= SLIP_EVENT
                        self.result.slip_events += 1
                wrist_prev = sensors.q[6]
                turned = q7_start - sensors.q[6]
                if turned >= self.cycle_angle or sensors.q[6] <= lower:
                    return
                # the thread has run out: the wrist turns and the F/T feels no thread torque
                speed = self._axis7 * sensors.qd[6]  # opening speed about the cap axis
                if turned > 0.2 and speed > 0.3 and abs(measured[0]) < cfg.free_torque:
                    free_ticks += 1
                    if free_ticks >= 10:
                        self._thread_free = True
                        return
                else:
                    free_ticks = 0
                # the models let go: their grip has dropped to the minimum after a stroke, or
                # they have unloaded: the cap has stopped and the command has fallen below
                # UNLOAD_SHARE of the torque that turned it (the demonstrations end each
                # stroke by unloading, then releasing)
                if speed > 0.3:
                    turning_torque += torque
                    turning_ticks += 1
                unloaded = (turning_ticks > 0 and abs(speed) < 0.05
                            and torque < UNLOAD_SHARE * turning_torque / turning_ticks)
                released = turned > 0.2 and (grip <= 1.5 * cfg.min_grip or unloaded)
                release_ticks = release_ticks + 1 if released else 0
                if release_ticks >= 5:
                    return
                if self.plant.time - t0 > cfg.turn_timeout:
                    return
        finally:
            self._turning_now = False
            self._cap_command = self._cap_previous = self._planned_speed = 0.0
            turn["cycle"] = cycle
            turn["duration"] = len(turn["s"]) * self.control_dt
            self.result.turns.append(turn)

    def _releasing(self, cycle: int) -> None:
        """Open the fingers, then turn the wrist back to the initial pose."""
        cfg = self.cfg
        self._opening = True
        self._grip_target = 0.0
        q_now = self._read().q
        q_ref = self.q_grasp.copy()
        q_ref[6] = q_now[6]
        for _ in range(30):
            sensors = self._read()
            self._hold(sensors, q_ref, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
            self._log("releasing", cycle, 0.0, (0.0, 0.0), sensors, [])
            self._advance()
            if np.all(sensors.finger_q < 0.004) and np.all(sensors.pad_forces < 0.5):
                break
        # restore the wrist at up to 2 rad/s (joint 7 limit 2.356 rad/s)
        start = self._read().q[6]
        goal = self.q_grasp[6]
        duration = max(0.3, 1.5 * abs(goal - start) / 2.0)  # peak speed 2 rad/s
        t0 = self.plant.time
        while True:
            sensors = self._read()
            u = min(1.0, (self.plant.time - t0) / duration)
            blend = u * u * (3.0 - 2.0 * u)
            rate = 6.0 * u * (1.0 - u) / duration if u < 1.0 else 0.0
            q_ref[6] = start + (goal - start) * blend
            self._hold(sensors, q_ref, k7=cfg.joint_stiffness, d7=cfg.joint_damping,
                       qd7_ref=(goal - start) * rate)
            self._log("restoring", cycle, 0.0, (0.0, 0.0), sensors, [])
            self._advance()
            if u >= 1.0 and abs(sensors.q[6] - goal) < 0.02 and abs(sensors.qd[6]) < 0.2:
                return
            if self.plant.time - t0 > duration + 2.0:
                raise _Stop("restore_timeout")

    def _liftcap(self, cycle: int) -> bool:
        """LIFTCAP: squeeze and lift the hand 4 cm; the cap is off if it comes with the hand.

        A 6 mm probe comes first: if the bottle's F/T sensor feels the cap pull on the
        bottle (the thread still holds it), the hand goes back down instead of dragging the
        pads off the cap. After the full lift, the fingertips still squeezing something and
        the finger encoders short of closed mean the cap came up in the hand.
        """
        cfg = self.cfg
        sensors = self._read()
        self._opening = False
        self._grip_target = 40.0
        jac = self.mapper.jacobian(sensors.q)
        up = np.zeros(7)
        up[:6] = np.linalg.pinv(jac[:, :6]) @ np.array([0, 0, 1.0, 0, 0, 0])  # per metre
        q_base = self.q_grasp.copy()
        q_base[6] = sensors.q[6]
        force0 = sensors.bottle_force_z
        height = 0.0

        def move(target: float, seconds: float, probe: bool) -> bool:
            nonlocal height
            start_height, t_start = height, self.plant.time
            while self.plant.time - t_start < seconds:
                sensors = self._read()
                u = min(1.0, (self.plant.time - t_start) / (0.8 * seconds))
                height = start_height + (target - start_height) * u * u * (3.0 - 2.0 * u)
                self._hold(sensors, q_base + height * up, k7=cfg.joint_stiffness,
                           d7=cfg.joint_damping)
                self._log("lifting", cycle, 0.0, (0.0, self._grip_target), sensors, [])
                self._advance()
                if probe and abs(self._read().bottle_force_z - force0) > 8.0:
                    return False
            return True

        truth0 = self._truth()
        free = move(0.006, 0.3, probe=True)
        if free:
            move(0.04, 0.5, probe=False)
            sensors = self._read()
            closed = self.plant.finger_range[1] - 0.002
            holding = bool(np.all(sensors.pad_forces > 2.0) and np.all(sensors.finger_q < closed))
            if holding:
                self.result.detected = True
                self.result.time_to_open = self.plant.time
                truth = self._truth()
                if truth is not None:
                    self.result.success = bool(truth.opened
                                               and truth.cap_rise - truth0.cap_rise > 0.025)
                else:
                    self.result.success = True
                return True
        move(0.0, 0.4, probe=False)
        return False

    # -- the episode ----------------------------------------------------------------------

    def run(self) -> EpisodeResult:
        """Algorithm 2: ``cfg.cycles`` cycles, then cycles until LIFTCAP succeeds.

        A measured fault ends the episode with its reason in the result. Any exception
        (MuJoCo, the kinematics, the controller, the policy) propagates: a crashed episode
        has no result.
        """
        import time
        wall = time.perf_counter()
        cfg = self.cfg
        result = self.result
        self._thread_free = False
        try:
            cycle = 0
            while True:
                cycle += 1
                if cycle > cfg.max_cycles:
                    raise _Stop("max_cycles")
                result.cycles = cycle
                grip0 = self._reaching(cycle)
                self._turning(cycle, grip0)
                if cycle >= cfg.cycles or self._thread_free:
                    if self._liftcap(cycle):
                        result.reason = "opened" if result.success else "lifted_without_cap"
                        break
                self._releasing(cycle)
        except _Stop as stop:
            result.reason = stop.reason
            self._safe_stop()
        result.sim_time = self.plant.time
        truth = self._truth()
        result.cap_angle = truth.cap_angle if truth is not None else math.nan
        result.peak_joint_torques = [float(t) for t in self._peak_tau]
        result.clamps = self.counter.as_dict()
        result.wall_time = time.perf_counter() - wall
        result.timings = dict(self._timing, jacobian_calls=self.mapper.jacobian_calls)
        if self.record:
            result.trace = {k: (np.asarray(v, dtype=float) if k != "responsibilities" else v)
                            for k, v in self._trace.items()}
        return result

    def _safe_stop(self) -> None:
        """Open the hand and stop commanding torque beyond the gravity hold."""
        self._finger_force[:] = 0.0
        self.plant.safe_stop()
