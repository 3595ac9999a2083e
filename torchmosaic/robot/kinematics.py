"""pytorch-kinematics for the iiwa: the chain, the cap-torque mapping tau = J^T w, clamps.

The chain is built from the same MJCF file that MuJoCo loads (``assets/iiwa14.xml`` or
``RobotConfig.model_path``), ending at the hand's ``grasp_site`` on the cap axis.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytorch_kinematics.mjcf as pk_mjcf
import torch

from torchmosaic.robot.scene import ARM_FILE, ARM_JOINTS

__all__ = ["fix_joint_type_map", "ArmKinematics", "ClampCounter", "clamp_torques",
           "CapTorqueMapper"]


def fix_joint_type_map() -> None:
    """Make pytorch-kinematics' MJCF parser work with mujoco >= 3.3 / 4.

    ``pytorch_kinematics.mjcf`` keys ``JOINT_TYPE_MAP`` by ``mjtJoint`` enum members, but
    mujoco 4 returns joint types as ``np.int32``, which do not hash equal to the enum, so
    ``build_chain_from_mjcf`` raises ``KeyError: np.int32(3)``. Rebinding the map with plain
    ``int`` keys (which ``np.int32`` does equal) fixes it. This is the project's one copy of
    the fix.
    """
    pk_mjcf.JOINT_TYPE_MAP = {
        int(mujoco.mjtJoint.mjJNT_HINGE): "revolute",
        int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic",
    }


class ArmKinematics:
    """Serial chain base -> ``grasp_site`` of the arm MJCF, in float64 by default.

    Parameters
    ----------
    mjcf_path : path, optional
        The arm + hand MJCF (default ``assets/iiwa14.xml``), the file MuJoCo includes.
    end : str
        Frame (body or site) the Jacobian refers to.
    dtype : torch.dtype
    """

    def __init__(self, mjcf_path: str | Path | None = None, *, end: str = "grasp_site",
                 dtype: torch.dtype = torch.float64) -> None:
        fix_joint_type_map()
        path = Path(mjcf_path) if mjcf_path is not None else ARM_FILE
        # pytorch-kinematics' MJCF parser makes the frame offsets with Transform3d's float32
        # default; a float32 build converted later is off by ~1e-8 (rotations of 0.7071...).
        # Build the offsets in the target dtype instead.
        transforms, frames, chains = pk_mjcf.tf, pk_mjcf.frame, pk_mjcf.chain
        pk_mjcf.chain = SimpleNamespace(Chain=functools.partial(chains.Chain, dtype=dtype))
        pk_mjcf.tf = SimpleNamespace(Transform3d=functools.partial(transforms.Transform3d,
                                                                   dtype=dtype))
        pk_mjcf.frame = SimpleNamespace(Joint=functools.partial(frames.Joint, dtype=dtype),
                                        Link=frames.Link, Frame=frames.Frame,
                                        Visual=frames.Visual)
        try:
            full = pk_mjcf.build_chain_from_mjcf(path.read_text(encoding="utf-8"))
            self.chain = chains.SerialChain(full, end, dtype=dtype)
        finally:
            pk_mjcf.tf, pk_mjcf.frame, pk_mjcf.chain = transforms, frames, chains
        self.chain = self.chain.to(dtype=dtype)
        names = tuple(self.chain.get_joint_parameter_names())
        if names != ARM_JOINTS:
            raise ValueError(f"{path}: the chain to {end!r} has joints {names}, "
                             f"expected {ARM_JOINTS}")
        self.dtype = dtype

    def jacobian(self, q) -> torch.Tensor:
        """Geometric Jacobian [linear; angular] of ``end`` in the base (= world) frame.

        Parameters
        ----------
        q : array or Tensor, shape (7,) or (B, 7)

        Returns
        -------
        Tensor, shape (6, 7) or (B, 6, 7)
        """
        q = torch.as_tensor(q, dtype=self.dtype)
        with torch.inference_mode():
            jac = self.chain.jacobian(q.reshape(-1, 7))  # (B, 6, 7)
        return jac[0] if q.dim() == 1 else jac

    def wrench_to_torques(self, q, wrench) -> torch.Tensor:
        """Joint torques statically equivalent to a wrench at ``end``: tau = J(q)^T w.

        Parameters
        ----------
        q : array or Tensor, shape (7,)
        wrench : array or Tensor, shape (6,)
            [force (N); torque (N·m)] in the world frame, applied at ``end``.

        Returns
        -------
        Tensor, shape (7,)
        """
        jac = self.jacobian(q)
        return jac.transpose(-1, -2) @ torch.as_tensor(wrench, dtype=self.dtype)


@dataclass
class ClampCounter:
    """How often each joint torque (and the grip) was clamped to its limit."""

    joints: np.ndarray = field(default_factory=lambda: np.zeros(7, dtype=np.int64))
    grip: int = 0
    cap_torque: int = 0
    negative_torque: int = 0

    @property
    def total(self) -> int:
        return int(self.joints.sum()) + self.grip + self.cap_torque + self.negative_torque

    def as_dict(self) -> dict:
        return {"joints": [int(c) for c in self.joints], "grip": int(self.grip),
                "cap_torque": int(self.cap_torque), "negative_torque": int(self.negative_torque),
                "total": self.total}


def clamp_torques(tau: np.ndarray, limits: np.ndarray, counter: ClampCounter | None = None
                  ) -> np.ndarray:
    """Clip joint torques (7,) to +-limits (7,), counting each clipped joint in ``counter``."""
    over = np.abs(tau) > limits
    if counter is not None:
        counter.joints += over
    return np.minimum(np.maximum(tau, -limits), limits)  # np.clip, without its overhead


class CapTorqueMapper:
    """Joint torques for a cap torque about the cap axis, plus joint impedance and bias.

    ``tau = J(q)^T [0, 0, 0, torque * axis] + K (q_ref - q) - D qd + bias``, clamped. The
    impedance holds the grasp pose in every direction except the cap rotation: the last joint
    (whose axis is the cap axis in the grasp pose) has no stiffness, so the torque turns it.

    Parameters
    ----------
    kinematics : ArmKinematics
    limits : ndarray, shape (7,)
        Joint torque limits (N·m).
    stiffness, damping : float
        Impedance gains of joints 1-6 (N·m/rad, N·m·s/rad).
    axis : ndarray, shape (3,)
        Cap axis in the world frame (+ opening by the right-hand rule).
    jacobian_tolerance : float
        Reuse the last Jacobian while joints 1-6 stay within this many rad of where it was
        computed (0 = a fresh pytorch-kinematics Jacobian at every call). The mapping uses the
        angular rows, which do not depend on joint 7.
    """

    def __init__(self, kinematics: ArmKinematics, limits: np.ndarray, *, stiffness: float,
                 damping: float, axis=(0.0, 0.0, 1.0), jacobian_tolerance: float = 0.0) -> None:
        self.kinematics = kinematics
        self.limits = np.asarray(limits, dtype=float)
        self.stiffness = np.full(7, float(stiffness))
        self.stiffness[6] = 0.0
        self.damping = np.full(7, float(damping))
        self.damping[6] = 0.0
        self.axis = np.asarray(axis, dtype=float)
        self.jacobian_tolerance = float(jacobian_tolerance)
        self.counter = ClampCounter()
        self.jacobian_calls = 0
        self._q_cached: np.ndarray | None = None
        self._jac: np.ndarray | None = None

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """The (6, 7) Jacobian at ``q``, from pytorch-kinematics (cached within tolerance)."""
        if (self._jac is None or self.jacobian_tolerance <= 0.0
                or np.max(np.abs(q[:6] - self._q_cached[:6])) > self.jacobian_tolerance):
            self._jac = self.kinematics.jacobian(q).numpy()
            self._q_cached = np.array(q, dtype=float)
            self.jacobian_calls += 1
        return self._jac

    def __call__(self, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, cap_torque: float,
                 bias: np.ndarray) -> np.ndarray:
        """Clamped joint torques (7,) for ``cap_torque`` (N·m) at joint state ``q``, ``qd``."""
        impedance = self.stiffness * (q_ref - q)
        if cap_torque != 0.0:
            wrench = np.zeros(6)
            wrench[3:] = cap_torque * self.axis
            impedance = self.jacobian(q).T @ wrench + impedance  # tau = J^T w
        tau = impedance - self.damping * qd + bias
        return clamp_torques(tau, self.limits, self.counter)
