"""Lazy build of the C++ DTW kernel (``csrc/dtw_kernel.cpp``) with torch.utils.cpp_extension.

The build is cached in ``$TORCH_EXTENSIONS_DIR/torchmosaic_dtw/<cpu>`` when that variable is
set, else in ``$XDG_CACHE_HOME/torchmosaic/dtw_ext/<cpu>`` (default ``~/.cache/torchmosaic``),
so it runs once per machine and CPU type (about a minute; torch rebuilds it when the source
or flags change). Compiled with ``-O3 -march=native -ffast-math``; ``-ffast-math`` is not
passed to the linker, so the process's floating-point mode (denormals) is left untouched. Set ``TORCHMOSAIC_NO_EXT=1`` to skip it entirely.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

_SOURCE = Path(__file__).parent / "csrc" / "dtw_kernel.cpp"
_FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"]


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


def _build_dir() -> Path:
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        path = Path(root) / "torchmosaic_dtw" / _cpu_tag()
    else:
        cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(cache) / "torchmosaic" / "dtw_ext" / _cpu_tag()
    path.mkdir(parents=True, exist_ok=True)
    return path


def load_extension():
    """Build (first call) and import the kernel module; raises on any failure."""
    if os.environ.get("TORCHMOSAIC_NO_EXT", "") not in ("", "0"):
        raise RuntimeError("disabled by TORCHMOSAIC_NO_EXT")
    from torch.utils.cpp_extension import load

    return load(
        name="torchmosaic_dtw",
        sources=[str(_SOURCE)],
        extra_cflags=_FLAGS,
        extra_ldflags=["-fopenmp", "-lmvec"],
        build_directory=str(_build_dir()),
        verbose=False,
    )
