"""Watch the robot open a cap: ``python -m torchmosaic.play +exp=b4 [checkpoint=PATH]``.

Opens MuJoCo's interactive viewer (``mujoco.viewer.launch_passive``) where a display exists
and runs one episode of the first configured controller in it, in real time. Without a
display it says how to render the episode to an MP4 instead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

__all__ = ["has_display", "display_works", "play", "main"]

log = logging.getLogger("torchmosaic")

NO_DISPLAY = (
    "no display found (DISPLAY / WAYLAND_DISPLAY unset), so MuJoCo's interactive viewer cannot "
    "open. Render the episode offscreen instead:\n"
    "  MUJOCO_GL=egl python -m torchmosaic.evaluate checkpoint=PATH +exp=b4 episodes=1 "
    "render=true\n"
    "which writes <run dir>/robot/episode_<controller>_0.mp4."
)


STALE_DISPLAY = (
    "the display {display} does not answer (a stale DISPLAY, e.g. left over from an old "
    "ssh -X session), so MuJoCo's interactive viewer cannot open. Unset it or point DISPLAY "
    "at a running X server, or render the episode offscreen instead:\n"
    "  MUJOCO_GL=egl python -m torchmosaic.evaluate checkpoint=PATH +exp=b4 episodes=1 "
    "render=true\n"
    "which writes <run dir>/robot/episode_<controller>_0.mp4."
)


def display_works() -> bool:
    """Whether GLFW can open the display.

    MuJoCo's viewer aborts the whole process (leaving ``MUJOCO_LOG.TXT`` in the working
    folder) when GLFW cannot initialize, so this is asked first.
    """
    try:
        import glfw
    except ImportError:                 # no GLFW: the viewer cannot run either
        return False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = bool(glfw.init())
    if ok:
        glfw.terminate()
    return ok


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


def has_display() -> bool:
    """Whether an X11/Wayland display (or macOS/Windows desktop) is available."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def play(cfg: DictConfig, log_dir=None) -> int:
    """Run one episode in the interactive viewer; return a process exit code.

    Parameters
    ----------
    cfg : DictConfig
        The composed config.
    log_dir : path, optional
        Where MuJoCo may write ``MUJOCO_LOG.TXT`` (the run folder); default the working folder.
    """
    if not has_display():
        print(NO_DISPLAY, file=sys.stderr)
        return 2
    if not display_works():
        display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        print(STALE_DISPLAY.format(display=f"DISPLAY={display}" if display else "(none)"),
              file=sys.stderr)
        return 2
    import mujoco.viewer
    import numpy as np

    from torchmosaic.bottle import CAPS, bottle_from_dict
    from torchmosaic.robot.config import robot_config_from_dict
    from torchmosaic.robot.controller import Episode
    from torchmosaic.robot.episodes import (
        _grasp_pose,
        _kinematics,
        _make_policy,
        make_episodes,
        mixer_policy_source,
        ramp_policy_source,
    )
    from torchmosaic.robot.scene import Scene

    robot = robot_config_from_dict(OmegaConf.to_container(cfg.robot, resolve=True))
    bottle = bottle_from_dict(OmegaConf.to_container(cfg.bottle, resolve=True))
    cycle_angle = robot.cycle_angle or 1.6
    if cfg.get("checkpoint"):
        from torchmosaic.checkpoint import load_checkpoint, load_controllers

        checkpoint = load_checkpoint(cfg.checkpoint)
        name = next(c for c in robot.controllers if c != "ramp") if any(
            c != "ramp" for c in robot.controllers) else "mosaic"
        source = mixer_policy_source(load_controllers(checkpoint, source=cfg.checkpoint)[name])
        cycle_angle = robot.cycle_angle or float(checkpoint.get("cycle_angle") or 1.6)
    else:
        log.info("no checkpoint given: playing the torque-ramp baseline")
        source = ramp_policy_source(robot)
    spec = make_episodes(bottle, robot, 1, int(cfg.seed))[0]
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
        result = episode.run()
        print(f"{'opened' if result.success else 'failed: ' + result.reason} after "
              f"{result.cycles} cycles, {result.sim_time:.1f} s")
        while viewer.is_running():
            time.sleep(0.05)
    return 0


def _register() -> None:
    from torchmosaic.train import register_configs

    register_configs()


_register()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    """Entry point of ``python -m torchmosaic.play``."""
    from torchmosaic.cli import remove_unused_run_dir, user_errors
    from torchmosaic.config import validate
    from torchmosaic.train import hydra_run_dir

    run_dir = hydra_run_dir()
    with user_errors("torchmosaic.play", run_dir=run_dir):
        validate(cfg)
        code = play(cfg, log_dir=run_dir)
    if code:
        remove_unused_run_dir(run_dir)
        sys.exit(code)


if __name__ == "__main__":
    from torchmosaic.cli import preflight

    preflight("torchmosaic.play")
    main()
