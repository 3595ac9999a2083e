"""What the entry points (train, evaluate, play) share: one clean message for bad input, and
the claim on a run folder (:func:`prepare_run_dir`).

The package's own errors (:class:`~torchmosaic.config.ConfigError`,
:class:`~torchmosaic.data.RecordingError`, :class:`~torchmosaic.checkpoint.CheckpointError`,
:class:`~torchmosaic.robot.errors.RobotModelError`) describe a problem with the user's input,
not a bug. :func:`user_errors` prints such an error as one block (what is wrong, the file,
the field, the fix in command-line syntax) and exits with status 2. The robot stack's errors
(:class:`~torchmosaic.robot.errors.EpisodeError`: an episode crashed;
:class:`~torchmosaic.robot.errors.RobotStackError`: MuJoCo or pytorch-kinematics cannot run
the scene at start-up) are printed the same way and exit with status 3 (:data:`EXIT_ROBOT_ERROR`):
a crashed episode stops the run, it is never "success 0 %". Any other exception passes
through, so a real bug still shows its traceback.

Nothing here imports Hydra: the entry points pass in what they got from it.
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import os
import re
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from torchmosaic._io import remove_stale_temporaries
from torchmosaic._resources import CONF_DIR
from torchmosaic.checkpoint import CheckpointError
from torchmosaic.config import ConfigError, check_override_keys
from torchmosaic.data import RecordingError
from torchmosaic.robot.errors import RobotError, RobotModelError

__all__ = ["USER_ERRORS", "EXIT_USER_ERROR", "EXIT_ROBOT_ERROR", "exit_status", "format_error", "user_errors", "preflight",
           "remove_unused_run_dir", "config_groups", "group_options", "check_group_choices",
           "prepare_run_dir", "release_run_dir"]

try:
    import fcntl
except ImportError:                       # Windows: no flock, so no claim on the folder
    fcntl = None

log = logging.getLogger("torchmosaic")

#: The errors printed as one block without a traceback: bad input, and the robot stack's.
USER_ERRORS = (ConfigError, RecordingError, CheckpointError, RobotError)
#: Exit status of a run stopped by bad input (Hydra and Python use 1 for a crash).
EXIT_USER_ERROR = 2
#: Exit status of a run stopped by the robot stack: an episode crashed (EpisodeError), or
#: MuJoCo / pytorch-kinematics cannot run the scene (RobotStackError).
EXIT_ROBOT_ERROR = 3


def exit_status(error: BaseException) -> int:
    """The exit status for one of :data:`USER_ERRORS`."""
    if isinstance(error, RobotError) and not isinstance(error, RobotModelError):
        return EXIT_ROBOT_ERROR
    return EXIT_USER_ERROR

#: Library arguments as they appear in messages -> the config key a user types.
_CLI_SPELLING = (
    (re.compile(r"on_error\s*=\s*['\"]skip['\"]"), "data.on_error=skip"),
    (re.compile(r"on_error\s*=\s*['\"]raise['\"]"), "data.on_error=raise"),
    (re.compile(r"accept_out_of_range\s*=\s*True"), "data.accept_out_of_range=true"),
)

_CONF = CONF_DIR


def _cli_spelling(text: str) -> str:
    for pattern, replacement in _CLI_SPELLING:
        text = pattern.sub(replacement, text)
    return text


def _fields(error: BaseException) -> list[tuple[str, str]]:
    """(label, value) lines of the block: where the problem is, and the fix."""
    lines = []
    if isinstance(error, RecordingError):
        if len(error.errors) > 1:
            lines.append(("recordings", f"{len(error.errors)} bad"))
        else:
            if error.folder:
                lines.append(("folder", error.folder))
            if error.file:
                lines.append(("file", error.file))
            if error.column:
                lines.append(("field", error.column))
    elif isinstance(error, ConfigError):
        if error.key:
            lines.append(("field", error.key))
    elif isinstance(error, CheckpointError):
        if getattr(error, "path", None):
            lines.append(("file", str(error.path)))
    elif isinstance(error, RobotModelError):
        if error.path:
            lines.append(("file", str(error.path)))
        lines.append(("field", "robot.model_path"))
    fix = getattr(error, "fix", None)
    if fix:
        lines.append(("fix", _cli_spelling(fix)))
    return lines


def format_error(error: BaseException, app: str) -> str:
    """The one block printed for a user error.

    Parameters
    ----------
    error : ConfigError, RecordingError or CheckpointError
    app : str
        The command (``"torchmosaic.train"``), for the heading.
    """
    kind = {ConfigError: "config", RecordingError: "recording",
            CheckpointError: "checkpoint", RobotModelError: "robot model", RobotError: "robot"}
    name = next((v for k, v in kind.items() if isinstance(error, k)), "input")
    message = _cli_spelling(str(error)).rstrip()
    out = [f"{app}: stopped by a {name} error (exit status {exit_status(error)})", ""]
    out += ["  " + line for line in message.splitlines()]
    fields = _fields(error)
    if fields:
        out.append("")
        out += [f"  {label + ':':<7} {value}" for label, value in fields]
    return "\n".join(out)


def remove_unused_run_dir(run_dir: str | os.PathLike | None) -> bool:
    """Remove a run folder that holds only what Hydra writes at start (``.hydra/``, the log).

    A start that fails its config check (or finds bad data before writing anything) then
    leaves no folder behind. The parents Hydra made (``outputs/<date>``, ``outputs``) go
    too when they are left empty.

    Returns
    -------
    bool
        Whether the folder was removed.
    """
    if run_dir is None:
        return False
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return False
    for entry in run_dir.iterdir():
        if entry.name == ".hydra" and entry.is_dir():
            continue
        if (entry.suffix == ".log" or entry.name == ".lock") and entry.is_file():
            continue
        return False
    shutil.rmtree(run_dir, ignore_errors=True)
    with contextlib.suppress(OSError):
        run_dir.parent.rmdir()          # only if empty
        run_dir.parent.parent.rmdir()
    return True


@contextlib.contextmanager
def user_errors(app: str, run_dir: str | os.PathLike | None = None) -> Iterator[None]:
    """Turn the package's own errors into one message and exit status 2 (3 for the robot's).

    Parameters
    ----------
    app : str
        The command, e.g. ``"torchmosaic.train"``.
    run_dir : path, optional
        The Hydra run folder; removed on such an error if the run wrote nothing into it.
    """
    try:
        yield
    except USER_ERRORS as error:
        remove_unused_run_dir(run_dir)
        print(format_error(error, app), file=sys.stderr, flush=True)
        raise SystemExit(exit_status(error)) from None


def config_groups(conf: Path = _CONF) -> set[str]:
    """The config group names under ``conf/`` (``data``, ``exp``, ``hydra/launcher``...)."""
    if not conf.is_dir():
        return set()
    return {str(p.relative_to(conf)) for p in conf.rglob("*") if p.is_dir()}


def group_options(group: str, conf: Path = _CONF) -> list[str]:
    """The options of a config group: ``conf/<group>/*.yaml`` without the suffix, sorted."""
    folder = conf / group
    return sorted(str(p.relative_to(folder).with_suffix("")) for p in folder.rglob("*.yaml"))


#: How the messages call an option of a group and its options (the default: "task option",
#: "task options").
_GROUP_WORDS = {"exp": ("experiment", "known experiments")}


def check_group_choices(argv: list[str], conf: Path = _CONF) -> None:
    """Raise :class:`ConfigError` for an option of a config group that ``conf/`` lacks.

    Hydra would stop ``+exp=lasaa`` with its own message and exit status 1; this names the
    known options instead, before Hydra runs. The choices of a sweep (``+exp=b4,b5``) are
    checked one by one; sweep functions (``choice(...)``), Hydra's own groups
    (``hydra/...``) and runs with an added config folder (``--config-dir``,
    ``hydra.searchpath``) are left to Hydra.
    """
    if any(arg in ("-cd", "--config-dir") or arg.startswith(("--config-dir=", "hydra.searchpath",
                                                             "++hydra.searchpath"))
           for arg in argv):
        return
    groups = config_groups(conf)
    for arg in argv:
        if arg.startswith(("-", "~")) or "=" not in arg:
            continue
        key, value = arg.split("=", 1)
        group = key.lstrip("+").split("@", 1)[0].strip()
        if group not in groups or group == "hydra" or group.startswith("hydra/") \
                or any(c in value for c in "([{"):
            continue
        known = group_options(group, conf)
        for choice in (v.strip().strip("'\"") for v in value.split(",")):
            if choice in ("", "null") or choice in known:
                continue
            what, known_ones = _GROUP_WORDS.get(group, (f"{group} option", f"{group} options"))
            close = difflib.get_close_matches(choice, known, n=1)
            raise ConfigError(
                f"unknown {what} {choice!r} (from the command-line argument {arg!r}): there "
                f"is no conf/{group}/{choice}.yaml.\nThe {known_ones} (conf/{group}/*.yaml): "
                f"{', '.join(known)}", key=group,
                fix=f"{key.split('@', 1)[0]}={close[0] if close else known[0]}" if known
                else f"remove {arg}")


def preflight(app: str, argv: list[str] | None = None) -> None:
    """Check the command line before Hydra composes (and makes a run folder): the override
    keys against the schema, the group options against ``conf/``."""
    argv = sys.argv[1:] if argv is None else argv
    with user_errors(app):
        check_override_keys(argv, config_groups())
        check_group_choices(argv)


_DATE_FOLDER = re.compile(r"^\d{4}-\d{2}-\d{2}$")
#: run folder -> file descriptor of its held ``.lock`` (see :func:`prepare_run_dir`)
_CLAIMS: dict[Path, int] = {}
LOCK_NAME = ".lock"


def prepare_run_dir(run_dir: str | Path) -> Path:
    """Claim ``run_dir`` for a new run and remove what killed runs left beside it.

    A folder that already holds a run's ``metrics.json`` or ``checkpoint.pt`` is refused
    (a run never overwrites another's outputs). Temporaries of killed runs (``.*.tmp``)
    under the outputs root (``outputs/`` for ``outputs/<date>/<time>``, else the parent
    folder) are removed, unless a live run still writes them.

    While the run lasts it holds a lock on ``<run_dir>/.lock`` (released by
    :func:`release_run_dir`, or by the OS when the process dies), so a second run started
    into the same folder at the same time is refused too.

    Raises
    ------
    ConfigError
        ``run_dir`` holds another run's outputs, or another live run uses it.
    """
    run_dir = Path(run_dir)
    for name in ("metrics.json", "checkpoint.pt"):
        if (run_dir / name).exists():
            raise ConfigError(
                f"run folder {run_dir} already holds another run's {name}; a run never "
                "overwrites another's outputs. Pick a new folder or delete that one",
                key="hydra.run.dir", fix="hydra.run.dir=<a new folder>, or leave it unset")
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_NAME, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise ConfigError(f"run folder {run_dir} is in use by another run that is still "
                          "running; a run never shares its folder", key="hydra.run.dir",
                          fix="hydra.run.dir=<a new folder>, or leave it unset") from None
    _CLAIMS[run_dir] = fd
    root = run_dir.parent.parent if _DATE_FOLDER.match(run_dir.parent.name) else run_dir.parent
    for path in remove_stale_temporaries(root):
        log.info("removed %s, left behind by a killed run", path)
    return run_dir


def release_run_dir(run_dir: str | Path) -> None:
    """Give up the claim of :func:`prepare_run_dir` (removes ``<run_dir>/.lock``)."""
    fd = _CLAIMS.pop(Path(run_dir), None)
    if fd is not None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(Path(run_dir) / LOCK_NAME)
        os.close(fd)
