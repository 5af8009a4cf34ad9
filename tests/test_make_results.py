"""results/make_results.py: which changes make a tree dirty (a figure must name the code that made it)."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("make_results", REPO / "results" / "make_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(shutil.which("git") is None, reason="needs the git command")
def test_only_changes_outside_results_are_dirty(tmp_path):
    """An unstaged change under results/ (the outputs) is not dirty, one elsewhere is, whatever the
    order of git's porcelain lines (" M path": its leading space once shifted the first path)."""

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "results").mkdir()
    for name in ("results/a.md", "code.py"):
        (tmp_path / name).write_text("0\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    mr = _module()
    commit, dirty = mr.code_state(tmp_path)
    assert len(commit) == 40 and dirty == []
    (tmp_path / "results" / "a.md").write_text("1\n")  # the first porcelain line: " M results/a.md"
    assert mr.code_state(tmp_path)[1] == []
    (tmp_path / "code.py").write_text("1\n")
    assert mr.code_state(tmp_path)[1] == ["code.py"]
    assert "DIRTY" in mr.stamp(commit, ["code.py"]) and "clean tree" in mr.stamp(commit, [])
