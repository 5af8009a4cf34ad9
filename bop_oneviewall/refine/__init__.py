"""Refiners: training-free projective ICP (default) and the learned network refiner."""
from .base import QueryContext, Refiner, build_context

__all__ = ["QueryContext", "Refiner", "build_context", "make_refiner"]


def make_refiner(config):
    """The refiner named by ``config.refiner`` ("icp" or "learned")."""
    if config.refiner == "icp":
        from .icp import ICPRefiner

        return ICPRefiner(config)
    from .learned import LearnedRefiner  # written by the networks engineer

    return LearnedRefiner(config)
