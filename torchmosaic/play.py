"""Watch the robot open a cap: ``python -m torchmosaic.play +exp=b4 [checkpoint=PATH]``.

Opens MuJoCo's interactive viewer (``mujoco.viewer.launch_passive``) where a display exists
and runs one episode of the first configured controller in it, in real time. Without a
display it says how to render the episode to an MP4 instead.
"""

from __future__ import annotations

import logging
import os
import sys
import time

import hydra
from omegaconf import DictConfig, OmegaConf

__all__ = ["has_display", "play", "main"]

log = logging.getLogger("torchmosaic")

NO_DISPLAY = (
    "no display found (DISPLAY / WAYLAND_DISPLAY unset), so MuJoCo's interactive viewer cannot "
    "open. Render the episode offscreen instead:\n"
    "  MUJOCO_GL=egl python -m torchmosaic.evaluate checkpoint=PATH +exp=b4 episodes=1 "
    "render=true\n"
    "which writes <run dir>/robot/episode_<controller>_0.mp4."
)


def has_display() -> bool:
    """Whether an X11/Wayland display (or macOS/Windows desktop) is available."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def play(cfg: DictConfig) -> int:
    """Run one episode in the interactive viewer; return a process exit code."""
    if not has_display():
        print(NO_DISPLAY, file=sys.stderr)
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
        source = mixer_policy_source(load_controllers(checkpoint)[name])
        cycle_angle = robot.cycle_angle or float(checkpoint.get("cycle_angle") or 1.6)
    else:
        log.info("no checkpoint given: playing the torque-ramp baseline")
        source = ramp_policy_source(robot)
    spec = make_episodes(bottle, robot, 1, int(cfg.seed))[0]
    scene = Scene(spec.bottle, CAPS[robot.cap], physics_dt=robot.physics_dt,
                  arm_path=robot.model_path, bottle_offset=spec.grasp_offset)
    q_grasp = _grasp_pose(robot.model_path, robot.cap, robot.physics_dt)
    scene.set_arm(q_grasp)
    with mujoco.viewer.launch_passive(scene.model, scene.data) as viewer:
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
    code = play(cfg)
    if code:
        sys.exit(code)


if __name__ == "__main__":
    main()
