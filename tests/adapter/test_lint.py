"""House rules the suite enforces: ruff lint and format (settings in pyproject.toml [tool.ruff])."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RUFF = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")


@pytest.mark.skipif(RUFF is None, reason="ruff is not installed (make setup installs it with the test extra)")
@pytest.mark.parametrize("cmd", [["check", "."], ["format", "--check", "."]], ids=["lint", "format"])
def test_ruff(cmd):
    p = subprocess.run([RUFF, *cmd], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, (
        f"ruff {' '.join(cmd)} found problems (fix with `ruff check --fix .` / `ruff format .`):\n{p.stdout}{p.stderr}"
    )
