"""Training-free scoring (placeholder, being written)."""
from __future__ import annotations


class GeometricScorer:
    def __init__(self, config):
        self.config = config

    def score(self, ctx, R, t):
        raise NotImplementedError("GeometricScorer.score: being written")
