"""Watch the robot open a cap: ``python -m torchmosaic.play +exp=b4 [checkpoint=PATH]``.

Opens MuJoCo's interactive viewer (``mujoco.viewer.launch_passive``, in
:mod:`torchmosaic.robot.viewer`) where a display exists and runs one episode of the first configured controller in it, in real time. Without a
display it says how to render the episode to an MP4 instead.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings

import hydra
from omegaconf import DictConfig, OmegaConf

from torchmosaic._hydra import (
    CONFIG_NAME,
    CONFIG_PATH,
    check_override_types,
    config_help,
    hydra_run_dir,
)
from torchmosaic.cli import preflight, remove_unused_run_dir, user_errors
from torchmosaic.config import validate
from torchmosaic.tasks import get_task, task_hook, task_names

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
    plugin = get_task(cfg.task.name)
    if plugin.viewer is None:
        playable = [name for name in task_names() if get_task(name).viewer is not None]
        print(f"torchmosaic.play: task.name={plugin.name} has no viewer; play shows an "
              f"episode of the tasks {playable} (their robot in MuJoCo's viewer). Evaluate "
              f"this task instead: python -m torchmosaic.evaluate task.name={plugin.name} "
              "checkpoint=PATH", file=sys.stderr)
        return 2
    if not has_display():
        print(NO_DISPLAY, file=sys.stderr)
        return 2
    if not display_works():
        display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        print(STALE_DISPLAY.format(display=f"DISPLAY={display}" if display else "(none)"),
              file=sys.stderr)
        return 2
    # the task's viewer (the bottle's: torchmosaic.robot.viewer.play_config)
    viewer = task_hook(plugin, "viewer")
    viewer(OmegaConf.to_container(cfg, resolve=True), log_dir=log_dir)
    return 0


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name=CONFIG_NAME)
def main(cfg: DictConfig) -> None:
    """Entry point of ``python -m torchmosaic.play``."""
    run_dir = hydra_run_dir()
    with user_errors("torchmosaic.play", run_dir=run_dir):
        validate(cfg)
        code = play(cfg, log_dir=run_dir)
    if code:
        remove_unused_run_dir(run_dir)
        sys.exit(code)


if __name__ == "__main__":
    preflight("torchmosaic.play", help_text=config_help, check_types=check_override_types)
    main()
