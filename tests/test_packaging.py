"""The built wheel: what it ships, and that an unpacked copy runs without the checkout.

(.ci/wheel goes further: it installs the wheel and its dependencies into a fresh venv and
runs the learning half of ``+exp=b4`` from an empty folder.)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: What a wheel is built from (a copy, so the build leaves nothing in the checkout).
SOURCES = ["pyproject.toml", "setup.py", "README.md", "torchmosaic", "conf", "assets"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    source = tmp_path_factory.mktemp("source")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so"))
        else:
            shutil.copy2(ROOT / name, source / name)
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(source), "--no-deps",
                    "--no-build-isolation", "--quiet", "-w", str(out)],
                   check=True, capture_output=True, timeout=600)
    (found,) = out.glob("torchmosaic-*.whl")
    return found


@pytest.mark.slow
def test_the_wheel_ships_configs_assets_and_the_kernel_source(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "torchmosaic/conf/config.yaml" in names
    assert "torchmosaic/csrc/dtw_kernel.cpp" in names
    assert "torchmosaic/csrc/online_step.cpp" in names
    # every file of the checkout's conf/ and assets/, and every module
    for folder in ("conf", "assets"):
        files = [p for p in (ROOT / folder).rglob("*") if p.is_file()]
        assert files
        for path in files:
            assert f"torchmosaic/{path.relative_to(ROOT).as_posix()}" in names, path
    for path in (ROOT / "torchmosaic").rglob("*.py"):
        assert path.relative_to(ROOT).as_posix() in names, path
    assert {"torchmosaic/assets/iiwa14.xml", "torchmosaic/assets/scene_bottle.xml"} <= names
    # nothing lands beside the package in site-packages
    assert {n.split("/")[0] for n in names} == {"torchmosaic", wheel.name.split("-")[0] + "-"
                                               + wheel.name.split("-")[1] + ".dist-info"}


@pytest.mark.slow
def test_an_unpacked_wheel_finds_its_own_configs_and_assets(wheel, tmp_path):
    """With the wheel's files alone on the path (no checkout), from an empty folder: the
    configs and MJCF files come from inside the package, and Hydra composes from there."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = ("import torchmosaic, torchmosaic._resources as r, torchmosaic.data.bottle as b\n"
            "from torchmosaic.robot.scene import ARM_FILE, SCENE_FILE\n"
            "print(torchmosaic.__file__, r.CONF_DIR, b.BOTTLE_DIR, ARM_FILE, SCENE_FILE)\n"
            "assert b.load_bottle('b4').name == 'b4'\n"
            "from torchmosaic.tasks.bottle.config import DataConfig\n"
            "from torchmosaic.tasks.bottle.demonstrations import data_hash\n"
            "print(data_hash(DataConfig()))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, check=True,
                         capture_output=True, text=True, timeout=120).stdout.split()
    package = site / "torchmosaic"
    from torchmosaic.tasks.bottle.config import DataConfig
    from torchmosaic.tasks.bottle.demonstrations import data_hash

    # the synthesized-data cache key reads the same bottle files in both layouts
    assert out.pop() == data_hash(DataConfig())
    assert out == [str(package / "__init__.py"), str(package / "conf"),
                   str(package / "conf" / "bottle"), str(package / "assets" / "iiwa14.xml"),
                   str(package / "assets" / "scene_bottle.xml")]
    proc = subprocess.run([sys.executable, "-m", "torchmosaic.train", "+exp=b4", "--cfg", "job"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "seal_torque" in proc.stdout and "name: b4" in proc.stdout
    assert sorted(p.name for p in work.iterdir()) == []
