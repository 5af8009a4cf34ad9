"""Each metric module of the bundled scorers cites the paper that defines its metric (by authors,
title and venue), as the official toolkit does."""

from __future__ import annotations

import importlib
import pkgutil
import re

import pytest

import bop_toolkit_adapter.metrics as metrics

MODULES = sorted(m.name for m in pkgutil.iter_modules(metrics.__path__, metrics.__name__ + "."))
#: module -> the metrics it must cite a paper for (the name as its docstring writes it)
CITES = {
    "errors": ["MSSD", "MSPD", "ADD", "ADI"],
    "vsd": ["VSD"],
}


@pytest.mark.parametrize("name", MODULES)
def test_metric_module_cites_its_paper(name):
    doc = importlib.import_module(name).__doc__ or ""
    papers = doc[doc.find("Paper") :] if "Paper" in doc else ""
    assert papers, f"{name}: no 'Paper:' / 'Papers:' paragraph in the module docstring"
    assert re.search(r'"[^"]{10,}"', papers), f"{name}: the paper is not cited by its title"
    assert re.search(r"(19|20)\d\d", papers), f"{name}: the paper's year is missing"
    for metric in CITES.get(name.rsplit(".", 1)[1], []):
        assert metric in papers, f"{name}: no paper cited for {metric}"
    if name.endswith(".errors"):
        assert "Hinterstoisser" in papers and "ACCV 2012" in papers  # ADD / ADI
    if name.endswith((".errors", ".vsd")):
        assert "Hodaň" in papers  # MSSD / MSPD / VSD: the BOP papers
