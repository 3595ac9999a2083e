"""The declared dependency range is the tested one (issue 17).

- every requirement of pyproject.toml (runtime and the ``dev`` extra) has a lower bound, and
  ``.ci/oldest_constraints.py`` pins exactly those (derived here independently, with
  ``packaging``): the oldest-version CI cannot drift from pyproject.toml;
- inside the oldest-version venv (``.ci/oldest`` sets ``TORCHMOSAIC_OLDEST`` to its
  constraints file), every installed version is the lower bound;
- ``constraints.txt``, the exact set behind README's figures, lies inside the declared range.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
GENERATOR = ROOT / ".ci" / "oldest_constraints.py"
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
RUNTIME = [Requirement(r) for r in PROJECT["dependencies"]]
DEV = [Requirement(r) for r in PROJECT["optional-dependencies"]["dev"]]
#: The dev tools .ci/oldest installs for its smoke set (at their lower bounds too).
SMOKE_DEV = {"pytest", "hypothesis", "packaging", "scikit-learn", "gmr", "tslearn",
             "dtaidistance"}


def _lower(requirement: Requirement) -> str:
    bounds = [s.version for s in requirement.specifier if s.operator in (">=", "==")]
    assert len(bounds) == 1, f"{requirement} needs exactly one lower bound (>=X or ==X)"
    return bounds[0]


def _pins(text: str) -> dict[str, str]:
    pins = {}
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[canonicalize_name(name)] = version
    return pins


def _generate(pyproject: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GENERATOR), str(pyproject)],
                          capture_output=True, text=True, timeout=60)


def test_every_requirement_has_one_lower_bound_inside_its_range():
    for requirement in RUNTIME + DEV:
        version = Version(_lower(requirement))
        assert not version.is_prerelease, requirement
        assert requirement.specifier.contains(version), requirement


def test_the_oldest_constraints_are_the_lower_bounds():
    out = _generate(ROOT / "pyproject.toml")
    assert out.returncode == 0, out.stderr
    expected = {canonicalize_name(r.name): _lower(r) for r in RUNTIME + DEV}
    assert _pins(out.stdout) == expected
    assert expected["torch"] == "2.13"  # the oldest CPU build CI can install


def test_the_generator_refuses_a_requirement_without_a_lower_bound(tmp_path):
    project = tmp_path / "pyproject.toml"
    text = (ROOT / "pyproject.toml").read_text()
    project.write_text(text.replace('"tqdm>=4.60"', '"tqdm"'))
    assert '"tqdm"' in project.read_text()
    out = _generate(project)
    assert out.returncode != 0 and "tqdm" in out.stderr


@pytest.mark.skipif(not os.environ.get("TORCHMOSAIC_OLDEST"),
                    reason="only inside .ci/oldest's venv (TORCHMOSAIC_OLDEST)")
def test_the_oldest_venv_holds_exactly_the_lower_bounds():
    used = _pins(Path(os.environ["TORCHMOSAIC_OLDEST"]).read_text())
    assert used == _pins(_generate(ROOT / "pyproject.toml").stdout)
    checked = [r for r in RUNTIME] + [r for r in DEV if canonicalize_name(r.name) in SMOKE_DEV]
    assert len(checked) == len(RUNTIME) + len(SMOKE_DEV)
    wrong = {}
    for requirement in checked:
        installed = metadata.version(requirement.name)
        # "==2.13" admits 2.13.0 and its local builds (2.13.0+cpu), as pip does
        if not SpecifierSet(f"=={_lower(requirement)}").contains(installed):
            wrong[requirement.name] = (installed, _lower(requirement))
    assert wrong == {}


def test_the_exact_set_behind_the_figures_lies_in_the_declared_range():
    pins = _pins((ROOT / "constraints.txt").read_text())
    assert "torchmosaic" not in pins
    for requirement in RUNTIME + DEV:
        name = canonicalize_name(requirement.name)
        assert name in pins, f"constraints.txt lacks {name}"
        assert requirement.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt pins {name}=={pins[name]}, outside pyproject's {requirement}")


def test_requires_python_admits_the_python_that_tests_run_on():
    assert SpecifierSet(PROJECT["requires-python"]).contains(
        ".".join(map(str, sys.version_info[:3])))
