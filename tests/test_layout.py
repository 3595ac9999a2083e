"""The import rules of the layout (STYLE.md "The shape of the house"), read from the source.

Every ``import`` statement counts, the ones inside functions too: a lazy import is still a
dependency. The layer order is the list ``LAYERS`` below, and README.md states it.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "torchmosaic"
ENTRY_POINTS = {"torchmosaic.train", "torchmosaic.evaluate", "torchmosaic.play"}
HYDRA_GLUE = "torchmosaic._hydra"

#: The layers, lowest first. A module imports modules of its own layer and of the layers
#: before it, never of one after it. From "data" on, this is README.md's "The dependencies
#: point one way: data -> dtw/cluster -> gmm -> mosaic -> tasks -> robot -> entry points";
#: below data, what every layer may use: the helpers, and the config schemas (plain
#: dataclasses that any layer may be given, as ``learn(episodes, task, cfg)`` is).
LAYERS = ["helpers", "data", "dtw/cluster", "gmm", "mosaic", "tasks", "robot", "entry points"]

#: Each module's layer. ``"pkg.*"`` covers the package and every module in it; a plain name
#: is that one module. A module of torchmosaic that no entry covers fails
#: test_every_module_has_a_layer (add it here, in the layer it belongs to).
LAYER_OF = {
    "torchmosaic._io": "helpers",                # atomic writes
    "torchmosaic._resources": "helpers",         # conf/ and assets/ as package data
    "torchmosaic._version": "helpers",
    "torchmosaic.progress": "helpers",           # progress bars and logging
    "torchmosaic.task": "helpers",               # Task: the state and action channels
    # the dataclass schemas of every stage and validate(): read by the learning stages and
    # the entry points, so they sit with the stages (the robot's schema is plain dataclasses
    # without MuJoCo, composed into the run's config)
    "torchmosaic._config": "tasks",              # the shared nodes, below the plug-ins
    "torchmosaic.config": "tasks",               # the shared nodes and the plug-ins' (above them)
    "torchmosaic.robot.config": "tasks",
    "torchmosaic.data.*": "data",
    "torchmosaic.dtw": "dtw/cluster",
    "torchmosaic._ext": "helpers",               # the C++ kernels (DTW, the online step), built at run time
    "torchmosaic.distributed": "dtw/cluster",    # dtw's pairwise tiles on Dask
    "torchmosaic.cluster": "dtw/cluster",
    "torchmosaic.gmm.*": "gmm",
    "torchmosaic.mosaic.*": "mosaic",
    "torchmosaic.checkpoint": "mosaic",          # the mixers' save/load (tasks and robot read it)
    "torchmosaic.pipeline": "tasks",             # the learning stages every task shares
    "torchmosaic.figures": "tasks",              # the figures every task shares
    "torchmosaic.tasks.*": "tasks",              # the task plug-ins: bottle, lasa
    "torchmosaic": "tasks",                      # the package root: re-exports of the layers below
    "torchmosaic.robot.*": "robot",
    "torchmosaic.train": "entry points",
    "torchmosaic.evaluate": "entry points",
    "torchmosaic.play": "entry points",
    "torchmosaic._hydra": "entry points",        # their Hydra glue
    "torchmosaic.cli": "entry points",           # their shared error handling and exit codes
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str) -> set[str]:
    """Every module ``name`` imports (absolute names; ``from a import b`` gives ``a`` and,
    where ``a.b`` is a module, ``a.b``)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    # imports under ``if TYPE_CHECKING:`` never run: they are annotations, not dependencies
    typing_only = {id(n) for block in ast.walk(tree)
                   if isinstance(block, ast.If) and ast.unparse(block.test).endswith("TYPE_CHECKING")
                   for stmt in block.body for n in ast.walk(stmt)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names
                         if f"{module}.{alias.name}" in MODULES)
    return found


IMPORTS = {name: _imports(name) for name in MODULES}


def _importers(top_level: str) -> set[str]:
    return {name for name, found in IMPORTS.items()
            if any(m == top_level or m.startswith(top_level + ".") for m in found)}


def _covers(key: str, name: str) -> bool:
    """Whether the ``LAYER_OF`` entry ``key`` covers module ``name``."""
    if key.endswith(".*"):
        return name == key[:-2] or name.startswith(key[:-1])
    return name == key


def layer_of(name: str) -> str | None:
    """The layer of module ``name`` in ``LAYER_OF`` (the longest entry that covers it), or
    None where none does."""
    covering = [key for key in LAYER_OF if _covers(key, name)]
    return LAYER_OF[max(covering, key=len)] if covering else None


def upward_imports(imports: dict[str, set[str]]) -> list[str]:
    """Each import of a module of a higher layer, as ``"a (layer) -> b (layer)"``.

    ``imports`` maps a module to what it imports (``IMPORTS``); modules without a layer
    are left to test_every_module_has_a_layer."""
    rank = {layer: n for n, layer in enumerate(LAYERS)}
    found = []
    for name, targets in sorted(imports.items()):
        own = layer_of(name)
        for target in sorted(targets):
            other = layer_of(target) if target in MODULES else None
            if own is not None and other is not None and rank[other] > rank[own]:
                found.append(f"{name} ({own}) -> {target} ({other})")
    return found


def test_the_parser_sees_the_imports_it_checks():
    # the rules below are only as good as this parser: it must see lazy and relative imports
    assert "torchmosaic.tasks.bottle.figures" in IMPORTS["torchmosaic.tasks.bottle"]  # lazy
    assert "torchmosaic.data.recording" in IMPORTS["torchmosaic.data.preprocess"]  # relative
    assert "torchmosaic.figures" in IMPORTS["torchmosaic.train"]   # from torchmosaic import x
    assert "mujoco" in IMPORTS["torchmosaic.robot.scene"]
    assert ENTRY_POINTS <= set(MODULES) and HYDRA_GLUE in MODULES


def test_every_module_has_a_layer():
    assert set(LAYER_OF.values()) <= set(LAYERS)
    missing = sorted(name for name in MODULES if layer_of(name) is None)
    assert not missing, (f"{missing} have no layer: add each to LAYER_OF in "
                         "tests/test_layout.py, in the layer it belongs to (LAYERS)")
    stale = sorted(key for key in LAYER_OF if not any(_covers(key, name) for name in MODULES))
    assert not stale, f"{stale} in LAYER_OF (tests/test_layout.py) name no module: remove them"


def test_the_layer_check_finds_an_upward_import():
    # the check itself: a GMM file that imports the robot is found, a downward import is not
    planted = {"torchmosaic.gmm.em": {"torchmosaic.robot.scene", "torchmosaic.progress"},
               "torchmosaic.robot.scene": {"torchmosaic.gmm.em"}}
    assert upward_imports(planted) == [
        "torchmosaic.gmm.em (gmm) -> torchmosaic.robot.scene (robot)"]
    assert layer_of("torchmosaic.gmm") == layer_of("torchmosaic.gmm.em") == "gmm"
    assert layer_of("torchmosaic") == "tasks" and layer_of("torchmosaic.dtw") == "dtw/cluster"
    assert layer_of("torchmosaic.nothing_here") is None


def test_no_module_imports_a_higher_layer():
    """No module imports a module of a layer after its own (README.md's order, LAYERS)."""
    found = upward_imports(IMPORTS)
    assert not found, "imports against the layer order:\n" + "\n".join(found)


def test_readme_states_the_layer_order_of_this_file():
    import re

    text = " ".join((ROOT / "README.md").read_text().split())
    claim = re.search(r"The dependencies point one way: ([\w/ ->]+?) \(", text)
    assert claim, "README.md lost its sentence 'The dependencies point one way: ... ('"
    stated = [layer.strip() for layer in claim.group(1).split("->")]
    assert stated == LAYERS[LAYERS.index("data"):], stated


def test_no_entry_point_imports_another():
    for name in ENTRY_POINTS:
        assert not IMPORTS[name] & (ENTRY_POINTS - {name}), name


def test_no_module_imports_an_entry_point():
    assert not {name for name in MODULES if IMPORTS[name] & (ENTRY_POINTS - {name})}


def test_no_import_cycles():
    """No two files import each other, directly or through others (Tarjan's SCCs)."""
    graph = {name: {m for m in found if m in MODULES and m != name}
             for name, found in IMPORTS.items()}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_package_root_and_checkpoint_do_not_import_each_other():
    assert "torchmosaic.checkpoint" in IMPORTS["torchmosaic"]     # the re-export
    assert "torchmosaic" not in IMPORTS["torchmosaic.checkpoint"]


def test_only_the_entry_points_and_the_hydra_module_import_hydra():
    allowed = ENTRY_POINTS | {HYDRA_GLUE}
    assert _importers("hydra") <= allowed
    assert _importers("omegaconf") <= allowed
    # the schemas are registered in one place
    assert {name for name, found in IMPORTS.items()
            if "hydra.core.config_store" in found} == {HYDRA_GLUE}


@pytest.mark.parametrize("library", ["mujoco", "pytorch_kinematics"])
def test_simulator_libraries_are_imported_only_under_robot(library):
    outside = {name for name in _importers(library)
               if not name.startswith("torchmosaic.robot.")}
    assert outside == set()


def test_every_entry_point_uses_the_shipped_config_folder():
    for name in ENTRY_POINTS:
        mains = [node for node in ast.walk(ast.parse(MODULES[name].read_text()))
                 if isinstance(node, ast.Call) and ast.unparse(node.func) == "hydra.main"]
        assert len(mains) == 1, name
        keywords = {k.arg: ast.unparse(k.value) for k in mains[0].keywords}
        assert keywords["config_path"] == "CONFIG_PATH", name


@pytest.mark.parametrize("entry_point", sorted(ENTRY_POINTS))
def test_importing_one_entry_point_loads_no_other_and_no_simulator(entry_point):
    """The same rules at run time: what ``import torchmosaic.<app>`` really loads."""
    unwanted = sorted(ENTRY_POINTS - {entry_point}) + ["mujoco", "pytorch_kinematics"]
    code = (f"import sys, {entry_point}\n"
            f"loaded = [m for m in {unwanted!r} if m in sys.modules]\n"
            "assert not loaded, loaded\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_the_package_loads_neither_hydra_nor_the_simulator():
    code = ("import sys, torchmosaic\n"
            "loaded = [m for m in ('hydra', 'omegaconf', 'mujoco') if m in sys.modules]\n"
            "assert not loaded, loaded\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
