"""Learned scorer: the FoundationPose-format ScoreNet (multi-pair) as its checkpoint was trained.

All N refined hypotheses of one query form one group: per-pair features (self-attention over each
pair's tokens, token mean) are extracted in memory-sized chunks, then attention across the whole
group gives one logit per hypothesis. When N > 32 the top half (ceil(N/2), by those logits) is
scored again as its own group (the authors' code); the returned scores rank the re-scored half
above the rest, in the order of the second pass, and keep the first-pass order below it.
Inputs as for the refiner (:mod:`bop_oneviewall.crops`), but XYZ pixels with camera z < 100 mm are
invalid (the scorer's training threshold, 0.1 m).
"""

from __future__ import annotations

from typing import Optional

import torch

from ..config import default_device
from ..crops import CROP_SIZE, Z_MIN_SCORE_MM, make_pair_inputs
from ..refine.learned import (
    MEMORY_BUDGET_MB,
    LearnedModule,
    autocast_context,
    batch_size_for,
    chunks,
    context_arrays,
)
from ..shapes import check_poses
from ..weights import load_network

#: groups larger than this get the top-half re-scoring pass
RESCORE_ABOVE = 32


class LearnedScorer(LearnedModule):
    """Scorer protocol implementation around a :class:`~bop_oneviewall.networks.ScoreNet`.

    ``score(ctx, R (N,3,3), t (N,3) mm) -> (N,)`` float32, higher = better (comparable within one call).
    """

    kind = "score"

    def __init__(
        self,
        net: torch.nn.Module,
        crop_ratio: Optional[float] = None,
        amp: Optional[str] = "fp16",
        memory_budget_mb: float = MEMORY_BUDGET_MB,
        max_batch: Optional[int] = None,
        rescore_above: int = RESCORE_ABOVE,
    ):
        """``net``: a ScoreNet, or a PipelineConfig (weights from its ``weights_dir`` onto its
        ``device``; what ``score.make_scorer`` calls)."""
        if not isinstance(net, torch.nn.Module):  # a PipelineConfig
            net = load_network("score", net.weights_dir, device=default_device(net.device))
        super().__init__(net, crop_ratio, amp, memory_budget_mb, max_batch)
        self.rescore_above = int(rescore_above)

    def _features(self, pts, col, rgb, xyz_map, K, D, R, t) -> torch.Tensor:
        dev = self.device
        n = R.shape[0]
        bs = batch_size_for(
            n, dev, self.amp, float(getattr(self.net, "width", 1.0)), self.memory_budget_mb, self.max_batch
        )
        self.last_batch_size = bs
        feats = []
        for sl in chunks(n, bs):
            A, B = make_pair_inputs(
                pts,
                col,
                rgb,
                xyz_map,
                K,
                D,
                R[sl],
                t[sl],
                crop_ratio=self.crop_ratio,
                z_min_mm=Z_MIN_SCORE_MM,
                out_size=int(getattr(self.net, "crop_size", CROP_SIZE)),
            )
            with autocast_context(dev, self.amp):
                feats.append(self.net.extract_feat(A, B))
        return torch.cat(feats, 0)

    def _group(self, feat: torch.Tensor) -> torch.Tensor:
        with autocast_context(self.device, self.amp):
            return self.net.group_logits(feat, feat.shape[0]).float().reshape(-1)

    @torch.no_grad()
    def score_arrays(
        self, *, points_obj, colors, rgb, xyz_map, K, diameter_mm, R, t, center_obj=None, groups=None
    ) -> torch.Tensor:
        """Scores (N,) of N poses against one query (arguments as LearnedRefiner.refine_arrays).
        ``groups`` G: the N poses are G detections' hypotheses, N / G each, detection-major; the
        features of all N come from the same batches, the hierarchical comparison (the group
        network) is made within each detection."""
        pts, col, rgb, xyz_map, K, R, t, _ = self.prepare_inputs(points_obj, colors, rgb, xyz_map, K, R, t, center_obj)
        feat = self._features(pts, col, rgb, xyz_map, K, diameter_mm, R, t)
        if not groups:
            return rescore_top_half(feat, self._group, self.rescore_above)
        n = feat.shape[0] // int(groups)
        return torch.cat([rescore_top_half(f, self._group, self.rescore_above) for f in feat.split(n)])

    def score(self, ctx, R, t, size: Optional[int] = None, n_points: Optional[int] = None) -> torch.Tensor:
        """Scorer protocol. ``size`` / ``n_points`` are ignored: the network's input is its own
        fixed-size crop of every hypothesis, built from all fused reference points (full query
        image, so a stacked context's detections share it)."""
        check_poses(R, t, "LearnedScorer.score")
        a = context_arrays(ctx, self.device)
        return self.score_arrays(R=R, t=t, groups=getattr(ctx, "groups", None), **a)


def rescore_top_half(feat: torch.Tensor, group_fn, rescore_above: int = RESCORE_ABOVE) -> torch.Tensor:
    """Scores (N,) from per-pair features (N, d): one group of all N; if N > rescore_above, the
    top ceil(N/2) are scored again as one group and placed above the others (second-pass order)."""
    logits = group_fn(feat)
    n = feat.shape[0]
    if n <= rescore_above:
        return logits
    k = (n + 1) // 2
    top = torch.argsort(logits, descending=True)[:k]
    second = group_fn(feat[top])
    rest = torch.ones(n, dtype=torch.bool, device=feat.device)
    rest[top] = False
    # shift the second pass above every first-pass logit left behind (order within each part kept)
    shift = logits[rest].max() - second.min() + 1.0
    out = logits.clone()
    out[top] = second + shift
    return out
