"""Algorithm 2 on the simulated iiwa: REACHING, TURNING, RELEASING cycles, then LIFTCAP.

One :class:`Episode` opens (or fails to open) one cap. The turning policy is a
:class:`MixerPolicy` (a :class:`~torchmosaic.mosaic.MosaicMixer`: MOSAIC, the single-module
baseline or hard switching) or the fixed :class:`RampPolicy`. At the control rate the policy
gives ``[torque N·m, grip N]``; :class:`~torchmosaic.robot.kinematics.CapTorqueMapper` maps
the torque about the cap axis through the pytorch-kinematics Jacobian, adds the joint
impedance and MuJoCo's gravity + Coriolis torques (``qfrc_bias``, Algorithm 2 line 16's
compensation), and clamps to the joint limits. The cap displacement the policy sees is
measured at the wrist joint, as in the paper, with sensor noise; the true cap angle is
logged beside it, so finger slip shows.

Any failure (a NaN reading, a MuJoCo instability warning, a timeout, an exception in the
policy) ends the episode with a recorded reason; it never raises to the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.kinematics import ArmKinematics, CapTorqueMapper, ClampCounter
from torchmosaic.robot.scene import Scene

__all__ = ["MixerPolicy", "RampPolicy", "EpisodeResult", "Episode", "PHASES"]

PHASES = ("reaching", "turning", "releasing", "restoring", "lifting")
#: Grasp pose of joint 7 at the start of each turn (rad). Opening turns the wrist toward the
#: lower limit (the flange axis points down), so the start sits near the upper one.
Q7_START = 2.7
#: Cumulative finger-cap slip (rad) per counted slip event.
SLIP_EVENT = 0.05
_INSTABILITY = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                mujoco.mjtWarning.mjWARN_BADQVEL)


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
    """Outcome and traces of one episode (plain values, picklable across processes)."""

    success: bool = False
    reason: str = ""
    cycles: int = 0
    time_to_open: float | None = None
    sim_time: float = 0.0
    peak_joint_torques: list = field(default_factory=lambda: [0.0] * 7)
    peak_grip: float = 0.0
    peak_grip_measured: float = 0.0
    peak_cap_torque: float = 0.0
    slip_events: int = 0
    total_slip: float = 0.0
    clamps: dict = field(default_factory=dict)
    cap_angle: float = 0.0
    wall_time: float = 0.0
    timings: dict = field(default_factory=dict)
    trace: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)


class _Stop(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Episode:
    """One run of Algorithm 2 in a :class:`Scene`.

    Parameters
    ----------
    scene : Scene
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
    fault_time : float, optional
        Inject a NaN wrist-angle reading from this simulated time on (tests the safety stop).
    record : bool
        Keep the per-tick traces.
    frame_callback : callable, optional
        Called with the scene at every control tick (video frames, the viewer).
    """

    def __init__(self, scene: Scene, policy, cfg: RobotConfig, *, cycle_angle: float,
                 kinematics: ArmKinematics, rng: np.random.Generator,
                 q_grasp: np.ndarray, fault_time: float | None = None,
                 record: bool = True, frame_callback=None) -> None:
        self.scene, self.policy, self.cfg = scene, policy, cfg
        self.cycle_angle = float(cycle_angle)
        self.rng = rng
        self.fault_time = fault_time
        self.record = record
        self.frame_callback = frame_callback
        self.q_grasp = np.array(q_grasp, dtype=float)
        self.mapper = CapTorqueMapper(kinematics, scene.torque_limits,
                                      stiffness=cfg.joint_stiffness, damping=cfg.joint_damping,
                                      jacobian_tolerance=cfg.jacobian_tolerance)
        self.counter: ClampCounter = self.mapper.counter
        self.substeps = int(round(1.0 / (cfg.control_rate_hz * cfg.physics_dt)))
        self.control_dt = self.substeps * cfg.physics_dt
        self.result = EpisodeResult()
        self._finger_force = np.zeros(2)
        self._finger_target = np.zeros(2)
        self._arm_torque = np.zeros(7)
        self._trace: dict[str, list] = {k: [] for k in (
            "t", "phase", "cycle", "angle", "true_angle", "torque", "grip", "grip_measured",
            "bottle_torque", "responsibilities")}
        self._timing = {"physics": 0.0, "policy": 0.0, "kinematics": 0.0}
        self._slip_acc = 0.0
        self._peak_tau = np.zeros(7)

    # -- low level ------------------------------------------------------------------------

    def _advance(self) -> None:
        """Run the physics for one control period with the held arm torque."""
        import time
        start = time.perf_counter()
        scene = self.scene
        # the hand ramps its force gently toward the target (fast pads tunnel; mujoco-notes)
        max_change = 1500.0 * self.cfg.physics_dt
        for _ in range(self.substeps):
            self._finger_force += np.clip(self._finger_target - self._finger_force,
                                          -max_change, max_change)
            scene.step(self._arm_torque, self._finger_force)
        self._timing["physics"] += time.perf_counter() - start
        d = scene.data
        for warning in _INSTABILITY:
            if d.warning[warning].number > 0:
                raise _Stop(f"mujoco_instability ({warning.name})")
        if scene.time > self.cfg.episode_timeout:
            raise _Stop("episode_timeout")

    def _read(self):
        sensors = self.scene.read()
        if self.fault_time is not None and self.scene.time >= self.fault_time:
            sensors.q = sensors.q.copy()
            sensors.q[6] = math.nan
        values = np.concatenate([sensors.q, sensors.qd, sensors.pad_forces,
                                 [sensors.bottle_torque, sensors.cap_angle]])
        if not np.all(np.isfinite(values)):
            raise _Stop("nan_reading")
        return sensors

    def _hold(self, sensors, q_ref: np.ndarray, k7: float = 0.0, d7: float = 0.0,
              cap_torque: float = 0.0, qd7_ref: float = 0.0) -> None:
        """Arm torques: cap torque through J^T, impedance to ``q_ref``, bias; clamped."""
        import time
        start = time.perf_counter()
        extra = np.zeros(7)
        extra[6] = k7 * (q_ref[6] - sensors.q[6]) + d7 * (qd7_ref - sensors.qd[6])
        tau = self.mapper(sensors.q, sensors.qd, q_ref, cap_torque, self.scene.bias() + extra)
        self._timing["kinematics"] += time.perf_counter() - start
        self._arm_torque = tau
        self._peak_tau = np.maximum(self._peak_tau, np.abs(tau))

    def _log(self, phase: str, cycle: int, angle: float, true_angle: float, action,
             sensors, responsibilities) -> None:
        if not self.record:
            return
        tr = self._trace
        tr["t"].append(self.scene.time)
        tr["phase"].append(PHASES.index(phase))
        tr["cycle"].append(cycle)
        tr["angle"].append(angle)
        tr["true_angle"].append(true_angle)
        tr["torque"].append(float(action[0]))
        tr["grip"].append(float(action[1]))
        tr["grip_measured"].append(float(sensors.pad_forces.sum()))
        tr["bottle_torque"].append(sensors.bottle_torque)
        tr["responsibilities"].append([float(r) for r in responsibilities])
        if self.frame_callback is not None:
            self.frame_callback(self.scene)

    # -- phases ---------------------------------------------------------------------------

    def _reaching(self, cycle: int) -> float:
        """Hold the initial pose and close the fingers until both pads touch the cap."""
        cfg = self.cfg
        self._finger_target[:] = 6.0
        deadline = self.scene.time + 1.5
        while True:
            sensors = self._read()
            self._hold(sensors, self.q_grasp, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
            self._log("reaching", cycle, 0.0, 0.0, (0.0, self._finger_force.sum()), sensors,
                      [])
            if np.all(sensors.pad_forces > 2.0):
                break
            if self.scene.time > deadline:
                raise _Stop("no_contact")
            self._advance()
        # contact: settle the squeeze at the policy's minimum before turning
        self._finger_target[:] = cfg.min_grip / 2.0
        for _ in range(5):
            self._advance()
            sensors = self._read()
            self._hold(sensors, self.q_grasp, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
        return float(sensors.pad_forces.sum())

    def _turning(self, cycle: int, grip0: float) -> None:
        """Algorithm 2 TURNING: policy at the control rate, through the Jacobian."""
        import time
        cfg = self.cfg
        sensors = self._read()
        q7_start = sensors.q[6] + self.rng.normal(0.0, cfg.angle_noise)
        true_start = sensors.cap_angle
        lower = self.scene.joint_range[6, 0] + cfg.wrist_margin
        self.policy.reset()
        s_prev = 0.0
        a_prev = np.array([0.0, grip0])
        t0 = self.scene.time
        wrist_prev, true_prev = sensors.q[6], sensors.cap_angle
        while True:
            q7_read = sensors.q[6] + self.rng.normal(0.0, cfg.angle_noise)
            s_t = q7_start - q7_read
            start = time.perf_counter()
            try:
                action, responsibilities = self.policy.step(s_t, s_prev, a_prev,
                                                            self.scene.time - t0)
            except Exception as error:  # a policy failure ends the episode, never the run
                raise _Stop(f"policy_error ({type(error).__name__}: {error})") from error
            self._timing["policy"] += time.perf_counter() - start
            if not np.all(np.isfinite(action)):
                raise _Stop("nan_action")
            torque, grip = float(action[0]), float(action[1])
            if abs(torque) > cfg.max_cap_torque:
                self.counter.cap_torque += 1
                torque = math.copysign(cfg.max_cap_torque, torque)
            if grip > cfg.max_grip or grip < cfg.min_grip:
                self.counter.grip += 1 if grip > cfg.max_grip else 0
                grip = min(max(grip, cfg.min_grip), cfg.max_grip)
            self.result.peak_grip = max(self.result.peak_grip, grip)
            self.result.peak_cap_torque = max(self.result.peak_cap_torque, abs(torque))
            self._finger_target[:] = grip / 2.0
            q_ref = self.q_grasp.copy()
            q_ref[6] = sensors.q[6]
            self._hold(sensors, q_ref, cap_torque=torque)
            self._log("turning", cycle, s_t, sensors.cap_angle - true_start, (torque, grip),
                      sensors, responsibilities)
            self._advance()
            s_prev = s_t
            sensors = self._read()
            if cfg.previous_action == "measured":
                # Algorithm 2 line 4: the previous torque and grip as the sensors read them
                # (bottle F/T sensor, fingertip sensors), like the demonstrations' channels
                a_prev = np.array([sensors.bottle_torque
                                   + self.rng.normal(0.0, cfg.torque_noise),
                                   float(sensors.pad_forces.sum())])
            else:
                a_prev = np.array([torque, grip])
            self.result.peak_grip_measured = max(self.result.peak_grip_measured,
                                                 float(sensors.pad_forces.sum()))
            # slip: wrist turned more than the cap did
            slip = abs((wrist_prev - sensors.q[6]) - (sensors.cap_angle - true_prev))
            wrist_prev, true_prev = sensors.q[6], sensors.cap_angle
            self.result.total_slip += slip
            self._slip_acc += slip
            while self._slip_acc >= SLIP_EVENT:
                self._slip_acc -= SLIP_EVENT
                self.result.slip_events += 1
            if q7_start - sensors.q[6] >= self.cycle_angle or sensors.q[6] <= lower:
                return
            if self.scene.cap_hinge.opened:
                return
            if self.scene.time - t0 > cfg.turn_timeout:
                return

    def _releasing(self, cycle: int) -> None:
        """Open the fingers, then turn the wrist back to the initial pose."""
        cfg = self.cfg
        self._finger_target[:] = -10.0
        q_now = self._read().q
        q_ref = self.q_grasp.copy()
        q_ref[6] = q_now[6]
        for _ in range(30):
            sensors = self._read()
            self._hold(sensors, q_ref, k7=cfg.joint_stiffness, d7=cfg.joint_damping)
            self._log("releasing", cycle, 0.0, 0.0, (0.0, 0.0), sensors, [])
            self._advance()
            opening = self.scene.data.qpos[self.scene.finger_qadr]
            if np.all(opening < 0.004) and np.all(sensors.pad_forces < 0.5):
                break
        # restore the wrist at up to 2 rad/s (joint 7 limit 2.356 rad/s)
        start = self._read().q[6]
        goal = self.q_grasp[6]
        duration = max(0.3, 1.5 * abs(goal - start) / 2.0)  # peak speed 2 rad/s
        t0 = self.scene.time
        while True:
            sensors = self._read()
            u = min(1.0, (self.scene.time - t0) / duration)
            blend = u * u * (3.0 - 2.0 * u)
            rate = 6.0 * u * (1.0 - u) / duration if u < 1.0 else 0.0
            q_ref[6] = start + (goal - start) * blend
            self._hold(sensors, q_ref, k7=cfg.joint_stiffness, d7=cfg.joint_damping,
                       qd7_ref=(goal - start) * rate)
            self._log("restoring", cycle, 0.0, 0.0, (0.0, 0.0), sensors, [])
            self._advance()
            if u >= 1.0 and abs(sensors.q[6] - goal) < 0.02 and abs(sensors.qd[6]) < 0.2:
                return
            if self.scene.time - t0 > duration + 2.0:
                raise _Stop("restore_timeout")

    def _liftcap(self, cycle: int) -> bool:
        """LIFTCAP: squeeze and lift the hand 4 cm; success if the cap comes off with it.

        A 6 mm probe comes first: if the bottle's F/T sensor feels the cap pull on the
        bottle (the thread still holds it), the hand goes back down instead of dragging the
        pads off the cap.
        """
        cfg = self.cfg
        sensors = self._read()
        grip = 40.0
        self._finger_target[:] = grip / 2.0
        jac = self.mapper.jacobian(sensors.q)
        up = np.zeros(7)
        up[:6] = np.linalg.pinv(jac[:, :6]) @ np.array([0, 0, 1.0, 0, 0, 0])  # per metre
        q_base = self.q_grasp.copy()
        q_base[6] = sensors.q[6]
        rise0, force0 = sensors.cap_rise, sensors.bottle_force_z
        height = 0.0

        def move(target: float, seconds: float, probe: bool) -> bool:
            nonlocal height
            start_height, t_start = height, self.scene.time
            while self.scene.time - t_start < seconds:
                sensors = self._read()
                u = min(1.0, (self.scene.time - t_start) / (0.8 * seconds))
                height = start_height + (target - start_height) * u * u * (3.0 - 2.0 * u)
                self._hold(sensors, q_base + height * up, k7=cfg.joint_stiffness,
                           d7=cfg.joint_damping)
                self._log("lifting", cycle, 0.0, 0.0, (0.0, grip), sensors, [])
                self._advance()
                if probe and abs(self._read().bottle_force_z - force0) > 8.0:
                    return False
            return True

        free = move(0.006, 0.3, probe=True)
        if free:
            move(0.04, 0.5, probe=False)
            sensors = self._read()
            if self.scene.cap_hinge.opened and sensors.cap_rise - rise0 > 0.025:
                self.result.time_to_open = self.scene.time
                return True
        move(0.0, 0.4, probe=False)
        return False

    # -- the episode ----------------------------------------------------------------------

    def run(self) -> EpisodeResult:
        """Algorithm 2: ``cfg.cycles`` cycles, then cycles until LIFTCAP succeeds."""
        import time
        wall = time.perf_counter()
        cfg = self.cfg
        result = self.result
        try:
            cycle = 0
            while True:
                cycle += 1
                if cycle > cfg.max_cycles:
                    raise _Stop("max_cycles")
                result.cycles = cycle
                grip0 = self._reaching(cycle)
                self._turning(cycle, grip0)
                if cycle >= cfg.cycles or self.scene.cap_hinge.opened:
                    if self._liftcap(cycle):
                        result.success = True
                        result.reason = "opened"
                        break
                self._releasing(cycle)
        except _Stop as stop:
            result.reason = stop.reason
            self._safe_stop()
        except Exception as error:  # anything else: record it, never crash the evaluation
            result.reason = f"error ({type(error).__name__}: {error})"
        result.sim_time = self.scene.time
        result.cap_angle = self.scene.cap_hinge.angle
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
        d = self.scene.data
        self._finger_target[:] = 0.0
        self._finger_force[:] = 0.0
        d.ctrl[:] = 0.0
        if np.all(np.isfinite(d.qpos)):
            d.ctrl[self.scene.arm_act] = np.clip(self.scene.bias(), -self.scene.torque_limits,
                                                 self.scene.torque_limits)
