"""The interface every refiner implements (training-free ICP and the learned network).

Units: mm for translations; poses are object-to-camera, R (N, 3, 3), t (N, 3).
"""

from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import torch

from ..context import QueryContext

__all__ = ["Refiner", "STAGES"]

#: the stages a staged refiner may offer (see :class:`Refiner`)
STAGES = ("coarse", "fine", "polish", "track")


@runtime_checkable
class Refiner(Protocol):
    """refine(ctx, R (N,3,3), t (N,3) mm, stage=None) -> (R (N,3,3), t (N,3) mm), all N at once.

    ``stages``: the subset of :data:`STAGES` the refiner offers (what the pipeline uses):
    with "coarse" and "fine" the pipeline runs the coarse stage on all hypotheses, keeps the
    best by the scorer and runs the fine stage on those; with "polish" it polishes the best
    ``polish_k`` after scoring; with "track" a tracking call uses that stage. ``()`` (the
    learned refiner): one call ``refine(ctx, R, t)`` (stage None) does everything.
    """

    stages: tuple[str, ...]

    def refine(
        self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, stage: Optional[str] = None
    ) -> tuple[torch.Tensor, torch.Tensor]: ...
