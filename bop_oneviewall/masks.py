"""Repair of the detection mask before estimation: the query points a wrong mask brings in.

Real proposals leak into the background or onto an occluder, or cover only part of the object. The
reference knows the object's size D (mm), and the depth knows which of the mask's points can belong
to one object of that size: :func:`gate_mask` keeps the mask's pixels whose 3-D point lies within
``radius_frac`` D of a robust centre of the mask's densest depth band, and the pixels without depth
(nothing is known against them). A leak onto the table the object stands on lies at the object's own
depth, where the gate cannot see it: :func:`support_plane_cut` finds the dominant plane around the
detection (RANSAC) and drops the mask's pixels on it when the rest of the mask lies in front of it.
Every later stage (the translation guess, the ICP's association region, the scorer's inlier and
outside terms, the evidence gate) sees the repaired mask.

Units: mm (depth, points, D); masks (H, W) bool.
"""

from __future__ import annotations

import torch

from .projection import splat_depth
from .windows import dilate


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


def support_plane_cut(
    mask: torch.Tensor,
    depth_mm: torch.Tensor,
    xyz_mm: torch.Tensor,
    window: tuple[float, float, float],
    tol_mm: float,
    generator: torch.Generator | None = None,
    n_trials: int = 128,
    n_rank: int = 1024,
    min_support_frac: float = 0.3,
    max_cut_frac: float = 0.5,
    min_cut_frac: float = 0.1,
    min_front_frac: float = 0.9,
) -> torch.Tensor:
    """The detection mask (H, W) bool without its pixels on the surface the object stands on.

    An RGB segmentation leaks onto the table around the object's base, at the object's own depth
    (the depth gate, :func:`gate_mask`, cannot see it). The dominant plane of the points with depth
    in the square ``window`` (x0, y0, side) px around the detection but outside its mask (dilated by
    2 px) is found by RANSAC (``n_trials`` planes through 3 random points, ranked on ``n_rank`` random
    ones, seeded by ``generator``; the best refitted to its inliers by least squares); when it holds
    at least ``min_support_frac`` of those points (the surroundings are mostly that surface), the mask's
    pixels whose point lies within ``tol_mm`` of the plane are dropped, if they are at least
    ``min_cut_frac`` and at most ``max_cut_frac`` of the mask's points with depth and if at least
    ``min_front_frac`` of the remaining ones lie in front of the plane (between it and the camera:
    the plane supports the object or lies behind it; a face of the object itself has the object
    behind it); else the mask is returned unchanged.
    Pixels without depth are kept.

    Example (a box 40 mm high standing on a tilted table, its mask leaking onto the table):
        >>> from bop_oneviewall.geometry import backproject
        >>> K = torch.tensor([[500.0, 0, 40], [0, 500.0, 40], [0, 0, 1]])
        >>> v = torch.arange(80.0)[:, None].expand(80, 80)
        >>> depth = 600.0 + 2.0 * (v - 40)  # the table, farther towards the bottom of the image
        >>> depth = depth.clone(); depth[30:50, 30:50] -= 40.0  # the box, in front of it
        >>> mask = torch.zeros(80, 80, dtype=torch.bool); mask[28:52, 28:52] = True  # leaks 2 px
        >>> cut = support_plane_cut(mask, depth, backproject(depth, K), (10.0, 10.0, 60.0), 5.0,
        ...                         torch.Generator().manual_seed(0))
        >>> int(mask.sum()), int(cut.sum()), bool(cut[30:50, 30:50].all())
        (576, 400, True)
    """
    H, W = depth_mm.shape
    x0, y0, side = window
    u0, v0 = max(int(x0), 0), max(int(y0), 0)
    u1, v1 = min(int(x0 + side) + 1, W), min(int(y0 + side) + 1, H)
    if u1 <= u0 or v1 <= v0:
        return mask
    # everything in the window only (the mask lies inside it: it is the box's window)
    m_w, z_w, X_w = mask[v0:v1, u0:u1], depth_mm[v0:v1, u0:u1], xyz_mm[v0:v1, u0:u1]
    valid = m_w & (z_w > 0)
    n_mask = int(valid.sum())
    if n_mask == 0:
        return mask
    # a mask reaching out of the window with depth: left alone (the full image is read only when the
    # mask has pixels outside the window at all)
    if int(mask.sum()) != int(m_w.sum()) and n_mask < int((mask & (depth_mm > 0)).sum()):
        return mask
    ring = (z_w > 0) & ~dilate(m_w, 2)
    pts = X_w[ring].double()  # (M, 3) mm
    M = pts.shape[0]
    if M < 50:
        return mask
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    # the trials are ranked on at most n_rank of the surrounding points (a random subset)
    sub = pts if M <= n_rank else pts[torch.randint(0, M, (n_rank,), generator=gen).to(pts.device)]
    idx = torch.randint(0, sub.shape[0], (n_trials, 3), generator=gen).to(pts.device)
    p = sub[idx]  # (T, 3, 3)
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = torch.linalg.cross(e1, e2)
    area = n.norm(dim=-1)
    # a triple of (nearly) collinear or repeated points spans no plane: it never wins
    spans = area > 0.05 * e1.norm(dim=-1) * e2.norm(dim=-1) + 1e-9
    n = n / area[:, None].clamp_min(1e-9)
    d = -(n * p[:, 0]).sum(-1)
    inl = torch.where(spans, ((sub @ n.T + d).abs() < tol_mm).sum(0), -1)  # (T,) points of each plane
    best = int(torch.argmax(inl))
    on = (pts @ n[best] + d[best]).abs() < tol_mm
    if int(on.sum()) < 3:
        return mask
    q = pts[on]
    c = q.mean(0)
    nn = torch.linalg.eigh((q - c).T @ (q - c))[1][:, 0]  # the normal of the least-squares plane
    dd = -float(nn @ c)
    if float(((pts @ nn + dd).abs() < tol_mm).double().mean()) < min_support_frac:
        return mask
    ys, xs = torch.nonzero(valid, as_tuple=True)
    dist = X_w[ys, xs].double() @ nn + dd  # signed: > 0 on the camera's side when dd > 0
    on_mask = dist.abs() < tol_mm
    n_cut = int(on_mask.sum())
    if n_cut < min_cut_frac * n_mask or n_cut > max_cut_frac * n_mask:
        return mask
    front = (dist * dd > 0) & ~on_mask  # the camera (the origin) is on the side where n.0 + d = dd
    if int(front.sum()) < min_front_frac * (n_mask - n_cut):
        return mask
    ys, xs = ys + v0, xs + u0
    out = mask.clone()
    out[ys[on_mask], xs[on_mask]] = False
    return out
