"""The MuJoCo cap-opening scene: model building, cap hinge friction, sensors, grasp IK.

The arm and hand come from ``assets/iiwa14.xml`` (or ``RobotConfig.model_path``); the table,
bottle and cap from ``assets/scene_bottle.xml``, which includes the arm file. The cap-bottle
friction is the one model of :class:`torchmosaic.data.bottle.CapFriction`, applied on the cap
hinge every physics step by :class:`CapHinge`:

- stuck (sealed, or re-stuck after a stop): the equality ``seal_lock`` holds the hinge at its
  angle, and the lock's constraint force is the torque the hand transmits;
- sliding: the running friction torque is applied on the hinge as a generalized force
  opposing the motion (``qfrc_applied``); the cap sticks again when its speed falls below
  ``CapFriction.stick_velocity`` or its motion reverses, and the transmitted torque is the
  contacts' generalized force. (The hinge's ``frictionloss`` would be the obvious choice,
  but it is a soft constraint: with the hand's 1.2 kg·m² wrist on the cap it resisted like a
  0.5 N·m·s/rad damper, 0.2-0.8 N·m at 0.4-1.7 rad/s against b4's 2.7 N·m, see
  ``shared/reference/mujoco-notes.md``; ``tests/robot/test_robot.py`` checks that the F/T sensor
  reads the running torque while the cap slides);
- open (thread travel past ``open_angle``): the thread equality and all friction switch off,
  and the cap can be lifted off along its slide joint.

Finger-cap friction is MuJoCo's own contact friction (condim 4, elliptic cones, impratio 100: at 10, soft friction let a held cap creep 0.08 rad/s at a third of the slip torque).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from torchmosaic._resources import ASSET_DIR  # the shipped MJCF files
from torchmosaic.data.bottle import Bottle, Cap, CapFriction
from torchmosaic.robot.errors import RobotModelError

__all__ = [
    "ASSET_DIR",
    "ARM_FILE",
    "SCENE_FILE",
    "ARM_JOINTS",
    "ARM_PARTS",
    "SCENE_PARTS",
    "missing_parts",
    "check_arm_file",
    "TORQUE_LIMITS",
    "scene_xml",
    "build_model",
    "CapHinge",
    "Sensors",
    "Truth",
    "WristDynamics",
    "Scene",
]

ARM_FILE = ASSET_DIR / "iiwa14.xml"
SCENE_FILE = ASSET_DIR / "scene_bottle.xml"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
#: iiwa 14 R820 joint torque limits (N·m), Drake iiwa_description (KUKA brochure p. 30).
TORQUE_LIMITS = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])


def scene_xml(bottle: Bottle, cap: Cap, *, arm_path: str | Path | None = None,
              bottle_offset: tuple[float, float] = (0.0, 0.0)) -> str:
    """MJCF text of the scene for one bottle and cap.

    Parameters
    ----------
    bottle : Bottle
        Sets the thread pitch (rise per radian).
    cap : Cap
        Sets the cap radius, mass and finger-cap friction.
    arm_path : path, optional
        Arm + hand MJCF to include (default ``assets/iiwa14.xml``).
    bottle_offset : (float, float)
        Shift (m) of the bottle on the table in x, y (the grasp offset of an episode).
    """
    arm_path = Path(arm_path) if arm_path is not None else ARM_FILE
    if not arm_path.is_file():
        raise FileNotFoundError(f"robot.model_path: no MJCF file at {arm_path}")
    root = ET.parse(SCENE_FILE).getroot()
    root.find("include").set("file", str(arm_path.resolve()))
    bottle_body = root.find(".//body[@name='bottle']")
    bottle_body.set("pos", f"{bottle_offset[0]:.6g} {bottle_offset[1]:.6g} 0.05")
    cap_geom = root.find(".//geom[@name='cap_geom']")
    cap_geom.set("size", f"{cap.radius:.6g} 0.011")
    cap_geom.set("mass", f"{cap.mass:.6g}")
    cap_geom.set("friction", f"{cap.finger_friction:.6g} 0.02 0.0001")
    thread = root.find(".//equality/joint[@name='thread']")
    thread.set("polycoef", f"0 {bottle.thread_pitch / (2 * math.pi):.8g} 0 0 0")
    return ET.tostring(root, encoding="unicode")


#: What the arm + hand MJCF must name (object type -> names): the scene includes the file and
#: :class:`Scene` reads each of these (the contact excludes name the hand's bodies too).
ARM_PARTS = {
    "joint": ARM_JOINTS + ("finger_left", "finger_right"),
    "actuator": ARM_JOINTS + ("finger_left", "finger_right"),
    "body": ("hand", "finger_left", "finger_right"),
    "site": ("grasp_site", "pad_left", "pad_right"),
    "geom": ("pad_left", "pad_right"),
    "sensor": ("pad_left", "pad_right"),
}
#: What ``assets/scene_bottle.xml`` must name around the arm (the bottle, cap and thread).
SCENE_PARTS = {
    "joint": ("cap_hinge", "cap_rise"),
    "body": ("bottle", "cap"),
    "site": ("bottle_ft",),
    "geom": ("cap_geom",),
    "sensor": ("bottle_torque", "bottle_force"),
    "equality": ("thread", "seal_lock"),
    "camera": ("side",),
}
_OBJECTS = {"joint": mujoco.mjtObj.mjOBJ_JOINT, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR,
            "body": mujoco.mjtObj.mjOBJ_BODY, "site": mujoco.mjtObj.mjOBJ_SITE,
            "geom": mujoco.mjtObj.mjOBJ_GEOM, "sensor": mujoco.mjtObj.mjOBJ_SENSOR,
            "equality": mujoco.mjtObj.mjOBJ_EQUALITY, "camera": mujoco.mjtObj.mjOBJ_CAMERA}
_ARM_FIX = ("robot.model_path=null for the shipped arm (assets/iiwa14.xml), or give the "
            "arm file these parts, named as in assets/iiwa14.xml")


def missing_parts(model: mujoco.MjModel, parts: dict[str, tuple]) -> list[str]:
    """``"<type> <name>"`` of each of ``parts`` that ``model`` does not name."""
    return [f"{kind} {name!r}" for kind, names in parts.items() for name in names
            if mujoco.mj_name2id(model, _OBJECTS[kind], name) < 0]


def check_arm_file(arm_path: str | Path | None = None) -> Path:
    """Check that the arm MJCF compiles alone and names every part of :data:`ARM_PARTS`.

    Raises
    ------
    FileNotFoundError
        No file at ``arm_path``.
    RobotModelError
        It does not compile, or lacks parts (all of them named, with the file and the fix).
    """
    arm_path = Path(arm_path) if arm_path is not None else ARM_FILE
    if not arm_path.is_file():
        raise FileNotFoundError(f"robot.model_path: no MJCF file at {arm_path}")
    try:
        arm = mujoco.MjModel.from_xml_path(str(arm_path))
    except ValueError as error:  # MuJoCo's compiler errors
        raise RobotModelError(f"robot.model_path: MuJoCo cannot compile the arm MJCF "
                              f"{arm_path}: {str(error).strip()}", _ARM_FIX,
                              str(arm_path)) from None
    missing = missing_parts(arm, ARM_PARTS)
    if missing:
        raise RobotModelError(
            f"robot.model_path: the arm MJCF {arm_path} lacks {len(missing)} of the parts "
            f"the cap-opening scene needs: {', '.join(missing)}", _ARM_FIX, str(arm_path),
            tuple(missing))
    return arm_path


def build_model(bottle: Bottle, cap: Cap, *, physics_dt: float = 0.002,
                arm_path: str | Path | None = None,
                bottle_offset: tuple[float, float] = (0.0, 0.0)) -> mujoco.MjModel:
    """Compile the scene (see :func:`scene_xml`) with timestep ``physics_dt`` (s).

    The arm file is checked first (:func:`check_arm_file`), then the compiled scene for
    :data:`SCENE_PARTS`: an incomplete MJCF is a :class:`RobotModelError` naming the file and
    every missing part, never a ``KeyError`` deep in :class:`Scene`.
    """
    arm_path = check_arm_file(arm_path)
    model = mujoco.MjModel.from_xml_string(
        scene_xml(bottle, cap, arm_path=arm_path, bottle_offset=bottle_offset))
    missing = missing_parts(model, SCENE_PARTS)
    if missing:
        raise RobotModelError(f"the scene MJCF {SCENE_FILE} lacks {', '.join(missing)}",
                              "reinstall torchmosaic (the shipped assets/ are incomplete)",
                              str(SCENE_FILE), tuple(missing))
    model.opt.timestep = physics_dt
    # the pads' skin friction equals the cap's finger friction (MuJoCo takes the max)
    for name in ("pad_left", "pad_right"):
        model.geom(name).friction[0] = cap.finger_friction
    return model


# The contact rows of ``efc_type``, chosen by name: MuJoCo 4.2 added a constraint type after
# them (mjCNSTR_FRICTION_CAPSTAN), so their place in the enum is not part of its contract.
_CONTACT_TYPES = np.array([int(getattr(mujoco.mjtConstraint, name)) for name in (
    "mjCNSTR_CONTACT_FRICTIONLESS", "mjCNSTR_CONTACT_PYRAMIDAL", "mjCNSTR_CONTACT_ELLIPTIC")])
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
# efc_type -> whether the row is a contact's: a table lookup, not np.isin, every physics step
_IS_CONTACT = np.zeros(max(int(t) for t in mujoco.mjtConstraint.__members__.values()) + 1,
                       dtype=bool)
_IS_CONTACT[_CONTACT_TYPES] = True
_INSTABILITY = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                mujoco.mjtWarning.mjWARN_BADQVEL)
_INSTABILITY_INDEX = np.array([int(w) for w in _INSTABILITY])


class CapHinge:
    """Applies :class:`CapFriction` on the cap hinge of a compiled scene, every physics step.

    Parameters
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
    friction : CapFriction
        The stick-slip state (reset here).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData,
                 friction: CapFriction) -> None:
        self.model, self.data, self.friction = model, data, friction
        hinge = model.joint("cap_hinge")
        self.qadr = int(hinge.qposadr[0])
        self.dof = int(hinge.dofadr[0])
        self.lock_id = int(model.equality("seal_lock").id)
        self.thread_id = int(model.equality("thread").id)
        # views of the fixed-size MjModel/MjData arrays, taken once: update() runs every step
        self._qpos, self._qvel = data.qpos, data.qvel
        self._qfrc_applied, self._eq_active = data.qfrc_applied, data.eq_active
        self._eq_data = model.eq_data
        self.reset()

    def reset(self) -> None:
        """A sealed, stuck cap at its current angle."""
        self.friction.reset()
        self.transmitted = 0.0
        self._direction = 0.0
        self._lock(float(self._qpos[self.qadr]))
        self._eq_active[self.thread_id] = 1
        self.opened = False

    @property
    def angle(self) -> float:
        """Thread travel (rad), + opening."""
        return float(self._qpos[self.qadr])

    def _lock(self, angle: float) -> None:
        self._eq_data[self.lock_id, 0] = angle
        self._eq_active[self.lock_id] = 1
        self._qfrc_applied[self.dof] = 0.0
        self._direction = 0.0

    def transmitted_torque(self) -> float:
        """Torque (N·m) the hand transmits to the cap about its axis, from the last solve.

        While locked, it is minus the lock's constraint torque (the lock cancels everything
        else acting on the hinge); while sliding, the contacts' generalized force.
        """
        d = self.data
        nefc, nv = d.nefc, self.model.nv
        if nefc == 0:
            return 0.0
        if self._eq_active[self.lock_id]:
            # the equality rows come first (d.ne of them); a joint equality has one row, so
            # its torque is one product, found without a numpy mask (this runs every step)
            ids = d.efc_id[:d.ne].tolist()
            row = ids.index(self.lock_id) if ids.count(self.lock_id) == 1 else -1
            if row >= 0 and d.efc_type[row] == _EQUALITY:
                return float(-(d.efc_J[row * nv + self.dof] * d.efc_force[row]))
            rows = (d.efc_type == _EQUALITY) & (d.efc_id == self.lock_id)
            sign = -1.0
        else:
            rows = _IS_CONTACT[d.efc_type]
            sign = 1.0
        jac = d.efc_J[self.dof:nefc * nv:nv]  # (nefc,) the hinge's column
        return float(sign * (jac[rows] * d.efc_force[rows]).sum())

    def update(self) -> None:
        """Advance the stick-slip state; call once before every ``mj_step``."""
        eq_active, cap = self._eq_active, self.friction
        angle = float(self._qpos[self.qadr])
        velocity = float(self._qvel[self.dof])
        applied = self.transmitted_torque()
        self.transmitted = applied
        was_stuck = cap.stuck
        friction = cap.friction_torque(applied, velocity, angle)
        if cap.is_open(angle):
            if not self.opened:
                self.opened = True
                eq_active[self.lock_id] = 0
                eq_active[self.thread_id] = 0
            self._qfrc_applied[self.dof] = 0.0
            return
        if (not cap.stuck and self._direction * velocity < 0.0
                and abs(applied) <= cap.bottle.restart_at(angle)):
            # friction cannot reverse the motion: the cap stopped within the last step
            cap.stuck = True
        if cap.stuck:
            if not was_stuck or not eq_active[self.lock_id]:
                self._lock(angle)
                self._qvel[self.dof] = 0.0
        else:
            eq_active[self.lock_id] = 0
            self._direction = math.copysign(1.0, -friction) if friction else self._direction
            self._qfrc_applied[self.dof] = friction


@dataclass
class Sensors:
    """One reading of what a real rig senses: encoders, the F/T sensor, the fingertips.

    No field here is simulator ground truth: the controller (:mod:`.controller`) sees only
    this. The values are exact; the controller adds each sensor's noise.
    """

    q: np.ndarray          # (7,) arm joint encoders (rad)
    qd: np.ndarray         # (7,) joint velocities from the encoders (rad/s)
    pad_forces: np.ndarray  # (2,) fingertip normal forces (N)
    bottle_torque: float   # torque (N·m) about the bottle axis at the F/T sensor, + opening
    bottle_force_z: float = 0.0  # axial force (N) at the bottle's F/T sensor
    finger_q: np.ndarray = field(default_factory=lambda: np.zeros(2))  # finger encoders (m)


@dataclass
class Truth:
    """Simulator ground truth of the cap, for evaluation and logs only (never the controller).

    cap_angle : true thread travel (rad); cap_rise : cap height on its slide (m);
    opened : whether the thread has run out; seal_broken : whether the seal has broken.
    """

    cap_angle: float
    cap_rise: float
    opened: bool
    seal_broken: bool


@dataclass(frozen=True)
class WristDynamics:
    """Joint 7's own dynamics about its axis, read from the compiled MuJoCo model.

    inertia : joint 7's diagonal of the joint-space mass matrix at the grasp pose (kg·m²):
    its armature (the reflected rotor inertia) plus link 7, the hand and the fingers;
    damping : viscous joint damping (N·m·s/rad); frictionloss : dry joint friction (N·m).
    """

    inertia: float
    damping: float
    frictionloss: float


def _index(ids: np.ndarray) -> slice | np.ndarray:
    """A slice for consecutive ids (a view, and cheaper to index with), else the ids."""
    ids = np.asarray(ids, dtype=np.int64)
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return slice(int(ids[0]), int(ids[0]) + len(ids))
    return ids


class Scene:
    """A compiled scene with its data, the cap hinge and index helpers.

    Parameters
    ----------
    bottle : Bottle
    cap : Cap
    physics_dt : float
        Timestep (s).
    arm_path : path, optional
        Arm MJCF (default ``assets/iiwa14.xml``).
    bottle_offset : (float, float)
        Bottle shift on the table (m).
    """

    def __init__(self, bottle: Bottle, cap: Cap, *, physics_dt: float = 0.002,
                 arm_path: str | Path | None = None,
                 bottle_offset: tuple[float, float] = (0.0, 0.0)) -> None:
        self.bottle, self.cap = bottle, cap
        self.model = build_model(bottle, cap, physics_dt=physics_dt, arm_path=arm_path,
                                 bottle_offset=bottle_offset)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qadr = np.array([m.joint(n).qposadr[0] for n in ARM_JOINTS])
        self.arm_dof = np.array([m.joint(n).dofadr[0] for n in ARM_JOINTS])
        self.finger_qadr = np.array([m.joint(n).qposadr[0] for n in ("finger_left",
                                                                      "finger_right")])
        self.arm_act = np.array([m.actuator(n).id for n in ARM_JOINTS])
        self.finger_act = np.array([m.actuator(n).id for n in ("finger_left", "finger_right")])
        self.joint_range = np.array([m.joint(n).range for n in ARM_JOINTS])  # (7, 2)
        self.torque_limits = np.array([m.actuator(n).forcerange[1] for n in ARM_JOINTS])
        self.finger_max = float(m.actuator("finger_left").ctrlrange[1])
        self.finger_range = np.array(m.joint("finger_left").range, dtype=float)  # (2,) m
        self.grasp_site = int(m.site("grasp_site").id)
        self.cap_body = int(m.body("cap").id)
        self.cap_geom = int(m.geom("cap_geom").id)
        self.pad_geoms = (int(m.geom("pad_left").id), int(m.geom("pad_right").id))
        self.cap_rise_qadr = int(m.joint("cap_rise").qposadr[0])
        self._touch_adr = [int(m.sensor(n).adr[0]) for n in ("pad_left", "pad_right")]
        self._torque_adr = int(m.sensor("bottle_torque").adr[0])
        self._force_adr = int(m.sensor("bottle_force").adr[0])
        self.cap_hinge = CapHinge(m, self.data, CapFriction(bottle))
        # what the physics-rate loop touches every step: views of the fixed-size MjData arrays
        # (they live as long as the data) and plain-int addresses, found once
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._sensordata, self._warnings = d.sensordata, d.warning.number
        self._q7, self._qd7 = int(self.arm_qadr[6]), int(self.arm_dof[6])
        self._touch = tuple(self._touch_adr)
        self._ft_z = self._torque_adr + 2
        self._arm_ctrl, self._finger_ctrl = _index(self.arm_act), _index(self.finger_act)
        self._arm_qpos, self._arm_dofs = _index(self.arm_qadr), _index(self.arm_dof)
        self._finger_qpos = _index(self.finger_qadr)
        mujoco.mj_forward(m, self.data)
        self.cap_center = self.data.geom_xpos[self.cap_geom].copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def set_arm(self, q: np.ndarray, fingers: tuple[float, float] = (0.0, 0.0)) -> None:
        """Put the arm at joint angles ``q`` (7,) at rest and the fingers at their openings."""
        self.data.qpos[self.arm_qadr] = q
        self.data.qvel[:] = 0.0
        self.data.qpos[self.finger_qadr] = fingers
        mujoco.mj_forward(self.model, self.data)

    def bias(self) -> np.ndarray:
        """Gravity + Coriolis torques (7,) of the arm joints, MuJoCo's ``qfrc_bias``."""
        return self.data.qfrc_bias[self._arm_dofs].copy()

    def read(self) -> Sensors:
        """What the robot's sensors read now (exact values; no ground truth)."""
        sensordata = self._sensordata
        return Sensors(
            q=self._qpos[self._arm_qpos].copy(),
            qd=self._qvel[self._arm_dofs].copy(),
            pad_forces=sensordata[list(self._touch)],
            bottle_torque=float(-sensordata[self._ft_z]),
            bottle_force_z=float(sensordata[self._force_adr + 2]),
            finger_q=self._qpos[self._finger_qpos].copy(),
        )

    def pad_total(self) -> float:
        """Sum of the two fingertip forces (N): the grip the hand senses."""
        sensordata = self._sensordata
        return float(sensordata[self._touch[0]] + sensordata[self._touch[1]])

    def read_wrist(self) -> tuple[float, float, float]:
        """Joint 7's encoder angle (rad) and velocity (rad/s) and the F/T torque (N·m).

        The inner (physics-rate) loop of the cap-torque controller reads only these.
        """
        return (float(self._qpos[self._q7]), float(self._qvel[self._qd7]),
                float(-self._sensordata[self._ft_z]))

    def truth(self) -> Truth:
        """Ground truth of the cap, for evaluation only."""
        friction = self.cap_hinge.friction
        return Truth(cap_angle=self.cap_hinge.angle,
                     cap_rise=float(self.data.qpos[self.cap_rise_qadr]),
                     opened=bool(self.cap_hinge.opened), seal_broken=bool(friction.seal_broken))

    def wrist_dynamics(self) -> WristDynamics:
        """Joint 7's inertia, damping and friction from the model (see :class:`WristDynamics`)."""
        m = self.model
        dof = int(self.arm_dof[6])
        # M e_dof with mj_mulM: its signature is the same in every MuJoCo this project admits
        # (mj_fullM's changed: 3.x takes data.qM, later releases the MjData)
        unit, column = np.zeros(m.nv), np.zeros(m.nv)
        unit[dof] = 1.0
        mujoco.mj_mulM(m, self.data, column, unit)
        return WristDynamics(inertia=float(column[dof]), damping=float(m.dof_damping[dof]),
                             frictionloss=float(m.dof_frictionloss[dof]))

    def instability(self) -> str | None:
        """The name of a MuJoCo instability warning raised so far, or None."""
        counts = self._warnings[_INSTABILITY_INDEX]  # (3,): one numpy read, not three structs
        if not counts.any():
            return None
        return next(w.name for w, count in zip(_INSTABILITY, counts) if count > 0)

    def safe_stop(self) -> None:
        """Open the hand and hold only gravity (after a failure)."""
        d = self.data
        d.ctrl[:] = 0.0
        if np.all(np.isfinite(d.qpos)):
            mujoco.mj_forward(self.model, d)
            d.ctrl[self.arm_act] = np.clip(self.bias(), -self.torque_limits, self.torque_limits)

    def step(self, arm_torque: np.ndarray, finger_force: tuple[float, float]) -> None:
        """One physics step with arm joint torques (7,) and finger forces (N each)."""
        self._ctrl[self._arm_ctrl] = arm_torque
        self._ctrl[self._finger_ctrl] = finger_force
        self.cap_hinge.update()
        mujoco.mj_step(self.model, self.data)

    def site_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of ``grasp_site``."""
        return (self.data.site_xpos[self.grasp_site].copy(),
                self.data.site_xmat[self.grasp_site].reshape(3, 3).copy())

    def solve_grasp(self, target: np.ndarray, q7: float, q_init: np.ndarray | None = None,
                    *, iterations: int = 300, tol: float = 1e-7) -> np.ndarray:
        """Joint angles (7,) that put ``grasp_site`` at ``target`` (3,), hand axis down.

        Damped least squares on joints 1-6 with MuJoCo's site Jacobian; joint 7 stays at
        ``q7`` (it sets the finger direction about the cap axis).
        """
        m, d = self.model, self.data
        saved_q, saved_v = d.qpos.copy(), d.qvel.copy()
        q = (np.array([0.0, 0.6, 0.0, -1.6, 0.0, 0.9, q7]) if q_init is None
             else np.array(q_init, dtype=float))
        q[6] = q7
        down = np.array([0.0, 0.0, -1.0])
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        for _ in range(iterations):
            d.qpos[self.arm_qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            pos = d.site_xpos[self.grasp_site]
            z_axis = d.site_xmat[self.grasp_site].reshape(3, 3)[:, 2]
            err = np.concatenate([target - pos, np.cross(z_axis, down)])
            if np.linalg.norm(err) < tol:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self.grasp_site)
            jac = np.vstack([jacp, jacr])[:, self.arm_dof[:6]]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
            q[:6] = np.clip(q[:6] + dq, self.joint_range[:6, 0], self.joint_range[:6, 1])
        else:
            raise RuntimeError(f"grasp IK did not converge (error {np.linalg.norm(err):.2e} "
                               f"at target {target}); move the bottle within reach")
        d.qpos[:], d.qvel[:] = saved_q, saved_v
        mujoco.mj_forward(m, d)
        return q
