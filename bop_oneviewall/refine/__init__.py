"""Refiners: training-free projective ICP (default) and the learned network refiner."""
from .base import STAGES, Refiner
from .icp import ICPRefiner

__all__ = ["Refiner", "STAGES", "make_refiner"]


def make_refiner(config):
    """The refiner named by ``config.refiner`` ("icp" or "learned")."""
    if config.refiner == "icp":
        return ICPRefiner(config)
    from .learned import LearnedRefiner  # lazy: pulls in the networks and their weights loader

    return LearnedRefiner(config)
