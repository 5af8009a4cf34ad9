"""Selection evidence: how well a final pose explains the *whole* query image around it, for choosing
among the detections of an object (the CSV score, bop_toolkit_adapter/run/scoring.py) rather than
among the hypotheses of one detection (the geometric scorer, which sees the detection's crop only).

The reference points at the pose are splatted into the full query image (z-buffer, the method's
kernel). With P the projected pixels that have observed depth and tau = max(score_min_inlier_mm,
score_inlier_frac * D):

- ``fit``: fraction of P whose predicted depth is within tau of the observed one (the projection is
  explained by the depth, inside the detection's mask or not);
- ``free``: fraction of P predicted more than tau *in front of* the nearest observed surface of the
  3x3 neighbourhood (free-space violation: that space is seen empty);
- ``occluded``: fraction of P predicted more than tau *behind* the observed surface (hidden: a pose
  fitted to part of a wrong mask leaves most of the object behind what the camera sees);
- ``sil_iou``: IoU of the unoccluded predicted silhouette with the detection mask;
- ``cover``: fraction of the detection's pixels with depth that the fitting projection covers;
- ``color``: colour agreement (1 - mean L1 / 3 after removing the mean difference; grey vs grey for
  mirrored points) over the fitting pixels, 0 without any.

:func:`evidence_gate` maps them and the geometric pose score to g in (0, 1), a logistic function
whose weights are PipelineConfig fields (``evidence_bias``, ``evidence_w_<name>``), fitted on LM-O
dev images (results/lmo-dev/fit_gate.py, see results/lmo-dev/selection.md). The CSV score is then
det_score ** 3 * g, never above det_score ** 3 (the detection pruning's bound holds).

Also returned per pose: ``claim`` (N, H, W) bool, the fitting pixels, the pixels the estimate
explains: :func:`claim_overlap` finds estimates of different objects explaining the same pixels.

Units: mm, pixels. Poses object-to-camera. All N poses at once (no loop over poses or pixels).
"""

from __future__ import annotations

import torch

from ..context import QueryContext
from ..projection import splat_depth, transform_points

#: the terms :func:`evidence_terms` returns (besides ``claim``); the gate's inputs with ``pose``
EVIDENCE_TERMS = ("fit", "free", "occluded", "sil_iou", "cover", "color")
#: the gate's inputs, in the order of :func:`gate_weights`
GATE_INPUTS = ("pose", *EVIDENCE_TERMS)


def _window(pts_cam: torch.Tensor, K: torch.Tensor, mask: torch.Tensor, H: int, W: int, margin: int = 3):
    """(x0, y0, x1, y1) px: the box holding every projected point of the N poses and every mask
    pixel, plus ``margin`` (the splat's 3x3 taps and the 3x3 minimum), clipped to the image."""
    z = pts_cam[..., 2].clamp_min(1e-6)
    u = K[0, 0] * pts_cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts_cam[..., 1] / z + K[1, 2]
    ok = pts_cam[..., 2] > 0
    ys, xs = torch.nonzero(mask.reshape(-1, H, W).any(0), as_tuple=True)
    lo_x = [float(u[ok].min())] if bool(ok.any()) else []
    lo_y = [float(v[ok].min())] if bool(ok.any()) else []
    hi_x = [float(u[ok].max())] if bool(ok.any()) else []
    hi_y = [float(v[ok].max())] if bool(ok.any()) else []
    if len(xs):
        lo_x, lo_y, hi_x, hi_y = (
            lo_x + [float(xs.min())],
            lo_y + [float(ys.min())],
            hi_x + [float(xs.max())],
            hi_y + [float(ys.max())],
        )
    if not lo_x:
        return 0, 0, W, H
    x0, y0 = max(0, int(min(lo_x)) - margin), max(0, int(min(lo_y)) - margin)
    x1, y1 = min(W, int(max(hi_x)) + margin + 2), min(H, int(max(hi_y)) + margin + 2)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else (0, 0, W, H)


def evidence_terms(ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, full_claim: bool = False) -> dict:
    """Terms (module docstring) of N poses (R (N, 3, 3), t (N, 3) mm) in the full image of ``ctx``:
    {name: (N,) float tensor} for :data:`EVIDENCE_TERMS`, plus ``claim`` (N, h, w) bool in the window
    ``window`` (x0, y0, x1, y1) px, or (N, H, W) with ``full_claim``. An unstacked context: every pose
    against its one mask; a stacked one (``ctx.groups`` = G): N = G poses, pose g against detection g's
    mask. Computed in the box that holds the projections and the masks (:func:`_window`: the same
    terms as in the full image, a fraction of its pixels)."""
    cfg = ctx.config
    H, W = ctx.depth_mm.shape
    pts = transform_points(ctx.points_obj, R, t)
    x0, y0, x1, y1 = _window(pts, ctx.K, ctx.mask, H, W)
    Kw = ctx.K.clone()
    Kw[0, 2] -= x0
    Kw[1, 2] -= y0
    zp, V, idx = splat_depth(pts, Kw, y1 - y0, x1 - x0, kernel_lambda=cfg.splat_lambda, near_mm=cfg.splat_near_mm)
    zq = ctx.depth_mm[None, y0:y1, x0:x1]
    Q = zq > 0
    M = (ctx.mask[None] if ctx.mask.dim() == 2 else ctx.mask)[:, y0:y1, x0:x1]
    tau = max(cfg.score_min_inlier_mm, cfg.score_inlier_frac * ctx.size_mm)
    px = (-2, -1)
    both = V & Q
    res = zp - zq
    fit = both & (res.abs() < tau)
    zq_inf = torch.where(Q, zq, torch.full_like(zq, float("inf")))
    zq_min = -torch.nn.functional.max_pool2d(-zq_inf[:, None], 3, stride=1, padding=1)[:, 0]
    free = both & (zp < zq_min - tau)
    occl = both & (res > tau)
    n_both = both.sum(px).clamp_min(1).to(zp.dtype)
    vis = V & ~occl
    inter = (vis & M).sum(px).to(zp.dtype)
    union = (vis | M).sum(px).clamp_min(1).to(zp.dtype)
    n_mq = (M & Q).sum(px).clamp_min(1).to(zp.dtype)
    # colour over the fitting pixels (mean difference removed, as the geometric scorer does)
    qc = ctx.rgb[y0:y1, x0:x1].float() / 255.0  # (h, w, 3)
    pc = ctx.colors.index_select(0, idx.reshape(-1)).reshape(*idx.shape, 3)
    if bool(ctx.is_mirrored.any()):
        mir = ctx.is_mirrored.index_select(0, idx.reshape(-1)).reshape(idx.shape)[..., None]
        qcol = torch.where(mir, qc.mean(-1, keepdim=True).expand_as(qc), qc)
    else:
        qcol = qc[None].expand_as(pc)
    diff = pc - qcol
    m = fit.to(zp.dtype)
    n_fit = fit.sum(px)
    nf = n_fit.clamp_min(1).to(zp.dtype)
    d_mean = (diff * m[..., None]).sum((1, 2)) / nf[:, None]
    err = (diff - d_mean[:, None, None]).abs().mean(-1)
    color = torch.where(n_fit > 0, 1 - (err * m).sum(px) / nf, torch.zeros_like(nf))
    claim = fit
    if full_claim:
        claim = torch.zeros((fit.shape[0], H, W), dtype=torch.bool, device=fit.device)
        claim[:, y0:y1, x0:x1] = fit
    return {
        "fit": n_fit / n_both,
        "free": free.sum(px) / n_both,
        "occluded": occl.sum(px) / n_both,
        "sil_iou": inter / union,
        "cover": (fit & M).sum(px) / n_mq,
        "color": color,
        "claim": claim,
        "window": (x0, y0, x1, y1),
    }


def gate_weights(config) -> tuple[float, list[float]]:
    """(bias, [weight of each of :data:`GATE_INPUTS`]) from the config's ``evidence_*`` fields."""
    return float(config.evidence_bias), [float(getattr(config, f"evidence_w_{k}")) for k in GATE_INPUTS]


def evidence_gate(terms: dict, pose_score: torch.Tensor, config) -> torch.Tensor:
    """g = sigmoid(bias + w_pose * pose_score + sum_k w_k * term_k) in (0, 1), (N,) for N poses
    (``terms`` from :func:`evidence_terms`, ``pose_score`` (N,) the geometric scorer's); a NaN
    input gives 0.

    Example (all weights 0 but the bias and w_free: g = sigmoid(1 - 4 free)):
        >>> from types import SimpleNamespace as NS
        >>> cfg = NS(evidence_bias=1.0, **{f"evidence_w_{k}": 0.0 for k in GATE_INPUTS})
        >>> cfg.evidence_w_free = -4.0
        >>> terms = {k: torch.tensor([0.0, 0.25, float("nan")]) for k in EVIDENCE_TERMS}
        >>> [round(float(g), 4) for g in evidence_gate(terms, torch.tensor([0.5, 0.5, 0.5]), cfg)]
        [0.7311, 0.5, 0.0]
    """
    bias, w = gate_weights(config)
    dev = terms[EVIDENCE_TERMS[0]].device
    pose = torch.as_tensor(pose_score, dtype=torch.float32, device=dev)
    x = torch.stack([pose] + [terms[k].float() for k in EVIDENCE_TERMS])
    z = bias + (torch.tensor(w, dtype=x.dtype, device=dev)[:, None] * x).sum(0)
    return torch.where(torch.isfinite(z), torch.sigmoid(z), torch.zeros_like(z))


def claim_overlap(claims: torch.Tensor, strengths, labels, min_px: int = 20) -> torch.Tensor:
    """(E,) for E estimates of one image: the fraction of estimate i's claim ((E, H, W) bool) also
    claimed by a stronger estimate (larger ``strengths``) of another object (``labels`` differ).
    Estimates of the same object never count against each other (the toolkit ranks those); a
    claim smaller than ``min_px`` pixels gets 0. One matrix product, no loop over estimates.

    Example:
        >>> a = torch.zeros(4, 4, dtype=torch.bool); a[:2] = True
        >>> b = torch.zeros(4, 4, dtype=torch.bool); b[1:] = True
        >>> [round(float(v), 4) for v in claim_overlap(torch.stack([a, b]), [0.9, 0.5], [1, 2], min_px=1)]
        [0.0, 0.3333]
    """
    E = claims.shape[0]
    if E == 0:
        return torch.zeros(0)
    s = torch.as_tensor(strengths, dtype=torch.float64)
    lab = torch.as_tensor(labels)
    over = (s[None, :] > s[:, None]) & (lab[None, :] != lab[:, None])  # (i, j): j is stronger, other object
    C = claims.reshape(E, -1).to(torch.float32)
    covered = (over.to(torch.float32) @ C) > 0  # (E, HW): pixels of some stronger other estimate
    n = C.sum(1)
    frac = (covered & claims.reshape(E, -1)).sum(1).to(torch.float32) / n.clamp_min(1)
    return torch.where(n >= min_px, frac, torch.zeros_like(frac))
