"""Atomic file output shared by every stage: write to a temporary file, then rename.

A crash or a full disk midway never leaves a half-written checkpoint, CSV or JSON behind;
the previous file (if any) stays intact until the new one is complete. A temporary is
locked (``flock``) while it is written, so :func:`remove_stale_temporaries` on the next
start removes only those whose writer died (``kill -9``), never one that a concurrent run
is writing. :func:`write_manifest` / :func:`check_manifest` record and verify the size and
hash of every file of a folder (the synthetic data cache).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

try:
    import fcntl
except ImportError:                    # Windows: no flock; stale files then go by age only
    fcntl = None

#: A temporary younger than this (s) is never removed: its writer may not have locked it yet.
MIN_STALE_AGE = 2.0
#: On systems without flock a temporary counts as stale only after this long (s).
NO_LOCK_STALE_AGE = 24 * 3600.0
MANIFEST = "manifest.json"


def _current_umask() -> int:
    """The process umask, read without changing it where the OS allows.

    Linux reports it in ``/proc/self/status``; elsewhere it is read by setting and restoring
    it, which another thread creating a file at that instant could observe.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o077)
    os.umask(umask)
    return umask


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    Parameters
    ----------
    path : path-like
        The final destination.
    mode : str
        ``"w"`` (text) or ``"wb"`` (binary).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        lock(fd)                        # released when the file is closed or the writer dies
        # mkstemp creates 0600; give the file the usual permissions (0666 minus the umask)
        os.chmod(tmp, 0o666 & ~_current_umask())
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_png(fig, path: str | os.PathLike, *, writer=None, tag: str | None = None,
              **savefig: Any) -> None:
    """Render a matplotlib figure once as a PNG, write it atomically, log it to TensorBoard.

    The image logged under ``tag`` (when ``writer``, a ``SummaryWriter``, is given) is the
    PNG's own pixels, decoded, rather than a second rendering of the figure.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path-like
    writer : torch.utils.tensorboard.SummaryWriter, optional
    tag : str, optional
        The TensorBoard tag (required with ``writer``).
    **savefig
        Passed to ``Figure.savefig`` (``dpi``, ``bbox_inches``).
    """
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", **savefig)
    data = buffer.getvalue()
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    if writer is not None:
        import numpy as np
        from PIL import Image  # matplotlib's own PNG reader and writer

        with Image.open(io.BytesIO(data)) as image:
            pixels = np.asarray(image.convert("RGB"))          # (H, W, 3) uint8
        writer.add_image(tag, pixels, dataformats="HWC")


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write(text)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    # numpy / torch scalars and arrays -> plain Python
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if hasattr(obj, "item"):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


# ---- locks and stale temporaries -------------------------------------------------------

def lock(fd: int) -> None:
    """Hold an exclusive ``flock`` on ``fd`` (a file or a folder) until it is closed."""
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_EX)


def _is_abandoned(path: Path, now: float) -> bool:
    """Whether no live process holds the lock of ``path`` (and it is not brand new)."""
    try:
        age = now - path.stat().st_mtime
    except FileNotFoundError:
        return False
    if age < MIN_STALE_AGE:
        return False
    if fcntl is None:
        return age > NO_LOCK_STALE_AGE
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False                    # a live writer holds it
    finally:
        os.close(fd)                    # closing releases our probe lock
    return True


#: Names of the temporaries this package writes: ``.<name>.<random>.tmp`` (files, from
#: :func:`atomic_open`) and ``.synthetic-<hash>.<random>`` (folders, the data cache).
_TEMP_FILE = re.compile(r"^\..+\.tmp$")
_TEMP_DIR = re.compile(r"^\.synthetic-[0-9a-f]+\.[^.]+$")


def remove_stale_temporaries(root: str | os.PathLike, max_depth: int = 4) -> list[Path]:
    """Remove temporaries under ``root`` that a killed run left behind.

    Only names this package writes (``.<name>.<random>.tmp`` files and
    ``.synthetic-<hash>.<random>`` folders) are considered, and only those no live process
    has locked; a concurrent run's files are left alone.

    Parameters
    ----------
    root : path-like
        Folder to scan (for instance ``outputs/``); missing is fine.
    max_depth : int
        How many folder levels below ``root`` to look.

    Returns
    -------
    list of Path
        What was removed.
    """
    root = Path(root)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    now = time.time()
    base = len(root.parts)
    for folder, dirs, files in os.walk(root):
        depth = len(Path(folder).parts) - base
        for name in list(dirs):
            path = Path(folder) / name
            if _TEMP_DIR.match(name):
                dirs.remove(name)
                if _is_abandoned(path, now):
                    shutil.rmtree(path, ignore_errors=True)
                    removed.append(path)
            elif depth >= max_depth or name in ("tensorboard", "__pycache__"):
                dirs.remove(name)
        for name in files:
            path = Path(folder) / name
            if _TEMP_FILE.match(name) and _is_abandoned(path, now):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed.append(path)
    return removed


# ---- manifests -------------------------------------------------------------------------

def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder).as_posix()) for p in folder.rglob("*")
                  if p.is_file() and p.name != MANIFEST)


def write_manifest(folder: str | os.PathLike) -> Path:
    """Write ``manifest.json`` (size and SHA-256 of every file) into ``folder``, atomically."""
    folder = Path(folder)
    files = {name: {"size": (folder / name).stat().st_size,
                    "sha256": _file_digest(folder / name)} for name in _listing(folder)}
    path = folder / MANIFEST
    atomic_write_json(path, {"files": files})
    return path


def check_manifest(folder: str | os.PathLike) -> str | None:
    """Verify ``folder`` against its ``manifest.json``.

    Returns
    -------
    str or None
        None when every file is present with its recorded size and hash and there is no
        other file; otherwise what is wrong (the first problem found).
    """
    folder = Path(folder)
    try:
        files = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))["files"]
    except FileNotFoundError:
        return f"no {MANIFEST}"
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:
        return f"unreadable {MANIFEST} ({type(error).__name__})"
    present = set(_listing(folder))
    for name, entry in files.items():
        path = folder / name
        if name not in present:
            return f"{name} is missing"
        size = path.stat().st_size
        if size != entry.get("size"):
            return f"{name} has {size} bytes, the manifest says {entry.get('size')}"
        if _file_digest(path) != entry.get("sha256"):
            return f"{name} differs from the manifest (SHA-256)"
    extra = sorted(present - set(files))
    if extra:
        return f"{extra[0]} is not in the manifest"
    return None
