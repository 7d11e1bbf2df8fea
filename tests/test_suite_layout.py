"""The suite's own layout: what the tests share is in helpers.py and conftest.py, and no test
module imports another (a test module's helpers imported elsewhere drag its tests' imports and
fixtures along, and a rename breaks modules that never meant to depend on it)."""

from __future__ import annotations

import ast

from helpers import REPO

TESTS = REPO / "tests"


def _imported_modules(path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module.split(".")[0])
    return names


def test_no_test_module_imports_another():
    offenders = {
        path.name: sorted(m for m in _imported_modules(path) if m.startswith("test_"))
        for path in sorted(TESTS.glob("*.py"))
    }
    assert {k: v for k, v in offenders.items() if v} == {}
    # Subprocess scripts inside tests count too: a module's source that imports a test module.
    for path in sorted(TESTS.glob("*.py")):
        for line in path.read_text(encoding="utf-8").splitlines():
            stripped = line.strip()
            assert not stripped.startswith(("from test_", "import test_")), (path.name, line)


def test_the_project_paths_the_tests_share_are_defined_once():
    """REPO, SMOKE and REAL are helpers.py's: a module with its own copy of a path (39 had
    ``REPO = Path(__file__).resolve().parents[1]``) goes on pointing at the old place after a
    move."""
    shared = ("REPO", "SMOKE", "REAL")
    own = {}
    for path in sorted(TESTS.glob("test_*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in tree.body:
            if isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                own.update({f"{path.name}: {n}": 1 for n in names if n in shared})
    assert sorted(own) == []
