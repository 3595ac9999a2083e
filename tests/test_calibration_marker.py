"""The ``calibration`` marker (pyproject.toml, docs/calibration.md): every test that asserts
Table 2's cluster sizes carries it, and each marked test says, in a comment just above it,
what it locks."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent
#: Table 2's cluster sizes, as the tests write them
TABLE2_SIZES = "[3, 24, 57]"


def _marked(function: ast.FunctionDef) -> bool:
    return any(ast.unparse(d) == "pytest.mark.calibration" for d in function.decorator_list)


def calibration_problems(source: str, name: str = "<test>") -> list[str]:
    """A test asserting Table 2's sizes without the marker, and a marked test without its
    ``# calibration: ...`` comment on the line above its decorators."""
    lines = source.splitlines()
    problems = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.FunctionDef) and node.name.startswith("test_")):
            continue
        body = ast.get_source_segment(source, node) or ""
        if TABLE2_SIZES in body and not _marked(node):
            problems.append(f"{name}::{node.name} asserts Table 2's sizes without "
                            "@pytest.mark.calibration")
        if _marked(node):
            first = min([d.lineno for d in node.decorator_list] + [node.lineno])
            if first < 2 or not lines[first - 2].startswith("# calibration: "):
                problems.append(f"{name}::{node.name} is marked without a '# calibration: "
                                "what it locks (docs/calibration.md)' line above it")
    return problems


def test_the_check_finds_an_unmarked_and_an_unexplained_test():
    source = ("def test_sizes():\n    assert sizes == [3, 24, 57]\n\n\n"
              "@pytest.mark.calibration\ndef test_marked():\n    pass\n\n\n"
              "# calibration: Table 2 (docs/calibration.md)\n@pytest.mark.calibration\n"
              "@pytest.mark.slow\ndef test_fine():\n    assert sizes == [3, 24, 57]\n")
    assert calibration_problems(source) == [
        "<test>::test_sizes asserts Table 2's sizes without @pytest.mark.calibration",
        "<test>::test_marked is marked without a '# calibration: what it locks "
        "(docs/calibration.md)' line above it"]


def test_calibrated_tests_are_marked_and_say_what_they_lock():
    problems = [problem for path in sorted(TESTS.rglob("test_*.py")) if path != Path(__file__)
                for problem in calibration_problems(path.read_text(),
                                                    str(path.relative_to(TESTS.parent)))]
    assert problems == []
