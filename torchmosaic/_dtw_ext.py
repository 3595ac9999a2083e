"""Lazy build of the C++ DTW kernel (``csrc/dtw_kernel.cpp``) with torch.utils.cpp_extension.

The build is cached in ``$TORCH_EXTENSIONS_DIR/torchmosaic_dtw/<cpu>-<key>`` when that
variable is set, else in ``$XDG_CACHE_HOME/torchmosaic/dtw_ext/<cpu>-<key>`` (default
``~/.cache/torchmosaic``), where the key hashes the kernel's source text, the flags, the
torch version and the Python ABI. A built kernel found there is imported as it is, without
torch's ninja step, so the build runs once per CPU type, kernel source and torch version
(about 30 s, announced on stderr), not once per checkout or per virtual environment: torch's
own build file names the checkout's source path and the environment's torch headers, and a
change of either rebuilt it. Compiled with ``-O3 -march=native -ffast-math
-fno-associative-math`` (the kernel's own exp and log need the latter); ``-ffast-math`` is not
passed to the linker, so the process's floating-point mode (denormals) is left untouched. Set ``TORCHMOSAIC_NO_EXT=1`` to skip it entirely.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import sys
import sysconfig
import time
from pathlib import Path

_SOURCE = Path(__file__).parent / "csrc" / "dtw_kernel.cpp"
# -fno-associative-math after -ffast-math: the kernel's inline exp rounds with (t + c) - c
_FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math",
          "-fno-associative-math", "-fopenmp"]
_LDFLAGS = ["-fopenmp", "-lmvec"]
_LDFLAGS_TEXT = " ".join(_LDFLAGS)


def _cpu_tag() -> str:
    """Short hash of the CPU model and flags: -march=native builds are not portable, so a
    cache shared between different machines keeps one build per CPU type."""
    text = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags")):
                    text += line
                if line.strip() == "":
                    break
    except OSError:
        pass
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def _build_key() -> str:
    """Short hash of what the built kernel depends on: its source text, the flags, the torch
    version and the Python ABI (not the checkout's path, nor the environment's)."""
    import torch

    text = "\n".join([_SOURCE.read_text(encoding="utf-8"), " ".join(_FLAGS), _LDFLAGS_TEXT,
                      torch.__version__, sysconfig.get_config_var("EXT_SUFFIX") or ""])
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def _build_dir() -> Path:
    tag = _cpu_tag() + "-" + _build_key()
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        path = Path(root) / "torchmosaic_dtw" / tag
    else:
        cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(cache) / "torchmosaic" / "dtw_ext" / tag
    path.mkdir(parents=True, exist_ok=True)
    return path


def needs_build(build_dir: Path) -> bool:
    """Whether ``build_dir`` (keyed by source, flags and torch) holds no built kernel."""
    return not (build_dir / "torchmosaic_dtw.so").is_file()


def _import_built(build_dir: Path):
    """Import the kernel built in ``build_dir`` (torch is imported, so its libraries are)."""
    import torch  # noqa: F401  (the kernel links against libtorch, loaded by this import)

    spec = importlib.util.spec_from_file_location("torchmosaic_dtw",
                                                  build_dir / "torchmosaic_dtw.so")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _BuildLock:
    """Our own lock around a build: ``fcntl.flock`` on ``build_dir/.torchmosaic-build.lock``.

    torch's ``cpp_extension`` guards a build with a plain ``lock`` file that a killed build
    leaves behind, and every later build then waits for it forever. The kernel releases a
    flock when its holder dies, so while we hold ours no other torchmosaic build is alive,
    and a ``lock`` file found then is stale and is removed.
    """

    def __init__(self, build_dir: Path) -> None:
        self.build_dir = build_dir
        self._handle = None

    def __enter__(self) -> _BuildLock:
        try:
            import fcntl
        except ImportError:  # no flock (Windows): leave torch's own lock alone
            return self
        self._handle = open(self.build_dir / ".torchmosaic-build.lock", "a")
        fcntl.flock(self._handle, fcntl.LOCK_EX)
        stale = self.build_dir / "lock"
        if stale.exists():
            print(f"torchmosaic: removing {stale}, left by a build that was killed",
                  file=sys.stderr, flush=True)
            stale.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        if self._handle is not None:
            self._handle.close()  # releases the flock
            self._handle = None


def load_extension():
    """Build (first call) and import the kernel module; raises on any failure.

    A build (about 30 s) says so on stderr when it starts and when it is done.
    """
    if os.environ.get("TORCHMOSAIC_NO_EXT", "") not in ("", "0"):
        raise RuntimeError("disabled by TORCHMOSAIC_NO_EXT")
    from torch.utils.cpp_extension import load

    build_dir = _build_dir()
    building = needs_build(build_dir)
    if not building:
        with _BuildLock(build_dir):  # not while another process writes it
            try:
                return _import_built(build_dir)
            except (ImportError, OSError):
                pass  # unloadable (a build killed while linking): torch's load rebuilds it
    if building:
        print(f"torchmosaic: building the C++ DTW kernel, a one-time step (about 30 s; "
              f"cached in {build_dir}; TORCHMOSAIC_NO_EXT=1 skips it) ...", file=sys.stderr,
              flush=True)
    start = time.perf_counter()
    with _BuildLock(build_dir):
        module = load(
            name="torchmosaic_dtw",
            sources=[str(_SOURCE)],
            extra_cflags=_FLAGS,
            extra_ldflags=_LDFLAGS,
            build_directory=str(build_dir),
            verbose=False,
        )
    if building:
        print(f"torchmosaic: DTW kernel built in {time.perf_counter() - start:.0f} s",
              file=sys.stderr, flush=True)
    return module
