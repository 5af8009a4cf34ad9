#!/usr/bin/env python3
"""Rooms by job: move the flat modules of ``bop_toolkit_adapter/`` into rooms and rewrite every
reference to them, in whatever tree it runs in (deterministic: the same tree gives the same result).

    python tools/move_rooms.py [--root .] [--dry-run] [--no-git]

What it does, in this order:

1. ``git mv`` each module of :data:`MOVES` (a module missing from the tree is reported and left
   out; a target that exists already stops the script before anything moved). New rooms get an
   ``__init__.py`` whose docstring says what lives there (:data:`ROOM_DOCS`).
2. Rewrites the imports of every Python file under the package, ``tests/``, ``benchmarks/``,
   ``results/``, ``experiments/`` and ``tools/``: relative imports inside the package are resolved
   against the module's old place and written again relative to its new place;
   ``from bop_toolkit_adapter import x`` of a moved module becomes ``from <its room> import x``
   (``as x`` added where the file name changed: ``from bop_toolkit_adapter.eval import driver as
   eval_driver``, so the code that uses it reads the same).
3. Rewrites dotted names (``bop_toolkit_adapter.eval_driver`` -> ``bop_toolkit_adapter.eval.driver``:
   imports, ``python -m``, monkeypatch targets, the CLI's sub-command table, docstrings) and paths
   (``bop_toolkit_adapter/dataset.py`` -> ``bop_toolkit_adapter/formats/dataset.py``) in those Python
   files and in the Makefile, README.md, docs/*.md, pyproject.toml, .pre-commit-config.yaml and .ci/.
   CHANGELOG.md (history) and generated results (``results/**/*.md``, ``*.json``) are left as written.
4. Writes the rows of docs/ARCHITECTURE.md's adapter table for the rooms it makes (:data:`ADAPTER_ROWS`,
   every module named), keeps the other rows, lists the moved modules in eval/__init__.py's
   docstring, and adds a CHANGELOG entry.
5. Runs ruff on the rewritten Python files (import order, format), when the project's ruff is there.

Nothing is re-exported from the old places: after it, the old names do not exist.
``tests/test_architecture.py`` checks the table against the tree, before and after.
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
import textwrap
from pathlib import Path

PKG = "bop_toolkit_adapter"

#: old module (dotted, relative to the package) -> new module; a package moves with all it holds
MOVES: dict[str, str] = {
    # readers and formats: BOP files in, the CSV out
    "bop_files": "formats.bop_files",
    "checks": "formats.checks",
    "dataset": "formats.dataset",
    "dataset_catalog": "formats.dataset_catalog",
    "detections": "formats.detections",
    "models": "formats.models",
    "rle": "formats.rle",
    "submission": "formats.submission",
    # the reference view of each object
    "references": "references.provider",
    "reference_frames": "references.frames",
    "rendered_reference": "references.rendered",
    "onboarding": "references.onboarding",
    # what makes a run (and an eval) one you can stand behind
    "fingerprint": "integrity.fingerprint",
    "runcache": "integrity.runcache",
    "runlock": "integrity.runlock",
    "outpath": "integrity.outpath",
    "interrupt": "integrity.interrupt",
    "skips": "integrity.skips",
    # simulators: mini-splits and simulated detections
    "detection_sim": "sim.detection_sim",
    "detection_seg": "sim.detection_seg",
    "mini": "sim.mini",
    # scoring: one room, the facade eval.api is its entry point
    "evaluate": "eval.api",
    "eval_bop24": "eval.bop24",
    "eval_driver": "eval.driver",
    "eval_all": "eval.all_datasets",
    "overlays": "eval.overlays",
}

ROOM_DOCS: dict[str, str] = {
    "formats": '"""Readers and formats: a BOP dataset root (``dataset``, ``dataset_catalog``, ``models``,\n'
    "``bop_files``, ``checks``), detection files (``detections``, ``rle``) and the CSV submission\n"
    '(``submission``: writer, reader, checker). Every read error names the file and the field."""\n',
    "references": '"""The reference view of each object: ``frames`` (a reference frame and its readers),\n'
    "``rendered`` (a rendered CAD view), ``provider`` (the ``ReferenceProvider`` behind\n"
    '``--references``), ``onboarding`` (the BOP-H3 onboarding picker)."""\n',
    "integrity": '"""What makes a run (and an eval) one you can stand behind: ``runlock`` (one run per\n'
    "``--out``), ``runcache`` (the tolerant ``.jsonl`` cache), ``fingerprint`` (what decides a run's\n"
    "results), ``outpath`` (the ``--out`` checks), ``interrupt`` (SIGTERM as Ctrl-C), ``skips`` (typed\n"
    'skip reasons)."""\n',
    "sim": '"""Simulators: ``mini`` (the deterministic mini-splits, BOP and BOP-H3 layouts) and\n'
    "``detection_sim`` (simulated CNOS-like detections), ``detection_seg`` (proposals segmented from the\n"
    'real RGB by GrabCut from noisy boxes)."""\n',
}

#: the rows of docs/ARCHITECTURE.md's adapter table for the rooms made here (first column: paths under
#: the package; job); the rows of run/, engine/, metrics/ and any other room are kept as written
ADAPTER_ROWS: list[tuple[str, str]] = [
    (
        "`formats/`",
        "readers and formats: `dataset` (`BopDataset` / `Scene`: a BOP root, targets, models, scenes; depth "
        "scale from `scene_camera.json` or `camera.json`), `dataset_catalog` (the parameters of every dataset"
        " the toolkit knows), `detections` (CNOS / SAM-6D JSON -> `Detection`, per-entry validation), `rle` "
        "(COCO run-length masks), `models` (PLY meshes, `models_info.json`), `bop_files` (small readers whose"
        " errors name file and field), `checks` (camera intrinsics), `submission` (the BOP CSV: writer, "
        "reader, checker, `bop-oneviewall check`)",
    ),
    (
        "`references/`",
        "the reference view of each object: `frames` (a reference frame, single-frame folder or BOP frame), "
        "`rendered` (a rendered CAD view), `provider` (the `ReferenceProvider`: `folder`, `file`, `auto`, "
        "`rendered`, `onboarding`), `onboarding` (the BOP-H3 onboarding picker)",
    ),
    (
        "`integrity/`",
        "`runlock` (one run per `--out`), `runcache` (the `.jsonl` cache, tolerant reading), `fingerprint` "
        "(what decides a run's results: code, config, input hashes), `outpath` (the `--out` checks), "
        "`interrupt` (SIGTERM as Ctrl-C), `skips` (`Skip`, `SkipReason`)",
    ),
    (
        "`eval/`",
        "scoring: `api` the entry point (`evaluate`, outputs, the `eval` command's parser); BOP19 in stages "
        "`selection` -> `pose_errors` / `vsd_stage` (in `parallel` workers) -> `scoring` -> `report` (`core` "
        "runs them, `constants`, `args`, `publish` the staged outputs, `oracle` the best-of-K of a CSV); "
        "`bop24` (the BOP 2024 6D-detection "
        "mAP, `eval --task bop24`); `cli` (the `eval` command); `driver` (`make eval`: check the inputs, run,"
        " score, overlays, `eval.md`); `overlays`{all_datasets}",
    ),
    (
        "`sim/`",
        "simulators: `mini/` (the deterministic mini-splits, BOP and BOP-H3 layouts), `detection_sim` "
        "(simulated CNOS-like detections), `detection_seg` (proposals segmented from the real RGB by GrabCut "
        "from noisy boxes)",
    ),
    (
        "`sim/mini/`",
        "the mini-split generator: `generate` (the split), `scene`, `meshes`, `render`, `sensor` (noise), "
        "`files` (BOP files), `h3` (the BOP-H3 layout), `layouts` (gray, tif, primesense, multi-scene, the "
        "toolkit-named sets), "
        "`simulated_detections`, `constants`, `cli` "
        "(`bop-oneviewall make-mini`)",
    ),
    (
        "`regress.py`, `cli.py`, `errors.py`",
        "`make regress`; the `bop-oneviewall` command; `BopInputError` (the core's)",
    ),
]

#: the order of the adapter table's rows
ROOM_ORDER = ["formats", "references", "run", "integrity", "engine", "metrics", "eval", "sim"]
PY_DIRS = (PKG, "tests", "benchmarks", "results", "experiments", "tools")
TEXT_FILES = ("Makefile", "README.md", "pyproject.toml", ".pre-commit-config.yaml")
TEXT_GLOBS = ("docs/*.md", ".ci/*")


def changelog_entry(moves: dict[str, str]) -> str:
    """The CHANGELOG line of this move: its rooms and the modules whose file name changed."""
    rooms = sorted({new.split(".")[0] for new in moves.values()})
    renamed = [f"`{o}` -> `{n}`" for o, n in moves.items() if o.rsplit(".", 1)[-1] != n.rsplit(".", 1)[-1]]
    text = (
        "- **Rooms by job** (`tools/move_rooms.py`): the adapter's flat modules moved into "
        + ", ".join(f"`{r}/`" for r in rooms)
        + (" (renamed: " + ", ".join(renamed) + ")" if renamed else "")
        + "; every import rewritten, no alias left at the old places; docs/ARCHITECTURE.md's table follows."
    )
    return "\n".join(textwrap.wrap(text, 100, subsequent_indent="  ", break_on_hyphens=False)) + "\n"


def module_path(root: Path, dotted: str) -> Path | None:
    """The file or folder of ``PKG.dotted`` in ``root`` (None: not there)."""
    base = root / PKG / Path(*dotted.split("."))
    if (base / "__init__.py").is_file():
        return base
    f = base.with_suffix(".py")
    return f if f.is_file() else None


def map_module(name: str, moves: dict[str, str]) -> str:
    """An absolute dotted module name after the move (longest moved prefix wins)."""
    if name != PKG and not name.startswith(PKG + "."):
        return name
    rel = name[len(PKG) + 1 :]
    parts = rel.split(".") if rel else []
    for n in range(len(parts), 0, -1):
        head = ".".join(parts[:n])
        if head in moves:
            return ".".join([PKG, moves[head], *parts[n:]])
    return name


def module_name_of(root: Path, path: Path) -> str | None:
    """Dotted name of a Python file of the package (``pkg/x/__init__.py`` -> ``pkg.x``)."""
    rel = path.relative_to(root)
    if rel.parts[0] != PKG:
        return None
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve_relative(current_module: str, is_pkg: bool, level: int, module: str | None) -> str:
    base = current_module.split(".")
    if not is_pkg:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def relative_from(new_current: str, new_is_pkg: bool, target: str) -> tuple[int, str]:
    """(level, module) of a relative import of ``target`` written in module ``new_current``."""
    here = new_current.split(".")
    if not new_is_pkg:
        here = here[:-1]
    tgt = target.split(".")
    common = 0
    while common < min(len(here), len(tgt)) and here[common] == tgt[common]:
        common += 1
    level = len(here) - common + 1
    return level, ".".join(tgt[common:])


def render_from(level: int, module: str, names: list[tuple[str, str | None]], indent: str, comment: str) -> str:
    """One ``from ... import ...`` statement (wrapped in parentheses past 120 characters)."""
    mod = "." * level + module
    items = [n if a is None else f"{n} as {a}" for n, a in names]
    tail = f"  {comment}" if comment else ""
    line = f"{indent}from {mod} import {', '.join(items)}"
    if len(line) + len(tail) > 120 and len(items) > 1:
        body = "".join(f"{indent}    {it},\n" for it in items)
        return f"{indent}from {mod} import ({tail}\n{body}{indent})\n"
    return line + tail + "\n"


class Rewriter:
    def __init__(self, root: Path, moves: dict[str, str]):
        self.root = root
        self.moves = moves
        # every module of the old tree, to tell "from pkg import submodule" from "import a name"
        self.old_modules = set()
        for p in sorted((root / PKG).rglob("*.py")):
            m = module_name_of(root, p)
            if m:
                self.old_modules.add(m)

    def is_old_module(self, dotted: str) -> bool:
        return dotted in self.old_modules

    def import_edits(self, src: str, old_module: str | None, is_pkg: bool, new_module: str | None):
        """The ImportFrom statements of one file that change: [(first line, last line, new text)]
        (0-based, whole lines), computed on the file as it is before the move."""
        tree = ast.parse(src)
        lines = src.splitlines(keepends=True)
        edits = []
        for node in ast.walk(tree):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level == 0 and not (node.module == PKG or (node.module or "").startswith(PKG + ".")):
                continue
            if node.level > 0 and old_module is None:
                continue
            if node.level > 0:
                target = resolve_relative(old_module, is_pkg, node.level, node.module)
            else:
                target = node.module
            groups: dict[str, list[tuple[str, str | None]]] = {}
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if alias.name != "*" and self.is_old_module(sub):
                    new_sub = map_module(sub, self.moves)
                    parent, base = new_sub.rsplit(".", 1)
                    asname = alias.asname if alias.asname else (alias.name if base != alias.name else None)
                    groups.setdefault(parent, []).append((base, asname))
                else:
                    groups.setdefault(map_module(target, self.moves), []).append((alias.name, alias.asname))
            first, last = node.lineno - 1, node.end_lineno - 1
            indent = lines[first][: len(lines[first]) - len(lines[first].lstrip())]
            # an import statement holds no string: any '#' on its lines starts a comment
            comments = [ln.split("#", 1)[1].strip() for ln in lines[first : last + 1] if "#" in ln]
            comment = "# " + comments[0] if comments else ""
            names_move = any(
                self.is_old_module(f"{target}.{a.name}")
                and map_module(f"{target}.{a.name}", self.moves) != f"{target}.{a.name}"
                for a in node.names
            )
            file_moves = node.level > 0 and new_module != old_module
            if not names_move and not file_moves and map_module(target, self.moves) == target:
                continue  # nothing it names moves, nor (relative import) does the file: left as written
            new_text = ""
            for parent, names in groups.items():  # insertion order: the statement's own order
                if node.level > 0:
                    level, rel = relative_from(new_module, is_pkg, parent)
                    new_text += render_from(level, rel, names, indent, comment)
                else:
                    new_text += render_from(0, parent, names, indent, comment)
            old_text = "".join(lines[first : last + 1])
            if new_text != old_text:
                edits.append((first, last, new_text))
        return sorted(edits)


def dotted_patterns(moves: dict[str, str]):
    """(regex, function) pairs: dotted names (``bop_toolkit_adapter.eval_driver``) and paths
    (``bop_toolkit_adapter/eval_driver.py``), each one regex over every old name (longest first), so
    that a name written anew is never rewritten again (``onboarding`` -> ``references.onboarding``
    is not then taken for the old ``references``)."""
    olds = sorted(moves, key=lambda s: (-len(s), s))
    dot_alt = "|".join(re.escape(o) for o in olds)
    path_alt = "|".join(re.escape(o.replace(".", "/")) for o in olds)
    by_path = {o.replace(".", "/"): moves[o].replace(".", "/") for o in olds}
    dotted = re.compile(rf"(?<![\w.]){re.escape(PKG)}\.({dot_alt})(?![\w])")
    paths = re.compile(rf"(?<![\w/]){re.escape(PKG)}/({path_alt})(?=\.py\b|/|(?![\w.]))")
    return [
        (dotted, lambda m: f"{PKG}.{moves[m.group(1)]}"),
        (paths, lambda m: f"{PKG}/{by_path[m.group(1)]}"),
    ]


def rewrite_names(text: str, pats) -> str:
    for rx, rep in pats:
        text = rx.sub(rep, text)
    return text


def rewrite_python(src: str, edits, pats) -> str:
    """The file with its changed imports (``edits``) and, everywhere else, the dotted names and
    paths rewritten (never both on one line: an import already written anew is not rewritten again)."""
    lines = src.splitlines(keepends=True)
    out, pos = [], 0
    for first, last, text in edits:
        out.append(rewrite_names("".join(lines[pos:first]), pats))
        out.append(text)
        pos = last + 1
    out.append(rewrite_names("".join(lines[pos:]), pats))
    return "".join(out)


def bare_name_patterns(root: Path, moves: dict[str, str]):
    """Markdown: a moved top-level module named alone in backticks (`` `eval_bop24.py` ``,
    `` `mini/` ``) -> its path in the adapter (`` `eval/bop24.py` ``), for basenames no other
    file of the repository's packages has (one regex: nothing is rewritten twice)."""
    new_of = {}
    for old in sorted(moves, key=lambda s: (-len(s), s)):
        if "." in old:
            continue
        new = moves[old].replace(".", "/")
        if (root / PKG / old).is_dir():
            new_of[f"{old}/"] = f"{new}/"
        elif sum(1 for d in ("bop_oneviewall", PKG) for _ in (root / d).rglob(f"{old}.py")) == 1:
            new_of[f"{old}.py"] = f"{new}.py"
    if not new_of:
        return []
    alt = "|".join(re.escape(k) for k in sorted(new_of, key=lambda s: (-len(s), s)))
    return [(re.compile(rf"`({alt})`"), lambda m: f"`{new_of[m.group(1)]}`")]


def new_path(root: Path, path: Path, moves: dict[str, str]) -> Path:
    """Where a file of the package lives after the move."""
    rel = path.relative_to(root / PKG)
    parts = list(rel.with_suffix("").parts)
    for old in sorted(moves, key=lambda s: (-len(s), s)):
        o = old.split(".")
        if parts[: len(o)] == o:
            return (root / PKG / Path(*moves[old].split("."), *parts[len(o) :])).with_suffix(".py")
    return path


def ruff(root: Path) -> list[str] | None:
    for c in (root / ".venv" / "bin" / "ruff", Path(sys.executable).parent / "ruff"):
        if c.is_file():
            return [str(c)]
    return None


def write_table(root: Path) -> None:
    """docs/ARCHITECTURE.md's adapter table: the rows of :data:`ADAPTER_ROWS` in place of the rows of
    the rooms they describe (the first of those rows marks the place); every other row (a room
    this script does not move: run/, engine/, metrics/, the top-level modules) is kept as written."""
    arch = root / "docs" / "ARCHITECTURE.md"
    if not arch.is_file():
        return
    s = arch.read_text()
    head = f"## The adapter (`{PKG}/`)"
    i = s.find(head)
    start = s.find("| room | job |", i) if i >= 0 else -1
    if start < 0:
        print(f"move_rooms: {arch}: no adapter table under '{head}'; table not written", file=sys.stderr)
        return
    lines = s[start:].splitlines(keepends=True)
    n = 0
    while n < len(lines) and lines[n].startswith("|"):
        n += 1
    extra = {"all_datasets": ""}
    if (root / PKG / "eval" / "all_datasets.py").is_file():
        extra["all_datasets"] = (
            "; `all_datasets` (`bop-oneviewall eval-all`, `make eval-all`: every dataset, one table)"
        )
    rows = [(c, j.format(**extra)) for c, j in ADAPTER_ROWS]
    ours = {tok.split("/")[0] for first, _ in rows for tok in re.findall(r"`([^`]+)`", first)}
    out, placed = list(lines[:2]), False
    for row in lines[2:n]:
        first = row.strip().strip("|").split("|")[0]
        tops = {t.split("/")[0] for t in re.findall(r"`([^`]+)`", first)}
        if tops & ours:  # a row of a room written here (its modules, under their new names)
            if not placed:
                out += [f"| {c} | {j} |\n" for c, j in rows]
                placed = True
            continue
        out.append(row)
    if not placed:
        out += [f"| {c} | {j} |\n" for c, j in rows]

    def place(row: str) -> int:  # rooms in the order a detection meets them, the top-level modules last
        tok = (re.findall(r"`([^`]+)`", row.strip().strip("|").split("|")[0]) or [""])[0]
        top = tok.split("/")[0]
        return ROOM_ORDER.index(top) if top in ROOM_ORDER else len(ROOM_ORDER) + (0 if "/" in tok else 1)

    out = out[:2] + sorted(out[2:], key=place)
    arch.write_text(s[:start] + "".join(out) + "".join(lines[n:]))


#: eval/__init__.py's list of its rooms: the line after which the moved modules are listed, and those lines
EVAL_ANCHOR = "- :mod:`.cli` -- ``bop-oneviewall eval``."
EVAL_LINES = (
    "\n- :mod:`.api` -- the entry point: :func:`evaluate`, the outputs, the ``eval`` command's parser;"
    "\n- :mod:`.bop24` -- the BOP 2024 6D-detection mAP (``eval --task bop24``);"
    "\n- :mod:`.driver` -- ``make eval``: check the inputs, run, score, overlays, ``eval.md``;"
    "\n- :mod:`.overlays` -- overlay images of the estimates."
)
EVAL_ALL_LINE = "\n- :mod:`.all_datasets` -- ``bop-oneviewall eval-all``: every dataset run and scored, one table."


def list_eval_rooms(root: Path) -> None:
    p = root / PKG / "eval" / "__init__.py"
    if not p.is_file():
        return
    s = p.read_text()
    if ":mod:`.bop24`" in s:
        return
    if EVAL_ANCHOR not in s:
        print(f"move_rooms: {p}: no '{EVAL_ANCHOR}' line; its docstring does not list api/bop24/driver/overlays")
        return
    lines = EVAL_LINES + (EVAL_ALL_LINE if (p.parent / "all_datasets.py").is_file() else "")
    p.write_text(s.replace(EVAL_ANCHOR, EVAL_ANCHOR[:-1] + ";" + lines, 1))


def add_changelog(root: Path, moves: dict[str, str]) -> None:
    p = root / "CHANGELOG.md"
    if not p.is_file():
        return
    s = p.read_text()
    if "**Rooms by job**" in s:
        return
    head = "### Changed (BOP adapter)\n"
    if head in s:
        s = s.replace(head, head + changelog_entry(moves), 1)
    else:
        s = s.replace("## [Unreleased]\n", "## [Unreleased]\n\n" + head + changelog_entry(moves), 1)
    p.write_text(s)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", default=".", help="the repository root (default: .)")
    ap.add_argument("--dry-run", action="store_true", help="print what would move, change nothing")
    ap.add_argument("--no-git", action="store_true", help="move with os.rename instead of git mv")
    args = ap.parse_args(argv)
    root = Path(args.root).resolve()
    if not (root / PKG / "__init__.py").is_file():
        print(f"move_rooms: {root} has no {PKG}/ package", file=sys.stderr)
        return 2
    moves, sources = {}, {}
    for old, new in MOVES.items():
        if module_path(root, new) is not None:  # first: the old name may be a room now (references/)
            print(f"move_rooms: {old} -> {new}: already moved")
            continue
        src = module_path(root, old)
        if src is None:
            print(f"move_rooms: {old}: not in this tree, left out", file=sys.stderr)
            continue
        dst = root / PKG / Path(*new.split("."))
        dst = dst if src.is_dir() else dst.with_suffix(".py")
        if dst.exists():
            print(f"move_rooms: {old} -> {new}: {dst} exists; nothing moved", file=sys.stderr)
            return 2
        moves[old], sources[old] = new, (src, dst)
    if not moves:
        print("move_rooms: nothing to move")
        return 0

    # every Python file that may refer to the package, read and rewritten before anything moves
    py_files = []
    for d in PY_DIRS:
        if (root / d).is_dir():
            py_files += [p for p in sorted((root / d).rglob("*.py")) if ".venv" not in p.parts]
    py_files = [p for p in py_files if p.resolve() != Path(__file__).resolve() and p.name != "move_rooms.py"]
    rewriter = Rewriter(root, moves)
    pats = dotted_patterns(moves)
    new_src: dict[Path, tuple[Path, str, str]] = {}
    for p in py_files:
        old_mod = module_name_of(root, p)
        is_pkg = p.name == "__init__.py"
        new_mod = map_module(old_mod, moves) if old_mod else None
        src = p.read_text()
        edits = rewriter.import_edits(src, old_mod, is_pkg, new_mod)
        target = new_path(root, p, moves) if old_mod else p
        new_src[p] = (target, src, rewrite_python(src, edits, pats))
    bare = bare_name_patterns(root, moves)  # computed on the tree before the move
    n_py = sum(1 for p, (t, src, out) in new_src.items() if t != p or out != src)
    n_rooms = len({n.split(".")[0] for n in moves.values()})
    print(f"move_rooms: {len(moves)} modules into {n_rooms} rooms, {n_py} Python files rewritten")
    if args.dry_run:
        for old, new in moves.items():
            print(f"  {PKG}.{old} -> {PKG}.{new}")
        return 0

    for room in sorted({new.split(".")[0] for new in moves.values()}):
        init = root / PKG / room / "__init__.py"
        if not init.exists():
            init.parent.mkdir(parents=True, exist_ok=True)
            init.write_text(ROOM_DOCS.get(room, f'"""{room}."""\n'))
            if not args.no_git:
                subprocess.run(["git", "add", str(init.relative_to(root))], cwd=root, check=True)
    for old in moves:
        src, dst = sources[old]  # found before the rooms' __init__.py were written (references/)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if args.no_git:
            src.rename(dst)
        else:
            subprocess.run(["git", "mv", str(src.relative_to(root)), str(dst.relative_to(root))], cwd=root, check=True)
        print(f"  {src.relative_to(root)} -> {dst.relative_to(root)}")
    changed = []
    for p, (target, src, out) in new_src.items():
        if out != src:
            target.write_text(out)
        if target != p or out != src:
            changed.append(target)
    texts = [root / f for f in TEXT_FILES if (root / f).is_file()]
    for g in TEXT_GLOBS:
        texts += sorted(p for p in root.glob(g) if p.is_file())
    for p in texts:
        s = p.read_text()
        out = rewrite_names(s, pats + bare if p.suffix == ".md" else pats)
        if out != s:
            p.write_text(out)
    write_table(root)
    list_eval_rooms(root)
    add_changelog(root, moves)
    # the rewritten imports in the project's order and format (ruff: import sorting, formatting)
    r = ruff(root)
    py_changed = sorted({str(t.relative_to(root)) for t in changed if t.suffix == ".py"})
    if r and py_changed:
        subprocess.run([*r, "check", "--fix", "--select", "I001", "-q", *py_changed], cwd=root, check=False)
        subprocess.run([*r, "format", "-q", *py_changed], cwd=root, check=False)
    elif not r:
        print("move_rooms: ruff not found: run 'ruff check --fix --select I001' and 'ruff format' yourself")
    print("move_rooms: done; docs/ARCHITECTURE.md's adapter table written, CHANGELOG entry added")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
