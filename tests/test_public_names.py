"""The package's names: no package ``__init__`` re-exports a private name, and a public name
(a module's ``__all__``) means one thing wherever it appears."""

from __future__ import annotations

import ast
import collections
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "torchmosaic"
#: Names each runnable module defines for itself, one per module by design: ``main`` is the
#: ``python -m torchmosaic.<module>`` entry of train, evaluate, play and data.synthesize.
PER_MODULE = {"main"}


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_level(body):
    """The statements that run at import: the module's, and those under its top-level
    ``if`` / ``try`` / ``with`` (not the bodies of functions and classes)."""
    for node in body:
        yield node
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            continue
        for field in ("body", "orelse", "finalbody", "handlers"):
            inner = getattr(node, field, None)
            if isinstance(inner, list):
                yield from _module_level(inner)


def private_re_exports(source: str) -> list[str]:
    """The private names a package ``__init__``'s source imports at module level (under
    the name it binds or the name it imports) or lists in ``__all__``."""
    found = []
    for node in _module_level(ast.parse(source).body):
        if isinstance(node, ast.ImportFrom):
            found += [alias.name if _is_private(alias.name) else alias.asname
                      for alias in node.names
                      if _is_private(alias.name) or _is_private(alias.asname or "")]
        elif isinstance(node, ast.Import):
            found += [alias.asname for alias in node.names if _is_private(alias.asname or "")]
        elif isinstance(node, ast.Assign) and any(
                isinstance(target, ast.Name) and target.id == "__all__"
                for target in node.targets):
            found += [name for name in ast.literal_eval(node.value) if _is_private(name)]
    return found


def test_the_check_finds_a_private_re_export():
    source = ("from a.b import _hidden, shown\n"
              "from a.c import _x as public, y as _y\n"
              "import a.d as _d\n"
              "try:\n    from a.e import _late\nexcept ImportError:\n    pass\n"
              "def later():\n    from a.f import _inside  # a use, not a re-export\n"
              "__all__ = ['shown', '_listed']\n")
    assert private_re_exports(source) == ["_hidden", "_x", "_y", "_d", "_late", "_listed"]
    assert private_re_exports("from a._version import __version__\n") == []


def test_no_package_re_exports_a_private_name():
    """Callers import a private name from the module that defines it, never through a
    package's ``__init__``."""
    found = {str(path.relative_to(ROOT)): names for path in sorted(PACKAGE.rglob("__init__.py"))
             if (names := private_re_exports(path.read_text()))}
    assert found == {}, f"private names re-exported (import them from their module): {found}"


def _modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def clashing_names(modules: dict[str, object]) -> dict[str, list[str]]:
    """The public names (``__all__``) that mean different objects in different modules:
    name -> the modules, for each name with more than one object."""
    meanings = collections.defaultdict(dict)
    for name, module in modules.items():
        for public in getattr(module, "__all__", ()):
            meanings[public].setdefault(id(getattr(module, public)), []).append(name)
    return {public: sorted(m for group in objects.values() for m in group)
            for public, objects in sorted(meanings.items())
            if len(objects) > 1 and public not in PER_MODULE}


def test_the_check_finds_a_name_with_two_meanings():
    class Module:
        def __init__(self, **names):
            self.__dict__.update(names)
            self.__all__ = list(names)

    shared = object()
    modules = {"a": Module(Episode=tuple, Task=shared), "b": Module(Episode=object, Task=shared),
               "c": Module(main=len), "d": Module(main=abs)}
    assert clashing_names(modules) == {"Episode": ["a", "b"]}


def test_each_public_name_has_one_meaning():
    """A name in two modules' ``__all__`` is one object (a re-export), not two things."""
    modules = {name: importlib.import_module(name) for name in _modules()}
    clashes = clashing_names(modules)
    # the function and, once imported, its own module: the test below
    clashes.pop("synthesize", None)
    assert clashes == {}, f"public names with more than one meaning (rename one): {clashes}"


@pytest.mark.xfail(strict=True, raises=subprocess.CalledProcessError, reason=(
    "torchmosaic.data.synthesize (and torchmosaic.synthesize) give the submodule, not the "
    "function, where `torchmosaic.data.synthesize` the module was imported before the "
    "function's first use: the import system binds a submodule on its package, and "
    "data/__init__.py's lazy __getattr__ then never runs"))
def test_synthesize_means_the_function_whatever_the_import_order():
    code = ("from torchmosaic.data.synthesize import synthesize as function\n"
            "import torchmosaic, torchmosaic.data\n"
            "assert torchmosaic.data.synthesize is function, torchmosaic.data.synthesize\n"
            "assert torchmosaic.synthesize is function, torchmosaic.synthesize\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
