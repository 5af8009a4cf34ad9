"""Repair of the detection mask before estimation: the query points a wrong mask brings in.

Real proposals leak into the background or onto an occluder, or cover only part of the object. The
reference knows the object's size D (mm), and the depth knows which of the mask's points can belong
to one object of that size: :func:`gate_mask` keeps the mask's pixels whose 3-D point lies within
``radius_frac`` D of a robust centre of the mask's densest depth band, and the pixels without depth
(nothing is known against them). Every later stage (the translation guess, the ICP's association
region, the scorer's inlier and outside terms, the evidence gate) sees the gated mask.

Units: mm (depth, points, D); masks (H, W) bool.
"""

from __future__ import annotations

import torch

from .projection import splat_depth


def densest_band(z_mm: torch.Tensor, width_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth interval [lo, lo + width_mm] holding the most of the values z_mm (M,) (the first
    such interval, lowest depth first, on ties): (lo, in_band (M,) bool).

    Example:
        >>> z = torch.tensor([500.0, 505, 510, 900, 910, 502])
        >>> lo, inb = densest_band(z, 20.0)
        >>> float(lo), inb.tolist()
        (500.0, [True, True, True, False, False, True])
    """
    zs = z_mm.sort().values
    hi = torch.searchsorted(zs, zs + width_mm, right=True)
    count = hi - torch.arange(zs.numel(), device=zs.device)
    lo = zs[int(torch.argmax(count))]  # argmax: the first maximum
    return lo, (z_mm >= lo) & (z_mm <= lo + width_mm)


def gate_mask(
    mask: torch.Tensor,
    depth_mm: torch.Tensor,
    xyz_mm: torch.Tensor,
    size_mm: float,
    radius_frac: float,
    min_keep_frac: float = 0.25,
    min_drop_frac: float = 0.0,
) -> torch.Tensor:
    """The detection mask (H, W) bool without the pixels that cannot belong to the object.

    The mask's points with depth (xyz_mm (H, W, 3), depth_mm (H, W), 0 = invalid) are reduced to
    the densest depth band of width ``size_mm`` (the object: leakage onto the background lies behind
    it, onto a distant occluder in front); their coordinate-wise median is the centre c; pixels
    whose point lies farther than ``radius_frac`` * size_mm from c are dropped. Pixels without
    depth are kept. When fewer than ``min_keep_frac`` of the points with depth would remain, the
    mask is returned unchanged (the mask is mostly something else: nothing to repair from); so it
    is when fewer than ``min_drop_frac`` of them would go (a good mask's stray boundary pixels are
    left alone: only a real leak is cut).

    Example (a 10 x 10 plate at 500 mm with a leak onto a wall at 900 mm):
        >>> K = torch.tensor([[500.0, 0, 20], [0, 500.0, 20], [0, 0, 1]])
        >>> depth = torch.full((40, 40), 900.0); depth[10:20, 10:20] = 500.0
        >>> from bop_oneviewall.geometry import backproject
        >>> mask = torch.zeros(40, 40, dtype=torch.bool); mask[10:20, 10:26] = True
        >>> int(gate_mask(mask, depth, backproject(depth, K), 30.0, 1.0).sum())
        100
    """
    valid = mask & (depth_mm > 0)
    n = int(valid.sum())
    if n == 0 or radius_frac <= 0:
        return mask
    ys, xs = torch.nonzero(valid, as_tuple=True)
    pts = xyz_mm[ys, xs]  # (M, 3) mm
    c = _centre(pts, size_mm)
    near = (pts - c).norm(dim=-1) <= radius_frac * size_mm
    kept = int(near.sum())
    if kept < min_keep_frac * n or n - kept < min_drop_frac * n:
        return mask
    out = mask & ~valid
    out[ys[near], xs[near]] = True
    return out


def _centre(pts: torch.Tensor, size_mm: float) -> torch.Tensor:
    """The coordinate-wise median (3,) mm of the points pts (M, 3) in their densest depth band of width size_mm."""
    _, inb = densest_band(pts[:, 2], float(size_mm))
    return pts[inb].median(0).values


def support_centre(mask: torch.Tensor, depth_mm: torch.Tensor, xyz_mm: torch.Tensor, size_mm: float):
    """The robust 3-D centre (3,) mm of the detection's points (see :func:`gate_mask`): the median of
    the mask's points with depth in their densest depth band of width size_mm; None without depth."""
    valid = mask & (depth_mm > 0)
    if not bool(valid.any()):
        return None
    return _centre(xyz_mm[valid], size_mm)


def predicted_mask(
    points_cam: torch.Tensor,
    K: torch.Tensor,
    depth_mm: torch.Tensor,
    tol_mm: float,
    kernel_lambda: float = 1.0,
    near_mm: float = 1.0,
) -> torch.Tensor:
    """The mask (H, W) bool a pose predicts: the splatted silhouette of the posed reference points
    points_cam (P, 3) mm (camera frame) with K (3, 3), less the pixels whose observed depth
    depth_mm (H, W) (0 = invalid) differs from the splatted depth by more than tol_mm (an occluder
    in front, the background behind); pixels without depth stay. Splatted in the points' own
    bounding box only (the full image is not rasterised).

    Example (a 5 x 5 grid of points at 500 mm, seen in front of a wall at 800 mm except one pixel):
        >>> K = torch.tensor([[500.0, 0, 20], [0, 500.0, 20], [0, 0, 1]])
        >>> g = torch.arange(-2.0, 3.0)
        >>> pts = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        >>> pts = torch.cat([pts, torch.full((25, 1), 500.0)], 1)  # 1 mm apart: 1 px at 500 mm
        >>> depth = torch.full((40, 40), 800.0); depth[18:23, 18:23] = 500.0; depth[20, 20] = 300.0
        >>> m = predicted_mask(pts, K, depth, 20.0)
        >>> int(m.sum()), bool(m[20, 20]), bool(m[18, 18])
        (24, False, True)
    """
    H, W = depth_mm.shape
    z = points_cam[:, 2]
    front = z > near_mm
    if not bool(front.any()):
        return torch.zeros(H, W, dtype=torch.bool, device=depth_mm.device)
    p = points_cam[front]
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    u0, v0 = max(int(torch.floor(u.min())) - 2, 0), max(int(torch.floor(v.min())) - 2, 0)
    u1, v1 = min(int(torch.ceil(u.max())) + 3, W), min(int(torch.ceil(v.max())) + 3, H)
    out = torch.zeros(H, W, dtype=torch.bool, device=depth_mm.device)
    if u1 <= u0 or v1 <= v0:
        return out
    Kw = K.clone()
    Kw[0, 2] -= u0
    Kw[1, 2] -= v0
    zp, V, _ = splat_depth(points_cam[None], Kw, v1 - v0, u1 - u0, kernel_lambda=kernel_lambda, near_mm=near_mm)
    zq = depth_mm[v0:v1, u0:u1]
    out[v0:v1, u0:u1] = V[0] & ((zq <= 0) | ((zq - zp[0]).abs() < tol_mm))
    return out
