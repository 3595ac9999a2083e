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

In a sweep (``-m``) such an error stops only its own point: :func:`user_errors` records it
in the job's folder (``failed.json``) and the job returns, so the sweep goes on;
:func:`summarize_failed_points` lists the failed points at the sweep's end (``failed.json``
at the sweep root, a summary, and the exit status). :func:`tensorboard_writer` gives the
entry points a TensorBoard writer that is closed at the end and on SIGTERM.

Nothing here imports Hydra: the entry points pass in what they got from it.
"""

from __future__ import annotations

import contextlib
import difflib
import importlib
import json
import logging
import os
import re
import shutil
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from torchmosaic._io import atomic_write_json, remove_stale_temporaries
from torchmosaic._resources import CONF_DIR
from torchmosaic.checkpoint import CheckpointError
from torchmosaic.config import ConfigError, check_override_keys
from torchmosaic.data import RecordingError
from torchmosaic.robot.errors import RobotError, RobotModelError

__all__ = ["USER_ERRORS", "EXIT_USER_ERROR", "EXIT_ROBOT_ERROR", "exit_status", "format_error", "user_errors", "preflight",
           "remove_unused_run_dir", "config_groups", "group_options", "check_group_choices",
           "prepare_run_dir", "release_run_dir", "FAILED_NAME", "record_failed_point",
           "summarize_failed_points", "tensorboard_writer"]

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
def user_errors(app: str, run_dir: str | os.PathLike | None = None,
                sweep_job: dict | None = None) -> Iterator[None]:
    """Turn the package's own errors into one message and exit status 2 (3 for the robot's).

    Parameters
    ----------
    app : str
        The command, e.g. ``"torchmosaic.train"``.
    run_dir : path, optional
        The Hydra run folder; removed on such an error if the run wrote nothing into it.
    sweep_job : dict, optional
        ``{"job": int, "overrides": list of str}`` when this run is one point of a sweep:
        the error is then recorded in ``run_dir`` (:func:`record_failed_point`), the folder
        stays, and the context exits normally, so that the sweep goes on with its other
        points.
    """
    try:
        yield
    except USER_ERRORS as error:
        block = format_error(error, app)
        if sweep_job is not None and run_dir is not None:
            record_failed_point(run_dir, error, app, sweep_job, block)
            print(block, file=sys.stderr, flush=True)
            return
        remove_unused_run_dir(run_dir)
        print(block, file=sys.stderr, flush=True)
        raise SystemExit(exit_status(error)) from None


# ---- sweeps whose points fail ----------------------------------------------------------

#: A failed sweep point's record: in its job folder, and (the list of all) at the sweep root.
FAILED_NAME = "failed.json"


def record_failed_point(run_dir: str | os.PathLike, error: BaseException, app: str,
                        sweep_job: dict, block: str | None = None) -> Path:
    """Write ``<run_dir>/failed.json``: which point of the sweep failed, and why.

    The job's config is beside it, in ``.hydra/config.yaml``. One file per job, each in its
    own folder, so that parallel jobs (joblib, SLURM) never write the same file;
    :func:`summarize_failed_points` merges them at the end.

    Returns
    -------
    Path
        The record.
    """
    record = {
        "app": app,
        "job": int(sweep_job["job"]),
        "overrides": [str(o) for o in sweep_job["overrides"]],
        "error": type(error).__name__,
        "exit_status": exit_status(error),
        "message": block if block is not None else format_error(error, app),
        "config": ".hydra/config.yaml",
    }
    path = Path(run_dir) / FAILED_NAME
    atomic_write_json(path, record)
    return path


def _failed_records(sweep_dir: Path) -> list[dict]:
    records = []
    for path in sorted(sweep_dir.rglob(FAILED_NAME)):
        if path.parent == sweep_dir:
            continue                            # the merged list of an earlier summary
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as error:
            record = {"job": None, "overrides": [], "exit_status": EXIT_USER_ERROR,
                      "error": type(error).__name__, "message": f"unreadable {path}"}
        record["folder"] = str(path.parent.relative_to(sweep_dir))
        records.append(record)
    return sorted(records, key=lambda r: (r.get("job") is None, r.get("job") or 0))


def _point_overrides(sweep_dir: Path) -> tuple[int, set[str]]:
    """How many points the sweep ran, and the overrides that all of them share."""
    import yaml

    lists = []
    for path in sweep_dir.rglob("overrides.yaml"):
        if path.parent.name == ".hydra":
            with contextlib.suppress(OSError, yaml.YAMLError, TypeError):
                lists.append(set(yaml.safe_load(path.read_text(encoding="utf-8")) or ()))
    return len(lists), set.intersection(*lists) if len(lists) > 1 else set()


def summarize_failed_points(sweep_dir: str | os.PathLike, app: str = "torchmosaic") -> int:
    """At the end of a sweep: list its failed points and return the sweep's exit status.

    Writes ``<sweep_dir>/failed.json`` (``{"points": n, "failed": [...]}``; each entry has
    the job number, its overrides, ``point`` (those that tell it from the other points) and
    the message; an empty list when none failed) and, when a point failed, prints a summary
    to stderr.

    Returns
    -------
    int
        0 when every point ran; otherwise the highest exit status among the failed points
        (2 for bad input, 3 for the robot stack).
    """
    sweep_dir = Path(sweep_dir)
    failed = _failed_records(sweep_dir)
    points, common = _point_overrides(sweep_dir)
    for record in failed:
        overrides = record.get("overrides", [])
        record["point"] = [o for o in overrides if o not in common] or overrides
    atomic_write_json(sweep_dir / FAILED_NAME, {"points": points, "failed": failed})
    if not failed:
        return 0
    status = max(int(r.get("exit_status", EXIT_USER_ERROR)) for r in failed)
    app = failed[0].get("app", app)
    lines = [f"{app}: {len(failed)} of {max(points, len(failed))} sweep points failed "
             f"(exit status {status}); the others ran", ""]
    for record in failed:
        message = str(record.get("message", "")).splitlines()
        reason = next((line.strip() for line in message[1:] if line.strip()), "")
        lines.append(f"  job {record.get('job')}: {' '.join(record['point'])}")
        lines.append(f"    {reason}")
        lines.append(f"    folder: {sweep_dir / record['folder']}")
    lines += ["", f"  list:  {sweep_dir / FAILED_NAME}"]
    print("\n".join(lines), file=sys.stderr, flush=True)
    return status


# ---- TensorBoard -----------------------------------------------------------------------

@contextlib.contextmanager
def _exit_on_sigterm() -> Iterator[None]:
    """On SIGTERM raise SystemExit(143) (128 + SIGTERM), so that the stack unwinds.

    The ``finally`` blocks then run: the TensorBoard writer is closed (flushed), the run
    folder's claim is given up, an atomic write's temporary is removed. The handler closes
    nothing itself: it may interrupt the writer while that holds its lock. An earlier Python
    handler (submitit's, for instance) is called instead, and comes back when the block
    ends. Signals go to the main thread only: elsewhere, and where SIGTERM is ignored,
    nothing is installed. Where the handler ran inside a weakref callback or ``__del__``,
    Python swallows its SystemExit and the block goes on; it then exits 143 when it ends.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous == signal.SIG_IGN:
        yield
        return

    received = []

    def on_sigterm(signum, frame):
        if callable(previous):
            previous(signum, frame)
        else:
            received.append(signum)
            raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
    if received:
        # the block ended although SIGTERM came: the handler's SystemExit was swallowed
        # (Python ignores an exception raised in a weakref callback or __del__, where a
        # signal handler may run), so exit now, with the status a kill gives
        raise SystemExit(128 + received[0])


@contextlib.contextmanager
def tensorboard_writer(log_dir: str | os.PathLike, enabled: bool = True) -> Iterator:
    """A ``SummaryWriter`` for ``log_dir`` (None when not ``enabled``), closed at the end.

    TensorBoard's event files are append-only logs: what a writer has flushed survives a
    kill, what it still buffers does not. So the entry points flush at every stage boundary,
    and this writer is closed (flushed) on SIGTERM too (:func:`_exit_on_sigterm`).
    """
    if not enabled:
        yield None
        return
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(log_dir=str(log_dir))
    try:
        with _exit_on_sigterm():
            yield writer
    finally:
        writer.close()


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


def preflight(app: str, argv: list[str] | None = None, *,
              help_text: Callable[[str, str], str] | None = None,
              check_types: Callable[[list[str]], None] | None = None) -> None:
    """Check the command line before Hydra composes (and makes a run folder): the override
    keys against the schema, the group options against ``conf/``.

    With ``help_text`` (:func:`torchmosaic._hydra.config_help`), ``--help`` (``-h``)
    prints ``help_text(app, summary)``, the summary being the first paragraph of the app's
    docstring, and exits; ``--hydra-help`` is left to Hydra. With ``check_types``
    (:func:`torchmosaic._hydra.check_override_types`), each value is checked against its
    key's type too.
    """
    argv = sys.argv[1:] if argv is None else argv
    if help_text is not None and ("--help" in argv or "-h" in argv):
        main = sys.modules.get("__main__")
        spec = getattr(main, "__spec__", None)
        module = main if spec is not None and spec.name == app else importlib.import_module(app)
        summary = (module.__doc__ or "").strip().split("\n\n")[0]
        sys.stdout.write(help_text(app, summary.replace("\n", " ").replace("``", "")))
        raise SystemExit(0)
    with user_errors(app):
        check_override_keys(argv, config_groups())
        check_group_choices(argv)
        if check_types is not None:
            check_types(argv)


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
