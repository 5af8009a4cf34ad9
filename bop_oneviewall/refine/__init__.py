"""Refiners: training-free projective ICP (default) and the learned network refiner."""

from ..config import PipelineConfig
from .base import STAGES, Refiner
from .icp import ICPRefiner
from .learned import LearnedRefiner

__all__ = ["ICPRefiner", "LearnedRefiner", "Refiner", "STAGES", "make_refiner"]


def make_refiner(config: PipelineConfig) -> Refiner:
    """The refiner named by ``config.refiner`` ("icp" or "learned")."""
    if config.refiner == "icp":
        return ICPRefiner(config)
    return LearnedRefiner(config)
