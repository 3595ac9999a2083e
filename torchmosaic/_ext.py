"""Lazy builds of the C++ kernels in ``csrc/`` with torch.utils.cpp_extension.

Two kernels: the DTW kernel (``csrc/dtw_kernel.cpp``, :data:`DTW`, read by
:mod:`torchmosaic.dtw`) and the online MOSAIC step (``csrc/online_step.cpp``, :data:`STEP`,
read by :mod:`torchmosaic.mosaic.online`). Each build is cached in
``$TORCH_EXTENSIONS_DIR/<name>/<cpu>-<key>`` when that variable is set, else in
``$XDG_CACHE_HOME/torchmosaic/<cache>/<cpu>-<key>`` (default ``~/.cache/torchmosaic``), where
the key hashes the kernel's source text, the flags, the torch version and the Python ABI. A
built kernel found there is imported as it is, without torch's ninja step, so a build runs
once per CPU type, kernel source and torch version (announced on stderr), not once per
checkout or per virtual environment: torch's own build file names the checkout's source
path and the environment's torch headers, and a change of either rebuilt it.

The DTW kernel is compiled with ``-O3 -march=native -ffast-math -fno-associative-math`` (its
own exp and log need the latter); ``-ffast-math`` is not passed to the linker, so the
process's floating-point mode (denormals) is left untouched. The step is compiled with
``-O3 -march=native`` and plain IEEE arithmetic, and includes only pybind11 (a build of a
few seconds). Set ``TORCHMOSAIC_NO_EXT=1`` to skip both: every caller then falls back to its
own torch or numpy path, which gives the same values.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import sys
import sysconfig
import time
from dataclasses import dataclass
from pathlib import Path

_CSRC = Path(__file__).parent / "csrc"


@dataclass(frozen=True)
class Kernel:
    """One C++ kernel: its module name, source, flags and how a build is announced."""

    name: str
    source: Path
    cflags: tuple[str, ...]
    ldflags: tuple[str, ...]
    cache: str            # the folder under ~/.cache/torchmosaic
    label: str            # "C++ DTW kernel", in the build's messages
    seconds: int          # about how long a build takes, in the announcement


# -fno-associative-math after -ffast-math: the kernel's inline exp rounds with (t + c) - c
DTW = Kernel("torchmosaic_dtw", _CSRC / "dtw_kernel.cpp",
             ("-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math",
              "-fno-associative-math", "-fopenmp"), ("-fopenmp", "-lmvec"), "dtw_ext",
             "C++ DTW kernel", 30)
STEP = Kernel("torchmosaic_step", _CSRC / "online_step.cpp", ("-O3", "-march=native"), (),
              "step_ext", "C++ online step", 15)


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


def _build_key(kernel: Kernel) -> str:
    """Short hash of what the built kernel depends on: its source text, the flags, the torch
    version and the Python ABI (not the checkout's path, nor the environment's)."""
    import torch

    text = "\n".join([kernel.source.read_text(encoding="utf-8"), " ".join(kernel.cflags),
                      " ".join(kernel.ldflags), torch.__version__,
                      sysconfig.get_config_var("EXT_SUFFIX") or ""])
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def _build_dir(kernel: Kernel) -> Path:
    tag = _cpu_tag() + "-" + _build_key(kernel)
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        path = Path(root) / kernel.name / tag
    else:
        cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(cache) / "torchmosaic" / kernel.cache / tag
    path.mkdir(parents=True, exist_ok=True)
    return path


def needs_build(build_dir: Path, kernel: Kernel = DTW) -> bool:
    """Whether ``build_dir`` (keyed by source, flags and torch) holds no built kernel."""
    return not (build_dir / f"{kernel.name}.so").is_file()


def _import_built(build_dir: Path, kernel: Kernel = DTW):
    """Import the kernel built in ``build_dir`` (torch is imported, so its libraries are)."""
    import torch  # noqa: F401  (the kernel links against libtorch, loaded by this import)

    spec = importlib.util.spec_from_file_location(kernel.name, build_dir / f"{kernel.name}.so")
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


def load_extension(kernel: Kernel | None = None):
    """Build (first call) and import a kernel module (default: :data:`DTW`); raises on any
    failure.

    A build says so on stderr when it starts and when it is done.
    """
    kernel = DTW if kernel is None else kernel
    if os.environ.get("TORCHMOSAIC_NO_EXT", "") not in ("", "0"):
        raise RuntimeError("disabled by TORCHMOSAIC_NO_EXT")
    from torch.utils.cpp_extension import load

    build_dir = _build_dir(kernel)
    building = needs_build(build_dir, kernel)
    if not building:
        with _BuildLock(build_dir):  # not while another process writes it
            try:
                return _import_built(build_dir, kernel)
            except (ImportError, OSError):
                pass  # unloadable (a build killed while linking): torch's load rebuilds it
    if building:
        print(f"torchmosaic: building the {kernel.label}, a one-time step (about "
              f"{kernel.seconds} s; cached in {build_dir}; TORCHMOSAIC_NO_EXT=1 skips it) ...",
              file=sys.stderr, flush=True)
    start = time.perf_counter()
    with _BuildLock(build_dir):
        module = load(
            name=kernel.name,
            sources=[str(kernel.source)],
            extra_cflags=list(kernel.cflags),
            extra_ldflags=list(kernel.ldflags),
            build_directory=str(build_dir),
            verbose=False,
        )
    if building:
        print(f"torchmosaic: {kernel.label} built in {time.perf_counter() - start:.0f} s",
              file=sys.stderr, flush=True)
    return module
