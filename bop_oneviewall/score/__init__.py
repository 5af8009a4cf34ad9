"""Scorers: training-free geometric consistency (default) and the learned network scorer."""

from ..config import PipelineConfig
from .base import Scorer
from .geometric import GeometricScorer
from .learned import LearnedScorer

__all__ = ["GeometricScorer", "LearnedScorer", "Scorer", "make_scorer"]


def make_scorer(config: PipelineConfig) -> Scorer:
    """The scorer named by ``config.scorer`` ("geometric" or "learned")."""
    if config.scorer == "geometric":
        return GeometricScorer(config)
    return LearnedScorer(config)
