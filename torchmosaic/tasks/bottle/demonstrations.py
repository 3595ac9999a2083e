"""The bottle's demonstrations: synthesize (cached) or read recordings, preprocess (sec. 4.2).

What :class:`torchmosaic.tasks.bottle.BottleTask` loads, and what the robot evaluation reads
for the human baseline. Plain functions of a :class:`~torchmosaic.tasks.bottle.config.DataConfig`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from torchmosaic._resources import CONF_DIR
from torchmosaic._version import __version__
from torchmosaic.task import check_heldout_split
from torchmosaic.tasks.bottle.config import DataConfig

__all__ = ["data_hash", "load_demonstrations", "zscore_feature_scale", "split_repetitions",
           "cycle_angle"]

log = logging.getLogger("torchmosaic")

_PACKAGE = Path(__file__).resolve().parents[2]
_SYNTH_FILES = ("data/synthesize.py", "data/recording.py", "data/bottle.py")


def data_hash(data: DataConfig) -> str:
    """Hash of everything the synthesized recordings depend on.

    The synthesis settings (setups, repetitions, seed) plus the source of the demonstrator
    and of the bottle definitions, so editing the generator invalidates the cache.
    """
    root = _PACKAGE
    payload = {"setups": list(data.setups), "repetitions": int(data.repetitions),
               "seed": int(data.seed), "version": __version__}
    digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode())
    for name in _SYNTH_FILES:
        path = root / name
        if path.exists():
            digest.update(path.read_bytes())
    for path in sorted((CONF_DIR / "bottle").glob("*.yaml")):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _synthesize_cached(data: DataConfig, *, progress: bool) -> tuple[list, Path]:
    """Synthesize the data set, or read it from the cache (verified against its manifest).

    A cache entry whose files do not match its ``manifest.json`` (a truncated or edited
    file, a missing one) is removed and rebuilt; temporaries of killed runs are removed.
    """
    from torchmosaic._io import check_manifest, lock, remove_stale_temporaries, write_manifest
    from torchmosaic.data import RecordingError, read_dataset, write_dataset
    from torchmosaic.data.synthesize import synthesize

    cache = Path(os.path.expanduser(data.cache_dir)) / f"synthetic-{data_hash(data)}"
    for path in remove_stale_temporaries(cache.parent, max_depth=0):
        log.info("data: removed %s, left behind by a killed run", path)
    if cache.is_dir():
        problem = check_manifest(cache)
        if problem is None:
            log.info("data: reading cached synthetic recordings from %s", cache)
            try:
                return read_dataset(cache, progress=progress), cache
            except RecordingError as error:
                problem = str(error).splitlines()[0]
        log.warning("data: the cached data set %s is damaged (%s); rebuilding it. The cache "
                    "folder %s only holds synthesized data and can be deleted at any time",
                    cache, problem, cache.parent)
        _discard(cache)
    log.info("data: synthesizing %d setups x %d repetitions (seed %d) into %s",
             len(data.setups), data.repetitions, data.seed, cache)
    recordings = synthesize(list(data.setups), repetitions=data.repetitions, seed=data.seed,
                            progress=progress)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cache.name}.", dir=cache.parent))
    fd = os.open(tmp, os.O_RDONLY)
    try:
        lock(fd)                          # a later start leaves a locked folder alone
        write_dataset(recordings, tmp, progress=False)
        write_manifest(tmp)
        try:
            os.replace(tmp, cache)        # atomic; another process may have won the race
        except OSError:
            if not cache.is_dir():
                raise
    finally:
        os.close(fd)
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return recordings, cache


def _discard(folder: Path) -> None:
    """Remove a folder by first renaming it aside, so no reader sees it half deleted."""
    aside = folder.with_name(f".{folder.name}.damaged-{os.getpid()}")
    try:
        os.replace(folder, aside)
    except OSError:
        return                            # another process moved it already
    shutil.rmtree(aside, ignore_errors=True)


def load_demonstrations(data: DataConfig, *, progress: bool = False):
    """Get the recordings and preprocess them (paper sec. 4.1-4.2).

    Returns
    -------
    demos : DemoSet
    source : str
        The folder the recordings came from (the cache folder when synthesized).
    """
    from torchmosaic._config import MissingPathError
    from torchmosaic.data import preprocess, read_dataset

    if data.source == "folder":
        folder = Path(os.path.expanduser(str(data.folder)))
        if not folder.is_dir():
            raise MissingPathError(f"data.folder={folder} is not a folder of recordings; "
                                   "point data.folder at one or use data.source=synthetic",
                                   key="data.folder",
                                   fix="data.folder=<folder of recordings>")
        if data.format == "rosbag":
            from torchmosaic.data.rosbag import read_bag_dataset

            recordings = read_bag_dataset(folder, topics=data.topics, on_error=data.on_error,
                                          progress=progress)
        else:
            recordings = read_dataset(folder, on_error=data.on_error, progress=progress)
        source = folder
    else:
        recordings, source = _synthesize_cached(data, progress=progress)
    kwargs = {"rate": data.rate, "n_cycles": data.n_cycles, "on_error": data.on_error,
              "accept_out_of_range": bool(data.accept_out_of_range)}
    if data.cutoff_hz is not None:
        kwargs["cutoff_hz"] = data.cutoff_hz
    demos = preprocess(recordings, **kwargs)
    if data.feature_scale == "zscore":
        demos.feature_scale = zscore_feature_scale(demos)
    return demos, str(source)


def zscore_feature_scale(demos) -> Tensor:
    """Each channel's standard deviation over all segments, shape (3,): ``data.feature_scale=
    zscore``. Soft-DTW compares values across series, so a common shift changes no distance,
    and dividing by the standard deviations is the whole z-score here."""
    stacked = torch.cat([s.stacked() for s in demos.segments]).to(torch.float64)  # (sum T, 3)
    return stacked.std(0).clamp_min(1e-12)


def split_repetitions(demos, heldout: Sequence[int]) -> tuple[list[int], list[int]]:
    """Indices of the training and held-out segments."""
    heldout = {int(r) for r in heldout}
    train = [i for i, s in enumerate(demos.segments) if int(s.repetition) not in heldout]
    test = [i for i, s in enumerate(demos.segments) if int(s.repetition) in heldout]
    if not train or not test:
        raise ValueError(f"data.heldout_repetitions={sorted(heldout)} leaves "
                         f"{len(train)} training and {len(test)} held-out segments; "
                         "both must be non-empty")
    try:
        check_heldout_split(demos.episodes(), train, test, names=[
            f"{s.label} r{s.repetition} from {s.source}" for s in demos.segments])
    except ValueError as error:
        from torchmosaic.data import RecordingError

        raise RecordingError(str(error), fix="remove the copy from data.folder") from None
    return train, test


def cycle_angle(demos, indices: Sequence[int] | None = None) -> float:
    """Mean demonstrated turning angle per cycle (rad): final minus initial angle."""
    indices = range(len(demos)) if indices is None else indices
    angles = [float(demos[i].angle[-1] - demos[i].angle[0]) for i in indices]
    return sum(angles) / len(angles)
