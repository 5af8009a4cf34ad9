"""The method core (bop_oneviewall) imports nothing of the BOP adapter (bop_toolkit_adapter): every
module of the package is parsed with ast and every import statement is checked.

The single allowed exception is the lazy hand-over of ``python -m bop_oneviewall`` to the adapter's
command line (bop_oneviewall/__main__.py, inside ``main()``): the command lives in the adapter, and
``-m bop_oneviewall`` is the documented way to reach it; no module of the method imports it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import bop_oneviewall

PACKAGE = Path(bop_oneviewall.__file__).resolve().parent
ADAPTER = "bop_toolkit_adapter"
#: (module path relative to the package, imported module): the allowed upward imports, with why above
ALLOWED = {("__main__.py", "bop_toolkit_adapter.cli")}


def _imports(path: Path):
    """(line, imported module name, inside a function) of every import statement of a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    in_function = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, id(node) in in_function
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module, id(node) in in_function


def test_core_never_imports_the_adapter():
    modules = sorted(PACKAGE.rglob("*.py"))
    assert len(modules) > 20  # the whole package was found
    bad = []
    for path in modules:
        rel = path.relative_to(PACKAGE).as_posix()
        for line, name, lazy in _imports(path):
            if name == ADAPTER or name.startswith(ADAPTER + "."):
                if (rel, name) in ALLOWED and lazy:
                    continue
                bad.append(f"bop_oneviewall/{rel}:{line} imports {name}")
    assert not bad, "the method core must not import the BOP adapter:\n" + "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The check itself can fail: a module with an adapter import is reported."""
    p = tmp_path / "m.py"
    p.write_text(
        "import os\nfrom bop_toolkit_adapter.errors import BopInputError\n"
        "def f():\n    import bop_toolkit_adapter.cli\n"
    )
    found = [(line, name, lazy) for line, name, lazy in _imports(p) if name.startswith(ADAPTER)]
    assert found == [(2, "bop_toolkit_adapter.errors", False), (4, "bop_toolkit_adapter.cli", True)]


@pytest.mark.slow
def test_python_m_bop_oneviewall_reaches_the_adapter_cli():
    """The documented lazy hand-over works: ``python -m bop_oneviewall --help`` lists the sub-commands."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "bop_oneviewall", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "bop-oneviewall" in r.stdout and "run" in r.stdout and "train" in r.stdout
