"""Training-free refinement: batched projective ICP (placeholder, being written)."""
from __future__ import annotations


class ICPRefiner:
    def __init__(self, config):
        self.config = config

    def refine(self, ctx, R, t):
        raise NotImplementedError("ICPRefiner.refine: being written")
