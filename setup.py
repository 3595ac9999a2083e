"""Packaging that pyproject.toml cannot say: ship the top-level ``conf/`` and ``assets/``.

The repository keeps the Hydra configs and the MJCF files at its top level. The wheel
carries them inside the package, as ``torchmosaic/conf`` and ``torchmosaic/assets``
(``torchmosaic._resources`` finds either layout). Everything else is in pyproject.toml.

Every folder under them is named as a package of its own (``torchmosaic.conf.mixer``,
...), and so is ``torchmosaic.csrc``: setuptools sees such folders as importable and warns,
once per folder, when a data folder is left out of ``packages``.
"""

from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).parent
DATA = {"torchmosaic.conf": ("conf", "*.yaml"), "torchmosaic.assets": ("assets", "*.xml")}

packages = find_packages(include=["torchmosaic", "torchmosaic.*"]) + ["torchmosaic.csrc"]
package_dir = {}
package_data = {"torchmosaic.csrc": ["*.cpp", "*.h"]}     # the DTW kernel builds at run time
for name, (folder, pattern) in DATA.items():
    for sub in [ROOT / folder, *sorted(p for p in (ROOT / folder).rglob("*") if p.is_dir())]:
        rel = sub.relative_to(ROOT).as_posix()
        package = ".".join([name, *sub.relative_to(ROOT / folder).parts])
        packages.append(package)
        package_dir[package] = rel
        package_data[package] = [pattern]

setup(packages=packages, package_dir=package_dir, package_data=package_data)
