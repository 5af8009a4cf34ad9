"""The ``Example:`` blocks in the docstrings of the core's public API run and give what they show
(doctest on every module of bop_oneviewall; a module without examples counts zero)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest
import torch

import bop_oneviewall

MODULES = sorted(
    m.name for m in pkgutil.walk_packages(bop_oneviewall.__path__, "bop_oneviewall.") if not m.name.endswith("__main__")
)
#: modules whose public API must carry runnable examples
MUST_HAVE_EXAMPLES = [
    "bop_oneviewall.config",
    "bop_oneviewall.errors",
    "bop_oneviewall.geometry",
    "bop_oneviewall.hypotheses",
    "bop_oneviewall.io",
    "bop_oneviewall.observation",
    "bop_oneviewall.pipeline",
    "bop_oneviewall.projection",
    "bop_oneviewall.reference",
    "bop_oneviewall.refine",
    "bop_oneviewall.score",
    "bop_oneviewall.shapes",
    "bop_oneviewall.windows",
]


@pytest.mark.parametrize("name", MODULES)
def test_module_examples(name):
    torch.set_num_threads(1)
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples of {name} failed (run pytest -s to see them)"
    if name in MUST_HAVE_EXAMPLES:
        assert res.attempted > 0, f"{name} has no Example: block"
