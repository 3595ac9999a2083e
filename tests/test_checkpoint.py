"""Checkpoint round trip (weights_only) and rejection of corrupt or incompatible files."""

from __future__ import annotations

import pickle

import pytest
import torch

from tests.mosaic.test_mosaic import random_models
from torchmosaic.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_controllers,
    save_checkpoint,
)
from torchmosaic.mosaic import MosaicMixer


def _mixers():
    mosaic = MosaicMixer(random_models(7), smoothing=0.6, responsibility="conditional",
                         action_offset=[0.05, 1.5], action_scale=torch.tensor([0.5, 12.0]))
    single = MosaicMixer(random_models(8, sizes=((4, 3),)), smoothing=0.6)
    return mosaic, single


def _sequences(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(2, 25, generator=g, dtype=torch.float64)
    return s, s - 0.03, torch.randn(2, 25, 2, generator=g, dtype=torch.float64)


def test_round_trip(tmp_path):
    mosaic, single = _mixers()
    path = save_checkpoint(tmp_path / "checkpoint.pt", mosaic=mosaic, single=single,
                           config={"mixer": {"smoothing": 0.6}}, cycle_angle=1.7,
                           cluster_labels=torch.tensor([0, 1, 2]))
    # a plain torch.load with weights_only=True reads it: no pickled classes
    raw = torch.load(path, weights_only=True)
    assert raw["cycle_angle"] == 1.7 and raw["config"]["mixer"]["smoothing"] == 0.6
    checkpoint = load_checkpoint(path)
    controllers = load_controllers(path)
    assert set(controllers) == {"mosaic", "single", "hard_switch"}
    assert controllers["mosaic"].n_modules == 3 and controllers["single"].n_modules == 1
    assert controllers["hard_switch"].hard_switch and not controllers["mosaic"].hard_switch
    assert load_controllers(checkpoint)["mosaic"].responsibility == "conditional"
    s, sp, ap = _sequences()
    with torch.no_grad():
        for name, original in (("mosaic", mosaic), ("single", single),
                               ("hard_switch", mosaic.with_options(hard_switch=True))):
            a = original(s, sp, ap)
            b = controllers[name](s, sp, ap)
            torch.testing.assert_close(a.actions, b.actions, rtol=0, atol=0)
            torch.testing.assert_close(a.responsibilities, b.responsibilities, rtol=0, atol=0)
    # the online path of a loaded controller matches too
    loaded = controllers["mosaic"]
    mosaic.reset()
    loaded.reset()
    for n in range(10):
        x, y = mosaic.step(s[0, n], sp[0, n], ap[0, n]), loaded.step(s[0, n], sp[0, n], ap[0, n])
        torch.testing.assert_close(x[0], y[0], rtol=0, atol=0)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="torchmosaic.train"):
        load_checkpoint(tmp_path / "nope.pt")


def test_truncated_file_is_rejected(tmp_path):
    mosaic, single = _mixers()
    path = save_checkpoint(tmp_path / "checkpoint.pt", mosaic=mosaic, single=single)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value) and "retrain" in str(info.value)


def test_garbage_file_is_rejected(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"\x00not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="corrupt") as info:
        load_checkpoint(path)
    assert str(path) in str(info.value)


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": "torchmosaic-checkpoint", "payload": _Evil()}, path)
    with pytest.raises(CheckpointError, match="not a torchmosaic checkpoint") as info:
        load_checkpoint(path)
    message = str(info.value)
    assert str(path) in message and "must not be trusted" in message
    # none of torch's advice to run the file's code
    for advice in ("weights_only=False", "safe_globals", "allowlist", "allow-list"):
        assert advice not in message
    # a plain pickle is no checkpoint either
    path.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_foreign_and_incompatible_files(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    with pytest.raises(CheckpointError, match="not a torchmosaic checkpoint"):
        load_checkpoint(path)
    mosaic, single = _mixers()
    save_checkpoint(path, mosaic=mosaic, single=single)
    checkpoint = torch.load(path, weights_only=True)
    checkpoint["format_version"] = 99
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(path)
    checkpoint["format_version"] = 1
    checkpoint["controllers"]["mosaic"]["spec"]["modules"][0]["forward_components"] = 9
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointError, match="n_components") as info:
        load_controllers(path)
    message = str(info.value)
    assert str(path) in message and "parts disagree" in message
    assert "version" not in message           # same version: the parts, not the version
    # a dict from load_checkpoint names the file given as source
    with pytest.raises(CheckpointError, match="parts disagree") as info:
        load_controllers(torch.load(path, weights_only=True), source=path)
    assert str(path) in str(info.value)


def test_non_finite_parameters_are_rejected_at_load(tmp_path):
    mosaic, single = _mixers()
    path = save_checkpoint(tmp_path / "checkpoint.pt", mosaic=mosaic, single=single)
    checkpoint = torch.load(path, weights_only=True)
    state = checkpoint["controllers"]["mosaic"]["state_dict"]
    key = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[key] = state[key].clone()
    state[key].view(-1)[0] = float("nan")
    torch.save(checkpoint, path)
    with pytest.raises(CheckpointError, match="non-finite") as info:
        load_checkpoint(path)
    assert f"mosaic.{key} (1 NaN, 0 inf" in str(info.value) and str(path) in str(info.value)


def test_save_is_atomic(tmp_path, monkeypatch):
    mosaic, single = _mixers()
    path = save_checkpoint(tmp_path / "checkpoint.pt", mosaic=mosaic, single=single)
    before = path.read_bytes()

    def broken_save(obj, handle, *args, **kwargs):
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, mosaic=mosaic, single=single)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
    load_checkpoint(path)
