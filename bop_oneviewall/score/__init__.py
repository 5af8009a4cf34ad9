"""Scorers: training-free geometric consistency (default) and the learned network scorer."""
from .base import Scorer
from .geometric import GeometricScorer

__all__ = ["Scorer", "make_scorer"]


def make_scorer(config):
    """The scorer named by ``config.scorer`` ("geometric" or "learned")."""
    if config.scorer == "geometric":
        return GeometricScorer(config)
    from .learned import LearnedScorer  # lazy: pulls in the networks and their weights loader

    return LearnedScorer(config)
