"""Schema of the ``robot`` config group: a plain dataclass, no MuJoCo import.

:mod:`torchmosaic._hydra` registers :class:`RobotConfig` with Hydra's ConfigStore; the robot
code takes it (or a mapping with the same keys) as plain arguments.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from torchmosaic.data.bottle import CAPS

__all__ = ["RobotConfig", "robot_config_from_dict", "CONTROLLERS", "PREVIOUS_ACTIONS",
           "CAP_NAMES"]

#: the controllers the evaluation can run (``robot.controllers`` lists some of them)
CONTROLLERS = ("mosaic", "single", "hard_switch", "ramp", "human")
#: what the policy gets as ``a_{t-1}`` (``robot.previous_action``)
PREVIOUS_ACTIONS = ("measured", "commanded")
#: the caps the robot can open (``robot.cap``)
CAP_NAMES = tuple(CAPS)


@dataclass
class RobotConfig:
    """Settings of the MuJoCo robot evaluation (paper sec. 4.4, Algorithm 2).

    Parameters
    ----------
    evaluate : bool
        Whether the training app runs the robot evaluation at its end.
    model_path : str or None
        MJCF of the arm to load instead of the shipped ``assets/iiwa14.xml`` (e.g. a local
        mujoco_menagerie ``kuka_iiwa_14/iiwa14.xml``). It must name its 7 hinge joints
        ``joint1`` ... ``joint7`` and have an ``attachment_site`` on the last link.
    cap : str
        Cap size the robot opens (``"c1"`` ... ``"c4"``); the paper's robot used c3.
    physics_dt : float
        MuJoCo timestep (s): 0.001 (1 kHz) or 0.002 (500 Hz).
    control_rate_hz : float
        Controller rate (Hz); the mixer and the Jacobian run at this rate (in the app:
        ``data.rate``, the rate the models were trained at; ``conf/robot/default.yaml``).
    cycles : int
        Turning-releasing cycles before LIFTCAP is first tried (Algorithm 2 uses 4).
    max_cycles : int
        Hard cap on cycles: more without the cap coming off ends the episode as a failure.
    cycle_angle : float or None
        Turning angle (rad) per cycle; ``None`` takes the demonstrated mean from the checkpoint.
    angle_noise : float
        Standard deviation (rad) of the filtered 100 Hz wrist-joint angle reading the
        controller sees (each episode scales it by a factor in [0.5, 1.5]). The default,
        5e-4 rad (0.03 deg), is an estimate for a joint-side encoder after filtering; at
        2e-3 rad the responsibilities of the trained mixer no longer recognize a stuck b4
        seal (see the robot section of the report).
    torque_noise : float
        Standard deviation (N·m) of the torque reading.
    friction_randomization : float or None
        None (the default): each episode's bottle is re-tightened as the demonstrator's was
        (:meth:`torchmosaic.data.bottle.Bottle.retightened`, the bottle's ``seal_spread`` and
        ``thread_spread``), so a trained bottle is evaluated on its demonstrated
        distribution. A number r scales every friction torque by one factor uniform in
        ``1 +- r`` instead (0.15 = +-15 %, the default of earlier versions).
    grasp_offset_std : float
        Standard deviation (m) of the grasp position offset from the cap axis per episode.
    max_grip : float
        Largest total squeeze (N) the hand may command; larger commands are clamped and
        counted.
    max_cap_torque : float
        Largest cap torque (N·m) the controller may command; larger ones are clamped.
    min_grip : float
        Smallest squeeze (N) while turning (keeps the fingers in contact).
    joint_stiffness : float
        Joint impedance stiffness (N·m/rad) holding the grasp pose's other directions.
    joint_damping : float
        Joint impedance damping (N·m·s/rad).
    jacobian_tolerance : float
        Reuse the last pytorch-kinematics Jacobian while joints 1-6 stay within this many rad
        of where it was computed (0 = a fresh Jacobian at every control step). The cap-torque
        mapping uses the Jacobian's angular rows, which do not depend on joint 7, and the
        impedance holds joints 1-6, so a turn needs only a few fresh Jacobians; a fresh one
        at every step costs about 4x in real-time factor (benchmarks/bench_robot.py).
    wrist_margin : float
        Stop turning this far (rad) before the wrist joint's limit.
    turn_timeout : float
        Longest TURNING phase (s).
    episode_timeout : float
        Longest episode in simulated time (s).
    ramp_rate : float
        Torque slope (N·m/s) of the fixed torque-ramp baseline.
    ramp_grip_ratio : float
        Grip force per cap torque (N per N·m) of the ramp baseline.
    ramp_max_torque : float
        Torque plateau (N·m) of the ramp baseline. Both are tuned on the training bottles
        b1 and b4 by :func:`~torchmosaic.robot.episodes.tune_ramp`
        (``benchmarks/tune_ramp.py``): the lowest plateau, then the lowest grip safety factor,
        that opens both in at least 95 % of 10 episodes of seed 1000 (the evaluation uses
        seed 0): 3.4 N·m at 1.1 x the c3 slip limit.
    previous_action : str
        What the policy gets as the previous action ``a_{t-1}``: ``"measured"`` (the
        default, Algorithm 2 line 4's "previous sensor information": the bottle F/T torque
        with ``torque_noise`` and the fingertip grip with ``grip_noise``, averaged over the
        control period, the channels the demonstrations record) or ``"commanded"`` (the
        torque and grip the policy itself commanded; a departure from the paper that makes
        the inverse models replay their own output).
    compensation : bool
        Algorithm 2 line 16: the wrist's cap-torque controller
        (:class:`~torchmosaic.robot.wrist.CapTorqueController`) adds joint 7's own inertia
        and damping so that the cap receives the commanded torque. ``false`` applies the
        command as it is (the heavy wrist then absorbs it).
    rendered_inertia : float
        Inertia (kg·m²) the wrist renders about the cap axis while the cap turns; the
        default is the demonstrator's hand (1e-3, an estimate from de Leva 1996).
    rendered_damping : float
        Damping (N·m·s/rad) of that rendered hand about the speed the policy plans (a
        mixer's desired next state ``s*_{t+1}``) while the cap turns; it pushes a cap that
        lags the plan and never brakes one. The default is the demonstrator's forearm (0.12,
        :class:`~torchmosaic.data.synthesize.Demonstrator`, taken as it is, not tuned); 0
        leaves it out (the paper's wrist). See :mod:`torchmosaic.robot.wrist`.
    velocity_noise : float
        Standard deviation (rad/s) of joint 7's velocity reading in the physics-rate loop.
    grip_noise : float
        Standard deviation (N) of the fingertip grip reading fed back as ``a_{t-1}``.
    grip_integral_gain : float
        Integral gain (1/s) of the fingertip-force loop that makes the grip track its command.
    free_torque : float
        The thread counts as run out when the wrist turns faster than 0.3 rad/s while the F/T
        torque stays below this (N·m) for 0.1 s: then the turn ends and LIFTCAP follows.
    controllers : list of str
        Which controllers to evaluate: any of mosaic, single, hard_switch, ramp, human (the
        synthetic demonstrator itself on the same randomized bottles, the reference
        strategy; it needs no robot).
    workers : int
        Processes for the episodes (0 = one per CPU core).
    render : bool
        Write an MP4 of the first episode of every controller (offscreen,
        ``MUJOCO_GL=egl``; needs imageio-ffmpeg, else an animated GIF, with a warning).
    render_fps : int
        Frames per second of the video.
    trace_episodes : int
        Episodes per controller whose traces go to TensorBoard and PNG.
    progress : bool
        Show progress bars.
    """

    evaluate: bool = True
    model_path: str | None = None
    cap: str = field(default="c3", metadata={"choices": CAP_NAMES})
    physics_dt: float = 0.002
    control_rate_hz: float = 100.0
    cycles: int = 4
    max_cycles: int = 15
    cycle_angle: float | None = None
    angle_noise: float = 0.0005
    torque_noise: float = 0.0005
    friction_randomization: float | None = None
    grasp_offset_std: float = 0.001
    max_grip: float = 300.0
    max_cap_torque: float = 5.0
    min_grip: float = 5.0
    joint_stiffness: float = 400.0
    joint_damping: float = 40.0
    jacobian_tolerance: float = 0.002
    wrist_margin: float = 0.15
    turn_timeout: float = 4.0
    episode_timeout: float = 90.0
    ramp_rate: float = 3.0
    ramp_grip_ratio: float = 72.37
    ramp_max_torque: float = 3.3
    previous_action: str = field(default="measured", metadata={"choices": PREVIOUS_ACTIONS})
    compensation: bool = True
    rendered_inertia: float = 1.0e-3
    rendered_damping: float = 0.12
    velocity_noise: float = 0.001
    grip_noise: float = 0.2
    grip_integral_gain: float = 20.0
    free_torque: float = 0.03
    controllers: list[str] = field(default_factory=lambda: list(CONTROLLERS),
                                   metadata={"choices": CONTROLLERS})
    workers: int = 0
    render: bool = False
    render_fps: int = 15
    trace_episodes: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> RobotConfig:
        """Check every field; raise ValueError naming the key, the value and the fix."""
        def positive(key: str) -> None:
            value = getattr(self, key)
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value <= 0):
                raise ValueError(f"robot.{key} must be a positive number, got {value!r}")

        def non_negative(key: str) -> None:
            value = getattr(self, key)
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value < 0):
                raise ValueError(f"robot.{key} must be a number >= 0, got {value!r}")

        for key in ("physics_dt", "control_rate_hz", "max_grip", "max_cap_torque",
                    "joint_stiffness", "turn_timeout", "episode_timeout", "ramp_rate",
                    "ramp_grip_ratio", "ramp_max_torque", "rendered_inertia", "free_torque"):
            positive(key)
        for key in ("angle_noise", "torque_noise", "grasp_offset_std", "min_grip",
                    "joint_damping", "jacobian_tolerance", "wrist_margin",
                    "velocity_noise", "grip_noise", "grip_integral_gain", "rendered_damping"):
            non_negative(key)
        if self.physics_dt > 0.005:
            raise ValueError(f"robot.physics_dt must be <= 0.005 s (use 0.001 or 0.002), "
                             f"got {self.physics_dt}")
        steps = 1.0 / (self.control_rate_hz * self.physics_dt)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(
                f"robot.control_rate_hz ({self.control_rate_hz}) must divide the physics rate "
                f"1/physics_dt ({1.0 / self.physics_dt:g} Hz) into a whole number of steps")
        if self.friction_randomization is not None:
            non_negative("friction_randomization")
        if self.friction_randomization is not None and self.friction_randomization >= 1.0:
            raise ValueError(f"robot.friction_randomization must be < 1 (a relative half-width),"
                             f" got {self.friction_randomization}")
        for key in ("cycles", "max_cycles", "render_fps"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"robot.{key} must be an integer >= 1, got {value!r}")
        if self.max_cycles < self.cycles:
            raise ValueError(f"robot.max_cycles ({self.max_cycles}) must be >= robot.cycles "
                             f"({self.cycles})")
        for key in ("workers", "trace_episodes"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"robot.{key} must be an integer >= 0, got {value!r}")
        if self.cycle_angle is not None:
            positive("cycle_angle")
        if self.min_grip >= self.max_grip:
            raise ValueError(f"robot.min_grip ({self.min_grip}) must be below robot.max_grip "
                             f"({self.max_grip})")
        if self.cap not in CAP_NAMES:
            raise ValueError(f"robot.cap must be one of {', '.join(CAP_NAMES)}, "
                             f"got {self.cap!r}")
        if self.previous_action not in PREVIOUS_ACTIONS:
            raise ValueError(f"robot.previous_action must be one of {list(PREVIOUS_ACTIONS)}, "
                             f"got {self.previous_action!r}")
        unknown = [c for c in self.controllers if c not in CONTROLLERS]
        if unknown or not self.controllers:
            raise ValueError(f"robot.controllers has unknown or no entries {unknown}; "
                             f"choose from {list(CONTROLLERS)}")
        if self.model_path is not None and not str(self.model_path).endswith(".xml"):
            raise ValueError(f"robot.model_path must point to an MJCF .xml file, "
                             f"got {self.model_path!r}")
        return self


def robot_config_from_dict(data) -> RobotConfig:
    """Build a :class:`RobotConfig` from a mapping (or DictConfig), naming unknown keys."""
    if isinstance(data, RobotConfig):
        return data
    data = dict(data)
    known = {f.name for f in dataclasses.fields(RobotConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown robot config key(s) {unknown}; valid keys: {sorted(known)}")
    if "controllers" in data:
        data["controllers"] = list(data["controllers"])
    return RobotConfig(**data)


def check_control_rate(controllers: dict, robot: RobotConfig, source) -> None:
    """Raise a ConfigError unless the robot's control rate is the one the checkpoint's
    models were trained at (its ``data.rate``).

    The models regress one step's change (of the state, and of the command from the previous
    command), so run at another rate every step would mean something else: at twice the
    rate a ramp would climb twice as fast.

    Parameters
    ----------
    controllers : dict of str to MosaicMixer
        As :func:`torchmosaic.checkpoint.load_controllers` returns them.
    robot : RobotConfig
    source : path or None
        The checkpoint file, for the message.
    """
    from torchmosaic._config import ConfigError  # here: it imports the learning layers

    for name, mixer in controllers.items():
        rate = 1.0 / float(mixer.dt)
        if not math.isclose(rate, float(robot.control_rate_hz), rel_tol=1e-9):
            where = "the checkpoint" if source is None else str(source)
            raise ConfigError(
                f"robot.control_rate_hz={robot.control_rate_hz:g}: the models of {where} "
                f"({name!r} and the others) were trained on demonstrations at {rate:g} Hz "
                f"(its data.rate), and run at another rate each of their steps would mean "
                f"another step", key="robot.control_rate_hz",
                fix=f"data.rate={rate:g} on the command line (robot.control_rate_hz follows "
                    f"it); in Python, RobotConfig(control_rate_hz={rate:g})")
