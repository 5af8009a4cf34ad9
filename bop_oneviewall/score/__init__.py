"""Scorers: training-free geometric consistency (default) and the learned network scorer."""
from .base import QueryContext, Scorer

__all__ = ["QueryContext", "Scorer", "make_scorer"]


def make_scorer(config):
    """The scorer named by ``config.scorer`` ("geometric" or "learned")."""
    if config.scorer == "geometric":
        from .geometric import GeometricScorer

        return GeometricScorer(config)
    from .learned import LearnedScorer  # written by the networks engineer

    return LearnedScorer(config)
