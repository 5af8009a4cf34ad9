"""Shared fixtures. ``shared_dir`` points at ../shared (the project's read-only data); tests that
need it skip with a message when it is absent (a fresh machine)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("BOP_ONEVIEWALL_SHARED", REPO.parent / "shared")).resolve()


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path} (the project's ../shared data; absent on a fresh machine)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def lmo_bop_path(shared_dir) -> Path:
    """Folder holding lmo/ (real LM-O scene 2, dev half)."""
    return _need(shared_dir / "data" / "bop")


@pytest.fixture(scope="session")
def lmo_dataset(lmo_bop_path):
    from bop_toolkit_adapter.formats.dataset import BopDataset

    return BopDataset("lmo", lmo_bop_path)


@pytest.fixture(scope="session")
def symmetric_reference():
    """The method tests' shared reference view of the mirror-symmetric synthetic object
    (synthetic_objects.symmetric_reference), built once per session."""
    import torch
    from synthetic_objects import symmetric_reference as build

    torch.set_num_threads(1)
    return build()


@pytest.fixture(scope="session")
def mini_split(tmp_path_factory):
    """The generated mini-split (seed 0), made once per test session: the test data on a fresh machine."""
    from bop_toolkit_adapter.sim.mini import make_mini

    return make_mini(tmp_path_factory.mktemp("mini"), seed=0)
