"""The interface every scorer implements (training-free geometric and the learned network)."""

from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import torch

from ..context import QueryContext

__all__ = ["Scorer"]


@runtime_checkable
class Scorer(Protocol):
    """score(ctx, R (N,3,3), t (N,3) mm, size=None, n_points=None) -> (N,) float, higher = better,
    all N at once.

    ``size`` (crop side, px) and ``n_points`` (reference points) ask for a cheaper resolution
    (the pipeline's pruning between the coarse and the fine stage uses ``coarse_size`` and
    ``coarse_points``); None = the scorer's own default. A scorer whose input has a fixed
    resolution (the learned one, 160 px network crops) ignores them.
    """

    def score(
        self,
        ctx: QueryContext,
        R: torch.Tensor,
        t: torch.Tensor,
        size: Optional[int] = None,
        n_points: Optional[int] = None,
    ) -> torch.Tensor: ...
