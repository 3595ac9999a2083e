"""Lazy build of the C++ DTW kernel (``csrc/dtw_kernel.cpp``) with torch.utils.cpp_extension.

The build is cached in ``$TORCH_EXTENSIONS_DIR/torchmosaic_dtw`` when that variable is set,
else in ``$XDG_CACHE_HOME/torchmosaic`` (default ``~/.cache/torchmosaic``), so it runs once
per machine (a few tens of seconds). Set ``TORCHMOSAIC_NO_EXT=1`` to skip it entirely.
"""

from __future__ import annotations

import os
from pathlib import Path

_SOURCE = Path(__file__).parent / "csrc" / "dtw_kernel.cpp"
_FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffast-math", "-fopenmp"]


def _build_dir() -> Path:
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root:
        path = Path(root) / "torchmosaic_dtw"
    else:
        cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(cache) / "torchmosaic" / "dtw_ext"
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
