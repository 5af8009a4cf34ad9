"""docs/ARCHITECTURE.md's adapter table is the adapter as it is: every path in its first column
exists, every package of ``bop_toolkit_adapter/`` has a row, and every module is named -- a
top-level module in the first column, a package's modules (by name, in backticks) in its row.
A module added, moved or removed without its row fails here (tools/move_rooms.py rewrites the table)."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ADAPTER = REPO / "bop_toolkit_adapter"
SECTION = "## The adapter (`bop_toolkit_adapter/`)"


def adapter_rows() -> list[tuple[list[str], set[str]]]:
    """(first-column paths, every backticked token of the row) per row of the adapter table."""
    text = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    assert SECTION in text, f"docs/ARCHITECTURE.md has no section '{SECTION}'"
    rows, seen_table = [], False
    for line in text.split(SECTION, 1)[1].splitlines():
        if not line.startswith("|"):
            if seen_table:
                break
            continue
        seen_table = True
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] in ("room", "") or set(cells[0]) <= set("-: "):
            continue
        rows.append((re.findall(r"`([^`]+)`", cells[0]), set(re.findall(r"`([^`]+)`", line))))
    assert rows, "the adapter table has no rows"
    return rows


def packages() -> list[Path]:
    """Every package folder of the adapter (recursively), as a path relative to it ('run/', 'sim/mini/')."""
    return sorted(p.parent.relative_to(ADAPTER) for p in ADAPTER.rglob("__init__.py") if p.parent != ADAPTER)


def names_in(tokens: set[str], package: Path) -> set[str]:
    """Module names a row mentions: `name`, `name.py`, `name/`, or a path under the package."""
    out = set()
    prefix = package.as_posix() + "/" if package.parts else ""
    for tok in tokens:
        t = tok[len(prefix) :] if prefix and tok.startswith(prefix) else tok
        t = t.rstrip("/")
        out.add(t[:-3] if t.endswith(".py") else t)
    return out


def test_every_path_of_the_first_column_exists():
    missing = [p for first, _ in adapter_rows() for p in first if not (ADAPTER / p).exists()]
    assert not missing, f"docs/ARCHITECTURE.md names adapter paths that do not exist: {missing}"


def test_every_package_has_a_row_and_every_module_is_named():
    rows = adapter_rows()
    first_col = {p.rstrip("/") for first, _ in rows for p in first}
    no_row = [f"{p.as_posix()}/" for p in packages() if p.as_posix() not in first_col]
    assert not no_row, f"adapter packages without a row in docs/ARCHITECTURE.md: {no_row}"
    unnamed = []
    for module in sorted(ADAPTER.rglob("*.py")):
        if module.name == "__init__.py":
            continue
        rel = module.relative_to(ADAPTER)
        if rel.as_posix() in first_col or rel.with_suffix("").as_posix() in first_col:
            continue
        pkg = rel.parent
        pkg_rows = [toks for first, toks in rows if pkg.as_posix() in {p.rstrip("/") for p in first}]
        if not any(module.stem in names_in(toks, pkg) for toks in pkg_rows):
            unnamed.append(rel.as_posix())
    assert not unnamed, f"adapter modules docs/ARCHITECTURE.md does not name (in their package's row): {unnamed}"


def test_python_paths_named_in_the_table_exist():
    """A `something.py` anywhere in a row is a module of the row's package or of the adapter."""
    bad = []
    for first, toks in adapter_rows():
        bases = [ADAPTER] + [ADAPTER / p for p in first if p.endswith("/")]
        for tok in toks:
            if tok.endswith(".py") and not any((b / tok).is_file() for b in bases):
                bad.append(tok)
    assert not bad, f"docs/ARCHITECTURE.md's adapter table names Python files that do not exist: {bad}"
