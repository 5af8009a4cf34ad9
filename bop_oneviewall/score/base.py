"""The interface every scorer implements (training-free geometric and the learned network)."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from ..refine.base import QueryContext

__all__ = ["Scorer", "QueryContext"]


@runtime_checkable
class Scorer(Protocol):
    """score(ctx, R (N,3,3), t (N,3) mm) -> (N,) float, higher = better; all N at once."""

    def score(self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ...
