"""One progress-bar helper for every long step (DTW matrix, EM, BIC sweeps, episodes)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress(iterable: Iterable[T], *, enabled: bool = True, desc: str = "",
             total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar on stderr when ``enabled``; otherwise return it as is."""
    if not enabled:
        return iter(iterable)
    return iter(tqdm(iterable, desc=desc, total=total, unit=unit, file=sys.stderr,
                     dynamic_ncols=True, leave=False))


def bar(total: int, *, enabled: bool = True, desc: str = "", unit: str = "it"):
    """A manual tqdm bar (``.update(n)``, ``.close()``), or a no-op object when disabled."""
    if not enabled:
        return _NullBar()
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=False)


class _NullBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass
