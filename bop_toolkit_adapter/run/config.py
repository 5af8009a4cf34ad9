"""The method of a run: ``PipelineConfig`` and the estimator from the run's CLI values.

The choices of ``--mode`` / ``--refiner`` / ``--scorer`` / ``--mirror-fusion`` are the core's tables
(bop_oneviewall.config ``MODES``, ``REFINERS``, ``SCORERS``, ``MIRROR_FUSION``), so that a mode or a
refiner registered there is a CLI choice without an edit here.
"""

from __future__ import annotations

import dataclasses

from bop_oneviewall.config import MIRROR_FUSION, MODES, REFINERS, SCORERS, SELECTIONS, PipelineConfig
from bop_oneviewall.pipeline import OneViewAll

from ..errors import BopInputError

#: argparse choices of the method options (the core's tables, in their order)
MODE_CHOICES = tuple(MODES)
REFINER_CHOICES = tuple(REFINERS)
SCORER_CHOICES = tuple(SCORERS)
MIRROR_FUSION_CHOICES = tuple(MIRROR_FUSION)
SELECTION_CHOICES = tuple(SELECTIONS)
#: ``--selection``'s default: the core's (PipelineConfig.selection)
DEFAULT_SELECTION = PipelineConfig.selection
#: ``--refine`` / ``--upright-pruning``: on, off (auto = the mode's default, pruning only)
ON_OFF = ("on", "off")


def make_config(
    mode: str = "standard",
    refiner: str = "icp",
    scorer: str = "geometric",
    mirror_fusion: str = "auto",
    device: str | None = None,
    seed: int = 0,
    weights_dir=None,
    **extra,
) -> PipelineConfig:
    """bop_oneviewall.config.PipelineConfig from CLI values; ``extra``: further PipelineConfig
    fields (``refine``, ``upright_pruning``, ...). An unknown field is a BopInputError."""
    values = dict(mode=mode, refiner=refiner, scorer=scorer, mirror_fusion=mirror_fusion, seed=seed, **extra)
    if device:
        values["device"] = device
    if weights_dir:
        values["weights_dir"] = str(weights_dir)
    names = {f.name for f in dataclasses.fields(PipelineConfig)}
    unknown = set(values) - names
    if unknown:
        raise BopInputError(f"PipelineConfig has no option(s) {sorted(unknown)}")
    return PipelineConfig(**values)


def make_estimator(config: PipelineConfig) -> OneViewAll:
    """The estimator a worker builds (``engine.EstimatorFactory``; module-level, so picklable)."""
    return OneViewAll(config)
