"""What the entry points (train, evaluate, play) share: one clean message for bad input.

The package's own errors (:class:`~torchmosaic.config.ConfigError`,
:class:`~torchmosaic.data.RecordingError`, :class:`~torchmosaic.checkpoint.CheckpointError`)
describe a problem with the user's input, not a bug. :func:`user_errors` prints such an error
as one block (what is wrong, the file, the field, the fix in command-line syntax) and exits
with status 2; any other exception passes through, so a real bug still shows its traceback.

Nothing here imports Hydra: the entry points pass in what they got from it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from torchmosaic.checkpoint import CheckpointError
from torchmosaic.config import ConfigError, check_override_keys
from torchmosaic.data import RecordingError

__all__ = ["USER_ERRORS", "EXIT_USER_ERROR", "format_error", "user_errors", "preflight",
           "remove_unused_run_dir", "config_groups"]

#: The errors that describe bad input (printed without a traceback).
USER_ERRORS = (ConfigError, RecordingError, CheckpointError)
#: Exit status of a run stopped by bad input (Hydra and Python use 1 for a crash).
EXIT_USER_ERROR = 2

#: Library arguments as they appear in messages -> the config key a user types.
_CLI_SPELLING = (
    (re.compile(r"on_error\s*=\s*['\"]skip['\"]"), "data.on_error=skip"),
    (re.compile(r"on_error\s*=\s*['\"]raise['\"]"), "data.on_error=raise"),
    (re.compile(r"accept_out_of_range\s*=\s*True"), "data.accept_out_of_range=true"),
)

_CONF = Path(__file__).resolve().parent.parent / "conf"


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
            CheckpointError: "checkpoint"}
    name = next((v for k, v in kind.items() if isinstance(error, k)), "input")
    message = _cli_spelling(str(error)).rstrip()
    out = [f"{app}: stopped by a {name} error (exit status {EXIT_USER_ERROR})", ""]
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
    """Turn the package's own errors into one message and exit status 2.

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
        raise SystemExit(EXIT_USER_ERROR) from None


def config_groups(conf: Path = _CONF) -> set[str]:
    """The config group names under ``conf/`` (``data``, ``exp``, ``hydra/launcher``...)."""
    if not conf.is_dir():
        return set()
    return {str(p.relative_to(conf)) for p in conf.rglob("*") if p.is_dir()}


def preflight(app: str, argv: list[str] | None = None) -> None:
    """Check the command-line override keys before Hydra composes (and makes a run folder)."""
    argv = sys.argv[1:] if argv is None else argv
    with user_errors(app):
        check_override_keys(argv, config_groups())
