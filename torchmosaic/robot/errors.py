"""The robot stack's own errors: a broken simulator install, an incomplete MJCF, a crash.

They import nothing of MuJoCo or pytorch-kinematics, so the entry points can name them
(:data:`torchmosaic.cli.USER_ERRORS`) without loading the simulator. Each carries a ``fix``
that :func:`torchmosaic.cli.format_error` prints under its message.

- :class:`RobotModelError` (a ``ValueError``): the arm MJCF lacks a joint, body, site,
  sensor, actuator or geom the scene needs;
- :class:`RobotStackError`: MuJoCo or pytorch-kinematics does not import, or the scene does
  not compile or step (:func:`torchmosaic.robot.preflight.check_robot_stack`);
- :class:`EpisodeError`: an exception inside an episode (the simulator, the kinematics, the
  controller or the policy). It stops the evaluation: a crash is never recorded as a failed
  episode, so a broken install can never read as "success 0 %".
"""

from __future__ import annotations

import os
import traceback
from importlib import metadata

__all__ = ["RobotError", "RobotModelError", "RobotStackError", "EpisodeError",
           "installed_versions", "version_fix", "looks_version_related", "TESTED_FIX"]

#: How to get the versions this project is tested with (README "Install").
TESTED_FIX = "install the tested versions: pip install -c constraints.txt -e ."
#: The distributions whose version decides whether the robot code runs.
_STACK = ("mujoco", "pytorch-kinematics", "torch", "numpy")
#: The top-level modules of those libraries (where a version mismatch surfaces).
_LIBRARIES = ("mujoco", "pytorch_kinematics")


class RobotError(Exception):
    """Base class: a problem of the robot stack, printed as one block with its fix."""

    def __init__(self, message: str, fix: str = "") -> None:
        super().__init__(message)
        self.fix = fix

    def __reduce__(self):  # picklable across the episode pool's processes
        return (type(self), (str(self), self.fix))


class RobotModelError(RobotError, ValueError):
    """The arm MJCF (``robot.model_path``) lacks parts the scene needs."""

    def __init__(self, message: str, fix: str = "", path: str | None = None,
                 missing: tuple = ()) -> None:
        super().__init__(message, fix)
        self.path, self.missing = path, tuple(missing)

    def __reduce__(self):
        return (type(self), (str(self), self.fix, self.path, self.missing))


class RobotStackError(RobotError):
    """MuJoCo / pytorch-kinematics cannot load or run the scene (checked at start-up)."""


class EpisodeError(RobotError):
    """An exception inside one episode; it stops the run (see the module docstring).

    Attributes
    ----------
    controller : str
    episode : int
    bottle : str
    cause : str
        ``"TypeError: ..."``, the original exception.
    """

    def __init__(self, message: str, fix: str = "", controller: str = "", episode: int = -1,
                 bottle: str = "", cause: str = "") -> None:
        super().__init__(message, fix)
        self.controller, self.episode, self.bottle, self.cause = (controller, int(episode),
                                                                  bottle, cause)

    def __reduce__(self):
        return (type(self), (str(self), self.fix, self.controller, self.episode, self.bottle,
                             self.cause))

    @classmethod
    def from_exception(cls, error: BaseException, *, controller: str, episode: int,
                       bottle: str) -> EpisodeError:
        """The error for ``error`` raised in episode ``episode`` of ``controller``."""
        cause = f"{type(error).__name__}: {error}"
        frames = traceback.extract_tb(error.__traceback__)
        where = ""
        if frames:
            last = frames[-1]
            where = f" (at {os.path.basename(last.filename)}:{last.lineno} in {last.name})"
        message = (f"robot episode {episode} of controller {controller!r} on bottle "
                   f"{bottle} crashed: {cause}{where}. A crash is not a failed episode: the "
                   "evaluation stopped")
        if looks_version_related(error):
            fix = version_fix()
        else:
            fix = ("this is a bug or a broken install, not a measured failure; rerun with "
                   f"robot.workers=1 for the traceback, or {TESTED_FIX}")
        return cls(message, fix, controller, episode, bottle, cause)


def installed_versions() -> dict[str, str]:
    """Installed version of each library of the robot stack (``"missing"`` if absent)."""
    found = {}
    for name in _STACK:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "missing"
    return found


def version_fix() -> str:
    """The fix for an error a library version causes: the installed versions, the tested ones."""
    versions = ", ".join(f"{k} {v}" for k, v in installed_versions().items())
    return f"{versions} installed: this combination is not supported here; {TESTED_FIX}"


def looks_version_related(error: BaseException) -> bool:
    """Whether ``error`` looks like an API change of MuJoCo or pytorch-kinematics.

    A ``TypeError``/``AttributeError``/``KeyError`` raised inside one of those libraries,
    or naming them (``module 'mujoco' has no attribute ...``), or a binding's
    ``incompatible function arguments``.
    """
    if isinstance(error, ImportError):
        return True
    if not isinstance(error, (TypeError, AttributeError, KeyError)):
        return False
    text = str(error)
    if "incompatible function arguments" in text or any(lib in text for lib in _LIBRARIES):
        return True
    for frame in traceback.extract_tb(error.__traceback__):
        parts = frame.filename.replace("\\", "/").split("/")
        if any(lib in parts for lib in _LIBRARIES):
            return True
    return False
