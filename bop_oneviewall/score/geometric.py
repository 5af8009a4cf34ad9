"""Training-free scoring: geometric and photometric consistency between the projection of the
reference at each hypothesis and the query, in the working crop, all N hypotheses at once.

Terms (pixels of the crop; tau = max(min_inlier_mm, score_inlier_frac * D)):
  - inlier fraction: detection pixels with query depth whose projected depth is within tau,
    over all detection pixels with query depth (how much of the observed object is explained);
  - free-space violations: projected pixels that lie more than tau *in front of* the nearest
    observed surface in their 3x3 neighbourhood (wherever the query has depth: that space is
    seen to be empty), over projected pixels; occlusion never causes these, a partial
    (single-view) projection neither;
  - outside: projected pixels outside the (dilated) detection mask where the query depth does
    not hide them (the projection spills onto the background), over projected pixels;
  - colour agreement: mean over inlier pixels of 1 - |c_proj - c_query| (grey vs grey for
    mirrored points), L1 over channels / 3, after removing each image's mean colour.
score = inlier - w_violation * violation - w_outside * outside + w_color * colour * inlier
(weights: PipelineConfig.score_w_violation 1.0, score_w_outside 0.5, score_w_color 0.3; the colour
term is weighted by the inlier fraction so that a few well-coloured pixels cannot win).
"""

from __future__ import annotations

import torch

from ..config import config_value
from ..context import QueryContext
from ..projection import splat_depth, transform_points
from ..shapes import check_poses
from ..windows import dilate


class GeometricScorer:
    """Scorer protocol implementation (see the module docstring) configured by a PipelineConfig."""

    def __init__(
        self,
        config,
        w_violation: float | None = None,
        w_outside: float | None = None,
        w_color: float | None = None,
        min_inlier_mm: float | None = None,
        mask_dilation_px: int | None = None,
    ):
        """Constants from ``config`` (fields ``score_*``); an argument given here overrides its field."""
        self.config = config
        self.w_violation = config_value(config, w_violation, "score_w_violation")
        self.w_outside = config_value(config, w_outside, "score_w_outside")
        self.w_color = config_value(config, w_color, "score_w_color")
        self.min_inlier_mm = config_value(config, min_inlier_mm, "score_min_inlier_mm")
        self.mask_dilation_px = config_value(config, mask_dilation_px, "score_mask_dilation_px")

    def terms(
        self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, size: int | None = None, n_points: int | None = None
    ) -> dict:
        """Per-hypothesis terms {inlier, violation, outside, color, iou} (N,) each, in the crop
        view of side ``size`` px with ``n_points`` reference points (default: the working crop,
        all points). A stacked context (``ctx.groups``): each hypothesis against its own detection."""
        view = ctx.view(size)
        pts, cols, is_mir = ctx.subset(n_points)
        h, w = view.hw
        N = R.shape[0]
        zp, V, idx = splat_depth(
            transform_points(pts, R, t),
            view.K if ctx.groups is None else ctx.per_hypothesis(view.K, N),
            h,
            w,
            kernel_lambda=self.config.splat_lambda,
            near_mm=self.config.splat_near_mm,
        )
        # Layout (G, n, h, w): G detections (1 for an unstacked context) of n hypotheses each; the
        # query's images are per detection, (G, 1, h, w), and broadcast over its hypotheses (no copy)
        G = ctx.groups or 1
        n = N // G

        def hyp(x):  # (N, h, w, ...) -> (G, n, h, w, ...)
            return x.reshape(G, n, *x.shape[1:])

        def det(x):  # (h, w, ...) or (G, h, w, ...) -> (G, 1, h, w, ...)
            return x.reshape(G, 1, *x.shape[(0 if ctx.groups is None else 1) :])

        zp, V, idx = hyp(zp), hyp(V), hyp(idx)
        zq = det(view.depth_mm)
        Q = zq > 0
        M = det(view.mask)
        Md = det(self._dilated(ctx, view))
        tau = max(self.min_inlier_mm, self.config.score_inlier_frac * ctx.size_mm)
        res = zp - zq
        both = V & Q
        inl = both & (res.abs() < tau) & M
        px = (-2, -1)  # the pixel axes
        n_obs = (M & Q).sum(px).clamp_min(1).to(zp.dtype)  # (G, 1): detection pixels with depth
        n_proj = V.sum(px).clamp_min(1).to(zp.dtype)
        n_inl = inl.sum(px)
        inlier = n_inl / n_obs
        # in front of the nearest observed surface of the 3x3 neighbourhood (a 1-px shift at an
        # occluding edge is not a violation)
        zq_inf = torch.where(Q, zq, torch.full_like(zq, float("inf")))
        zq_min = -torch.nn.functional.max_pool2d(-zq_inf.reshape(G, 1, h, w), 3, stride=1, padding=1).reshape(zq.shape)
        violation = (both & (zp < zq_min - tau)).sum(px) / n_proj
        # outside the detection and not hidden behind observed stuff nearer than the projection
        outside = (V & ~Md & ~(Q & (res > tau))).sum(px) / n_proj
        # colour: mirrored points carry grey, compare with the query's grey there; the mean
        # colour difference over the inlier set of each hypothesis is removed (= removing each
        # image's mean colour there). Only inlier pixels count, so the winners' colours need no
        # masking elsewhere.
        qc = det(view.rgb)  # (G, 1, h, w, 3)
        flat = idx.reshape(-1)
        pc = cols.index_select(0, flat).reshape(*idx.shape, 3)  # (G, n, h, w, 3)
        if bool(is_mir.any()):
            qgrey = qc.mean(-1, keepdim=True).expand_as(qc)
            qcol = torch.where(is_mir.index_select(0, flat).reshape(idx.shape)[..., None], qgrey, qc)
            diff = pc - qcol
        else:
            diff = pc - qc
        m_in = inl.to(zp.dtype)
        n_in = n_inl.clamp_min(1).to(zp.dtype)
        d_mean = (diff * m_in[..., None]).sum((2, 3)) / n_in[..., None]  # (G, n, 3)
        err = (diff - d_mean[:, :, None, None]).abs().mean(-1)
        color = 1 - (err * m_in).sum(px) / n_in
        color = torch.where(n_inl > 0, color, torch.zeros_like(color))
        union = (V | M).sum(px).clamp_min(1).to(zp.dtype)
        iou = (V & M).sum(px) / union
        inlier, violation, outside, color, iou = (x.reshape(N) for x in (inlier, violation, outside, color, iou))
        return {"inlier": inlier, "violation": violation, "outside": outside, "color": color, "iou": iou}

    def _dilated(self, ctx: QueryContext, view) -> torch.Tensor:
        """The view's detection mask dilated by mask_dilation_px (cached per view)."""
        key = ("score_dilated", view.size, self.mask_dilation_px)
        if key not in ctx.extras:
            ctx.extras[key] = dilate(view.mask, self.mask_dilation_px)
        return ctx.extras[key]

    def combine(self, terms: dict) -> torch.Tensor:
        return (
            terms["inlier"]
            - self.w_violation * terms["violation"]
            - self.w_outside * terms["outside"]
            + self.w_color * terms["color"] * terms["inlier"]
        )

    def score(
        self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, size: int | None = None, n_points: int | None = None
    ) -> torch.Tensor:
        """(N,) higher = better."""
        check_poses(R, t, "GeometricScorer.score")
        return self.combine(self.terms(ctx, R, t, size, n_points))
