"""One episode in MuJoCo's interactive viewer, in real time (``python -m torchmosaic.play``).

:func:`view_episode` takes plain arguments (a policy source, a RobotConfig, a bottle); the
entry point :mod:`torchmosaic.play` checks the display and loads the checkpoint first.
"""

from __future__ import annotations

import contextlib
import os
import time

import mujoco.viewer
import numpy as np

from torchmosaic.data.bottle import CAPS, Bottle
from torchmosaic.robot.config import RobotConfig
from torchmosaic.robot.controller import Episode
from torchmosaic.robot.episodes import _grasp_pose, _kinematics, _make_policy, make_episodes
from torchmosaic.robot.scene import Scene

__all__ = ["play_config", "view_episode"]


@contextlib.contextmanager
def _working_dir(path):
    """Run inside ``path`` (MuJoCo writes ``MUJOCO_LOG.TXT`` into the working folder)."""
    if path is None:
        yield
        return
    previous = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(previous)


def view_episode(source: tuple, robot: RobotConfig, bottle: Bottle, *, cycle_angle: float,
                 seed: int = 0, log_dir=None):
    """Run one randomized episode in the passive viewer and keep the window open.

    Parameters
    ----------
    source : tuple
        The policy, from :func:`torchmosaic.robot.episodes.mixer_policy_source` or
        :func:`~torchmosaic.robot.episodes.ramp_policy_source`.
    robot : RobotConfig
    bottle : Bottle
    cycle_angle : float
        Turning angle per cycle (rad).
    seed : int
        Seed of the episode's randomization.
    log_dir : path, optional
        Where MuJoCo may write ``MUJOCO_LOG.TXT``; default the working folder.

    Returns
    -------
    EpisodeResult
    """
    spec = make_episodes(bottle, robot, 1, int(seed))[0]
    scene = Scene(spec.bottle, CAPS[robot.cap], physics_dt=robot.physics_dt,
                  arm_path=robot.model_path, bottle_offset=spec.grasp_offset)
    q_grasp = _grasp_pose(robot.model_path, robot.cap, robot.physics_dt)
    scene.set_arm(q_grasp)
    with _working_dir(log_dir), mujoco.viewer.launch_passive(scene.model, scene.data) as viewer:
        clock = [time.perf_counter(), scene.time]

        def sync() -> None:
            viewer.sync()
            ahead = (scene.time - clock[1]) - (time.perf_counter() - clock[0])
            if ahead > 0:
                time.sleep(ahead)

        episode = Episode(scene, _make_policy(source), robot, cycle_angle=cycle_angle,
                          kinematics=_kinematics(robot.model_path),
                          rng=np.random.default_rng(spec.noise_seed), q_grasp=q_grasp,
                          truth=scene.truth, frame_callback=sync)
        try:
            result = episode.run()
        except Exception as error:  # a crash is an error, as in run_episode
            from torchmosaic.robot.errors import EpisodeError

            raise EpisodeError.from_exception(error, controller=str(source[0]), episode=0,
                                              bottle=spec.bottle.name) from error
        print(f"{'opened' if result.success else 'failed: ' + result.reason} after "
              f"{result.cycles} cycles, {result.sim_time:.1f} s")
        while viewer.is_running():
            time.sleep(0.05)
    return result


def play_config(config: dict, *, log_dir=None) -> None:
    """The bottle task's viewer (:attr:`torchmosaic.tasks.TaskPlugin.viewer`): one episode of
    ``config``'s first configured controller (or the ramp without a checkpoint) on its bottle,
    in MuJoCo's interactive viewer.

    Parameters
    ----------
    config : dict
        The run config as plain containers: ``robot``, ``bottle``, ``checkpoint``, ``seed``.
    log_dir : path, optional
        Where MuJoCo may write ``MUJOCO_LOG.TXT``.
    """
    import logging

    from torchmosaic.checkpoint import check_task, load_checkpoint, load_controllers
    from torchmosaic.data import BOTTLE
    from torchmosaic.data.bottle import bottle_from_dict
    from torchmosaic.robot.config import check_control_rate, robot_config_from_dict
    from torchmosaic.robot.episodes import mixer_policy_source, ramp_policy_source

    # torchmosaic.robot.evaluation's default, not imported here: it sets MUJOCO_GL=egl,
    # which the interactive viewer must not get
    default_cycle_angle = 1.6

    robot = robot_config_from_dict(dict(config.get("robot") or {}))
    bottle = bottle_from_dict(dict(config["bottle"]))
    cycle_angle = robot.cycle_angle or default_cycle_angle
    path = config.get("checkpoint")
    if path:
        checkpoint = load_checkpoint(path)
        name = next((c for c in robot.controllers if c != "ramp"), "mosaic")
        controllers = load_controllers(checkpoint, source=path)
        check_task(controllers, BOTTLE, path,
                   fix="pass a checkpoint of a bottle run (python -m torchmosaic.train +exp=b4)")
        check_control_rate(controllers, robot, path)
        source = mixer_policy_source(controllers[name])
        cycle_angle = robot.cycle_angle or float(checkpoint.get("cycle_angle")
                                                 or default_cycle_angle)
    else:
        logging.getLogger("torchmosaic").info("no checkpoint given: playing the torque-ramp "
                                              "baseline")
        source = ramp_policy_source(robot)
    view_episode(source, robot, bottle, cycle_angle=cycle_angle, seed=int(config.get("seed", 0)),
                 log_dir=log_dir)
