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

__all__ = ["view_episode"]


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
