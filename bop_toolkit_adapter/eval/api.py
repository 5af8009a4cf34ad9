"""BOP19 scoring of a results CSV with the bundled scorers, and the ``bop-oneviewall eval`` command.

The work lives in :mod:`bop_toolkit_adapter.eval` (selection, pose errors, VSD rendering, parallel
split by image, scoring, report, CLI); this module keeps the public names in one place:
:func:`evaluate_run` (with :class:`EvalOptions`: the one path from a CSV to the scores and
reports, which the ``eval`` command and the eval driver both take), :func:`evaluate`,
:func:`write_outputs`, :func:`summary_markdown`, :func:`plot_per_object`, :func:`add_parser`,
:func:`main`, :data:`GT_RENDER_CACHE` and the protocol's constants.
"""

from __future__ import annotations

from .cli import add_parser, main, name_warnings
from .constants import (
    AD_THRESHOLD,
    ALL_ERRORS,
    AUC_MAX_MM,
    DEFAULT_ERRORS,
    MAX_SYM_DISC_STEP,
    MSPD_THRESHOLDS,
    MSSD_THRESHOLDS,
    OBJECT_NAMES,
    VSD_TAUS,
    VSD_THRESHOLDS,
)
from .core import evaluate
from .evaluation import EvalOptions, EvalReport, EvalResult, evaluate_run
from .parallel import default_workers
from .report import plot_per_object, summary_markdown, write_outputs
from .vsd_stage import GT_RENDER_CACHE

__all__ = [
    "evaluate_run",
    "EvalOptions",
    "EvalReport",
    "EvalResult",
    "evaluate",
    "write_outputs",
    "summary_markdown",
    "plot_per_object",
    "add_parser",
    "main",
    "name_warnings",
    "default_workers",
    "GT_RENDER_CACHE",
    "AD_THRESHOLD",
    "ALL_ERRORS",
    "AUC_MAX_MM",
    "DEFAULT_ERRORS",
    "MAX_SYM_DISC_STEP",
    "MSPD_THRESHOLDS",
    "MSSD_THRESHOLDS",
    "OBJECT_NAMES",
    "VSD_TAUS",
    "VSD_THRESHOLDS",
]
