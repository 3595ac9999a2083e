"""Demonstrations: the synthetic demonstrator, the on-disk recording format, preprocessing.

- :mod:`.synthesize`: a human-like feedback policy on the cap physics of
  :mod:`torchmosaic.data.bottle`, writing raw, unsynchronised sensor streams;
- :mod:`.recording`: the on-disk format (one folder per demonstration);
- :mod:`.preprocess`: the paper's section 4.2 (synchronise, resample, filter, trim, label)
  into a :class:`DemoSet` of 100 Hz :class:`Segment` s.
"""

from .preprocess import BOTTLE, DemoSet, Segment, preprocess
from .recording import (
    DEFAULT_SETUPS,
    Recording,
    RecordingError,
    read_dataset,
    read_recording,
    write_dataset,
    write_recording,
)

__all__ = [
    "BOTTLE",
    "DEFAULT_SETUPS",
    "DemoSet",
    "Demonstrator",
    "Recording",
    "RecordingError",
    "Segment",
    "preprocess",
    "read_dataset",
    "read_recording",
    "synthesize",
    "write_dataset",
    "write_recording",
]


def __getattr__(name):
    # The synthesizer is imported lazily so that ``python -m torchmosaic.data.synthesize``
    # does not find its own module already imported (runpy warns about that).
    if name in ("synthesize", "Demonstrator"):
        import importlib

        _module = importlib.import_module(__name__ + ".synthesize")

        globals()["synthesize"] = _module.synthesize
        globals()["Demonstrator"] = _module.Demonstrator
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
