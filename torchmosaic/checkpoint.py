"""Checkpoints: state dicts, config and versions only, loadable with ``weights_only=True``.

A checkpoint is a plain dict::

    {"format": "torchmosaic-checkpoint", "format_version": 1,
     "versions": {"torchmosaic": ..., "torch": ...},
     "config": {...},                  # the resolved run config (plain containers)
     "controllers": {"mosaic": {"spec": {...}, "state_dict": {...}},
                     "single": {...}},  # hard_switch reuses the mosaic models
     "cycle_angle": float,              # mean demonstrated turning angle per cycle (rad)
     ...}                               # anything else plain (metrics, cluster labels)

It holds no pickled classes, so :func:`load_checkpoint` can use ``torch.load(...,
weights_only=True)``, which never executes code from the file. Each controller's ``spec``
names its task (``spec["task"]``: state/action channel names, units, scales) and each
module's ``d_s`` and ``d_a``. A spec written before they existed, when the bottle was the only
task, is upgraded on load to the bottle's (``d_s = 1``, ``d_a = 2``): the one place that
knows the format's history.
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from torchmosaic._io import atomic_open
from torchmosaic._version import __version__
from torchmosaic.mosaic import MosaicMixer

__all__ = ["CheckpointError", "CheckpointNotFoundError", "save_checkpoint", "load_checkpoint", "load_controllers",
           "mixer_to_dict", "mixer_from_dict", "check_task", "FORMAT", "FORMAT_VERSION"]

FORMAT = "torchmosaic-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and the fix.

    Attributes
    ----------
    path : str or None
        The checkpoint file.
    fix : str or None
        What to do about it.
    """

    def __init__(self, message: str, *, path=None, fix: str | None = None):
        super().__init__(message)
        self.path = None if path is None else str(path)
        self.fix = fix


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """No file at the checkpoint path (also a :class:`FileNotFoundError`)."""

    def __init__(self, message: str, *, path=None, fix: str | None = None):
        CheckpointError.__init__(self, message, path=path, fix=fix)

    def __str__(self) -> str:
        return str(self.args[0])


def mixer_to_dict(mixer: MosaicMixer) -> dict:
    """``{"spec": plain dict, "state_dict": tensors}`` of a mixer."""
    state = {k: v.detach().cpu().clone() for k, v in mixer.state_dict().items()}
    return {"spec": mixer.spec(), "state_dict": state}


def _upgraded(spec: dict) -> dict:
    """``spec`` in the current format. A spec written before tasks existed (no ``task``, no
    module ``d_s``/``d_a``) comes from the only task there was then, the bottle (``d_s = 1``,
    ``d_a = 2``, :data:`torchmosaic.data.BOTTLE`); one with ``compensation_torque`` (before
    the task's action offset) offsets the bottle's first channel, the torque."""
    if "task" in spec and all("d_s" in m and "d_a" in m for m in spec["modules"]):
        return spec
    from torchmosaic.data.preprocess import BOTTLE

    spec = dict(spec)
    spec.setdefault("task", BOTTLE.spec())
    spec["modules"] = [{"d_s": BOTTLE.d_s, "d_a": BOTTLE.d_a, **m} for m in spec["modules"]]
    if "compensation_torque" in spec:
        torque = float(spec.pop("compensation_torque"))                   # N·m
        spec.setdefault("action_offset", [torque] + [0.0] * (BOTTLE.d_a - 1))
    return spec


def mixer_from_dict(entry: dict, **overrides) -> MosaicMixer:
    """Rebuild a mixer saved by :func:`mixer_to_dict` (``overrides`` change its options)."""
    mixer = MosaicMixer.from_spec(_upgraded(entry["spec"]), **overrides)
    mixer.load_state_dict(entry["state_dict"])
    return mixer


def save_checkpoint(path: str | os.PathLike, *, mosaic: MosaicMixer, single: MosaicMixer,
                    config: dict | None = None, cycle_angle: float | None = None,
                    **extra: Any) -> Path:
    """Write a checkpoint atomically (a crash never leaves a half-written file).

    Parameters
    ----------
    path : path-like
    mosaic : MosaicMixer
        The modular controller (``hard_switch`` is rebuilt from it in argmax mode).
    single : MosaicMixer
        The one-module baseline trained on all data.
    config : dict, optional
        The resolved run config as plain containers.
    cycle_angle : float, optional
        Mean demonstrated turning angle per cycle (rad), for the robot controller.
    **extra
        Further plain values (str, numbers, lists, dicts, tensors).
    """
    checkpoint = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "versions": {"torchmosaic": str(__version__), "torch": str(torch.__version__)},
        "config": config or {},
        "controllers": {"mosaic": mixer_to_dict(mosaic), "single": mixer_to_dict(single)},
        "cycle_angle": None if cycle_angle is None else float(cycle_angle),
        **extra,
    }
    checkpoint = _plain(checkpoint, "checkpoint")
    path = Path(path)
    with atomic_open(path, "wb") as handle:
        torch.save(checkpoint, handle)
    return path


def _plain(value: Any, where: str) -> Any:
    """Convert to what ``torch.load(weights_only=True)`` accepts (tensors, plain containers)."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return value
    if isinstance(value, dict):
        return {str(k) if not isinstance(k, int) else k: _plain(v, f"{where}[{k!r}]")
                for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "item") and getattr(value, "ndim", None) == 0:   # numpy scalars
        return value.item()
    if hasattr(value, "tolist"):                                       # numpy arrays
        return torch.as_tensor(value)
    raise TypeError(f"{where} is a {type(value).__name__}; a checkpoint holds only tensors, "
                    "numbers, strings, None, lists and dicts")


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a checkpoint with ``torch.load(weights_only=True)`` and check its format.

    Raises
    ------
    CheckpointNotFoundError
        No file at ``path`` (a :class:`FileNotFoundError` too).
    CheckpointError
        The file is truncated, corrupt, not a torchmosaic checkpoint (pickled objects
        included), from an incompatible format version, or holds non-finite parameters;
        the message names the file and the fix.
    """
    path = Path(path)
    train = "retrain with `python -m torchmosaic.train +exp=b4`"
    if not path.is_file():
        raise CheckpointNotFoundError(
            f"no checkpoint at {path}; train one with `python -m torchmosaic.train +exp=b4` "
            "(it writes <run dir>/checkpoint.pt)", path=path,
            fix=f"checkpoint=<run dir>/checkpoint.pt, or {train}")
    fix = f"{train}, or copy the file again"
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path} is truncated, corrupt or not written by torch.save "
                              f"(it is not a zip archive); {fix}", path=path, fix=fix)
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        # torch's own advice (allow-list the global, or weights_only=False) would run the
        # file's code; a torchmosaic checkpoint never needs either
        found = re.findall(r"GLOBAL ([\w.]+)", str(error))
        what = f" (it asks to import {found[0]})" if found else ""
        raise CheckpointError(
            f"{path} is not a torchmosaic checkpoint: it holds pickled Python objects{what}, "
            "which torchmosaic never writes. Loading such a file can run any code it "
            "contains, so it must not be trusted and was not loaded; use a checkpoint.pt "
            f"written by torchmosaic.train, or {train}", path=path,
            fix=f"use a checkpoint.pt written by torchmosaic.train, or {train}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as error:
        message = str(error).splitlines()[0] if str(error) else ""
        raise CheckpointError(f"{path} is truncated or corrupt ({type(error).__name__}: "
                              f"{message}); {fix}", path=path, fix=fix) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchmosaic checkpoint (no format tag "
                              f"{FORMAT!r}); {fix}", path=path, fix=fix)
    version = checkpoint.get("format_version")
    if version != FORMAT_VERSION:
        writer = checkpoint.get("versions", {}).get("torchmosaic", "unknown")
        raise CheckpointError(
            f"{path} has checkpoint format version {version}, this torchmosaic "
            f"({__version__}) reads version {FORMAT_VERSION}; retrain with this version or "
            f"install the torchmosaic version that wrote it ({writer})", path=path,
            fix=f"{train}, or pip install torchmosaic=={writer}")
    missing = [k for k in ("controllers", "config") if k not in checkpoint]
    if missing or not {"mosaic", "single"} <= set(checkpoint.get("controllers", {})):
        raise CheckpointError(f"{path} lacks {missing or 'the mosaic/single controllers'}; "
                              f"{fix}", path=path, fix=fix)
    _check_finite(checkpoint, path)
    return checkpoint


def _check_finite(checkpoint: dict, path: Path) -> None:
    """Raise :class:`CheckpointError` naming every parameter with NaN or inf values."""
    bad = []
    for name, entry in checkpoint["controllers"].items():
        state = entry.get("state_dict", {}) if isinstance(entry, dict) else {}
        for key, value in state.items():
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                n_nan = int(torch.isnan(value).sum())
                n_inf = int(torch.isinf(value).sum())
                if n_nan or n_inf:
                    bad.append(f"{name}.{key} ({n_nan} NaN, {n_inf} inf of {value.numel()})")
    if bad:
        listed = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        fix = "retrain with `python -m torchmosaic.train +exp=b4` (lower model.gradient_lr " \
              "if model.training=gradient diverged)"
        raise CheckpointError(
            f"{path} holds non-finite parameters: {listed}. A controller built from them "
            f"outputs NaN actions, so every robot episode would fail; {fix}", path=path,
            fix=fix)


def load_controllers(path_or_checkpoint: str | os.PathLike | dict, *,
                     source: str | os.PathLike | None = None) -> dict[str, MosaicMixer]:
    """The three controllers of a checkpoint.

    Parameters
    ----------
    path_or_checkpoint : path or dict
        A checkpoint file, or a dict returned by :func:`load_checkpoint`.
    source : path, optional
        The file a given dict was loaded from, for error messages.

    Returns
    -------
    dict
        ``"mosaic"``: the modular controller; ``"single"``: one module trained on all data;
        ``"hard_switch"``: the mosaic models with argmax responsibilities. All in eval mode
        and ``reset()``.
    """
    checkpoint = (path_or_checkpoint if isinstance(path_or_checkpoint, dict)
                  else load_checkpoint(path_or_checkpoint))
    if not isinstance(path_or_checkpoint, dict):
        source = path_or_checkpoint
    where = str(source) if source is not None else "the checkpoint passed to load_controllers"
    try:
        controllers = {
            "mosaic": mixer_from_dict(checkpoint["controllers"]["mosaic"]),
            "single": mixer_from_dict(checkpoint["controllers"]["single"]),
            "hard_switch": mixer_from_dict(checkpoint["controllers"]["mosaic"],
                                           hard_switch=True),
        }
    except (KeyError, RuntimeError, TypeError, ValueError) as error:
        writer = checkpoint.get("versions", {}).get("torchmosaic")
        version = ("" if writer in (None, __version__) else
                   f" It was written by torchmosaic {writer}, this is {__version__}.")
        fix = "retrain with `python -m torchmosaic.train +exp=b4`"
        detail = str(error).splitlines()[0] if str(error) else ""
        raise CheckpointError(
            f"{where}: the file's parts disagree: a controller's 'spec' (the model sizes) "
            f"does not fit its 'state_dict' (the saved tensors) ({type(error).__name__}: "
            f"{detail}). torchmosaic.train writes both together, so the file was edited or "
            f"put together from different checkpoints.{version} {fix}", path=source,
            fix=fix) from None
    for mixer in controllers.values():
        mixer.eval()
        mixer.reset()
    return controllers


def check_task(controllers: dict, task, source=None, *, fix: str | None = None) -> None:
    """Raise a :class:`CheckpointError` unless every controller has the channels of ``task``.

    Parameters
    ----------
    controllers : dict of str to MosaicMixer
        As :func:`load_controllers` returns them.
    task : Task
        The task the caller runs (its state and action channel names must match).
    source : path, optional
        The checkpoint file, for the message.
    fix : str, optional
        What to pass instead.
    """
    for name, mixer in controllers.items():
        have = mixer.task
        if (have.state_names, have.action_names) != (task.state_names, task.action_names):
            raise CheckpointError(
                f"controller {name!r} was trained on the task {have.name!r} (states "
                f"{list(have.state_names)}, actions {list(have.action_names)}); this runs "
                f"the {task.name} task (states {list(task.state_names)}, actions "
                f"{list(task.action_names)})", path=source,
                fix=fix or f"pass a checkpoint of a {task.name} run")
