"""Scorers: training-free geometric consistency (default) and the learned network scorer.

A new scorer: a class satisfying :class:`Scorer` (``score/base.py``) built from a
``PipelineConfig``, its name in ``config.SCORERS`` (the accepted values of
``PipelineConfig.scorer``) and in :data:`SCORER_CLASSES` below (``tests/core/test_score.py``
checks that the two agree).
"""

from ..config import SCORERS, PipelineConfig
from ..errors import BopInputError
from .base import Scorer
from .geometric import GeometricScorer
from .learned import LearnedScorer

__all__ = ["GeometricScorer", "LearnedScorer", "SCORER_CLASSES", "Scorer", "make_scorer"]

#: ``PipelineConfig.scorer`` name -> the class built from the config
SCORER_CLASSES: dict[str, type] = {"geometric": GeometricScorer, "learned": LearnedScorer}


def make_scorer(config: PipelineConfig) -> Scorer:
    """The scorer named by ``config.scorer`` (a key of :data:`SCORER_CLASSES`); an unknown name
    raises BopInputError naming the known ones.

    Example:
        >>> type(make_scorer(PipelineConfig(device="cpu"))).__name__
        'GeometricScorer'
    """
    cls = SCORER_CLASSES.get(config.scorer)
    if cls is None:
        raise BopInputError(
            f"scorer: no scorer registered as {config.scorer!r} (registered: {', '.join(SCORER_CLASSES)}; "
            f"config.SCORERS: {', '.join(SCORERS)})"
        )
    return cls(config)
