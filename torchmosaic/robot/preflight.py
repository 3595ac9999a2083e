"""The robot stack's start-up check: MuJoCo imports, the scene compiles and steps.

:func:`check_robot_stack` is what ``train`` (with ``robot.evaluate=true``) and ``evaluate``
call before any learning or episode starts, so a broken install or an incomplete MJCF stops
the run in seconds with one message, not after the learning half. Only this package imports
MuJoCo and pytorch-kinematics; the entry points call this function.
"""

from __future__ import annotations

import time

import numpy as np

from torchmosaic.data.bottle import CAPS, Bottle
from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.errors import (
    RobotError,
    RobotStackError,
    installed_versions,
    looks_version_related,
    version_fix,
)

__all__ = ["check_robot_stack", "check_robot_config"]

#: Physics steps of the check (0.02 s at the default 2 ms).
STEPS = 10


def _stage(name: str, work):
    try:
        return work()
    except RobotError:
        raise
    except Exception as error:
        fix = version_fix() if looks_version_related(error) else (
            f"a broken install of the robot stack ({_versions()}); reinstall it: "
            "pip install -c constraints.txt -e .")
        raise RobotStackError(f"robot start-up check: {name} failed: "
                              f"{type(error).__name__}: {error}", fix) from error


def _versions() -> str:
    return ", ".join(f"{k} {v}" for k, v in installed_versions().items())


def check_robot_stack(robot: RobotConfig, bottle: Bottle) -> dict:
    """Import MuJoCo and pytorch-kinematics, build the scene, step it, take a Jacobian.

    The scene is the configured one (``bottle``, ``robot.cap``, ``robot.model_path``,
    ``robot.physics_dt``); it holds the grasp pose against gravity for :data:`STEPS` physics
    steps with the cap hinge's friction model running, reads every sensor, reads joint 7's
    inertia, and takes the pytorch-kinematics Jacobian at the grasp pose. With
    ``robot.render`` one offscreen frame is rendered too.

    Raises
    ------
    RobotModelError
        The arm MJCF lacks parts the scene needs (or does not compile).
    RobotStackError
        Anything else fails: the message says which stage, the fix names the installed
        versions and how to install the tested ones.

    Returns
    -------
    dict
        ``{"seconds": float, "versions": {...}}``.
    """
    start = time.perf_counter()
    _stage("import mujoco", lambda: __import__("mujoco"))
    _stage("import pytorch_kinematics", lambda: __import__("pytorch_kinematics.mjcf"))
    from torchmosaic.robot.episodes import _grasp_pose, _kinematics
    from torchmosaic.robot.scene import Scene

    cap = CAPS[robot.cap]
    scene = _stage("compiling the scene", lambda: Scene(
        bottle, cap, physics_dt=robot.physics_dt, arm_path=robot.model_path))
    q = _stage("the grasp pose (inverse kinematics)",
               lambda: _grasp_pose(robot.model_path, robot.cap, robot.physics_dt))

    def step() -> None:
        scene.set_arm(q)
        for _ in range(STEPS):
            tau = np.clip(scene.bias(), -scene.torque_limits, scene.torque_limits)
            scene.step(tau, (0.0, 0.0))
        sensors = scene.read()
        values = np.concatenate([sensors.q, sensors.qd, sensors.pad_forces,
                                 [sensors.bottle_torque, sensors.bottle_force_z]])
        if not np.all(np.isfinite(values)):
            raise FloatingPointError(f"non-finite sensor readings after {STEPS} steps")
        scene.wrist_dynamics()
        scene.cap_hinge.transmitted_torque()

    _stage(f"{STEPS} physics steps of the scene", step)

    def jacobian() -> None:
        jac = np.asarray(_kinematics(robot.model_path).jacobian(q))
        if jac.shape != (6, 7) or not np.all(np.isfinite(jac)):
            raise ValueError(f"Jacobian of shape {jac.shape}, finite: "
                             f"{bool(np.all(np.isfinite(jac)))}")

    _stage("the pytorch-kinematics Jacobian", jacobian)
    if robot.render:
        def render() -> None:
            from torchmosaic.robot.episodes import _VideoRecorder

            recorder = _VideoRecorder(scene, robot)
            recorder()
            recorder.renderer.close()

        _stage("offscreen rendering (render=true; MUJOCO_GL=egl without a display)", render)
    return {"seconds": time.perf_counter() - start, "versions": installed_versions()}


def check_robot_config(config: dict) -> None:
    """:func:`check_robot_stack` for a run config as plain containers (the bottle task's
    pre-flight check, :attr:`torchmosaic.tasks.TaskPlugin.preflight`)."""
    from torchmosaic.robot.evaluation import robot_arguments

    arguments = robot_arguments(config)
    check_robot_stack(arguments["robot"], arguments["bottle"])
