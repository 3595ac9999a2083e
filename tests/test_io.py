"""Atomic outputs: a failed write leaves the previous file intact and no temporary behind."""

import json
import os

import pytest

from torchmosaic._io import atomic_open, atomic_write_json, atomic_write_text
from torchmosaic.progress import bar, progress


def test_atomic_write_replaces_and_keeps_permissions(tmp_path):
    path = tmp_path / "sub" / "metrics.json"
    atomic_write_json(path, {"n_modules": 3})
    atomic_write_json(path, {"n_modules": 4})
    assert json.loads(path.read_text()) == {"n_modules": 4}
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]


def test_failed_write_keeps_previous_file(tmp_path):
    path = tmp_path / "checkpoint.txt"
    atomic_write_text(path, "old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_open(path, "w") as handle:
            handle.write("half-writ")
            raise RuntimeError("disk full")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.txt"]


def test_atomic_open_rejects_append_mode(tmp_path):
    with pytest.raises(ValueError, match="mode must be"):
        with atomic_open(tmp_path / "x", "a"):
            pass


def test_progress_disabled_is_passthrough():
    assert list(progress(range(3), enabled=False)) == [0, 1, 2]
    assert list(progress(range(3), enabled=True, desc="t")) == [0, 1, 2]
    with bar(2, enabled=False) as b:
        b.update(1)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_permissions_follow_the_umask_and_leave_it_unchanged(tmp_path, umask):
    """The umask is read (from /proc on Linux), not set to another value and restored."""
    from torchmosaic import _io

    previous = os.umask(umask)
    try:
        assert _io._current_umask() == umask
        with atomic_open(tmp_path / "a.txt") as handle:
            handle.write("x")
        assert os.umask(umask) == umask
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask
    finally:
        os.umask(previous)
