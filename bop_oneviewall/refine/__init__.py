"""Refiners: training-free projective ICP (default) and the learned network refiner.

A new refiner: a class satisfying :class:`Refiner` (``refine/base.py``) built from a
``PipelineConfig``, its name in ``config.REFINERS`` (the accepted values of
``PipelineConfig.refiner``) and in :data:`REFINER_CLASSES` below (``tests/core/test_refine.py``
checks that the two agree).
"""

from ..config import REFINERS, PipelineConfig
from ..errors import BopInputError
from .base import STAGES, Refiner
from .icp import ICPRefiner
from .learned import LearnedRefiner

__all__ = ["ICPRefiner", "LearnedRefiner", "REFINER_CLASSES", "Refiner", "STAGES", "make_refiner"]

#: ``PipelineConfig.refiner`` name -> the class built from the config
REFINER_CLASSES: dict[str, type] = {"icp": ICPRefiner, "learned": LearnedRefiner}


def make_refiner(config: PipelineConfig) -> Refiner:
    """The refiner named by ``config.refiner`` (a key of :data:`REFINER_CLASSES`); an unknown name
    raises BopInputError naming the known ones.

    Example:
        >>> r = make_refiner(PipelineConfig(device="cpu"))
        >>> type(r).__name__, r.stages
        ('ICPRefiner', ('coarse', 'fine', 'polish', 'track'))
    """
    cls = REFINER_CLASSES.get(config.refiner)
    if cls is None:
        raise BopInputError(
            f"refiner: no refiner registered as {config.refiner!r} (registered: {', '.join(REFINER_CLASSES)}; "
            f"config.REFINERS: {', '.join(REFINERS)})"
        )
    return cls(config)
