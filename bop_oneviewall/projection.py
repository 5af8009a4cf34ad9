"""The projection module Pi: relative pose transform, mirror fusion, weighted z-buffer splatting
and the symmetry self-check.

Units: mm for points and depth, pixels for images. All hypotheses of a query go through one
batched call (no Python loop over hypotheses or points); computation happens on the device of
the input tensors.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import MIRROR_PLANES, SPLAT_KERNEL_MM, SPLAT_LAMBDA
from .geometry import as_tensor, project

_PLANE_AXIS = {"x": 0, "y": 1, "z": 2}


def transform_points(points_obj: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Object-frame points (P, 3) mm to the camera frames of N poses: (N, P, 3) = R p + t.

    With reference camera points X_r and reference pose P_r, the paper's relative transform
    p' = R_n R_r^T (p - t_r) + t_n is ``transform_points(R_r^T (X_r - t_r), R_n, t_n)``.
    """
    return torch.einsum("nij,pj->npi", R, points_obj) + t[:, None, :]


def relative_transform(points_ref_cam, R_ref, t_ref, R, t) -> torch.Tensor:
    """Reference-camera points (P, 3) mm -> hypothesis cameras (N, P, 3):
    p' = R_n R_r^T (p - t_r) + t_n."""
    points_obj = (points_ref_cam - t_ref) @ R_ref  # R_r^T (p - t_r), row form
    return transform_points(points_obj, R, t)


def mirror_points(points_obj: torch.Tensor, plane: str) -> torch.Tensor:
    """Reflect object-frame points (P, 3) across the plane x=0, y=0 or z=0 (negate that axis)."""
    if plane not in _PLANE_AXIS:
        raise ValueError(f"mirror plane must be one of {MIRROR_PLANES}, got {plane!r}")
    s = torch.ones(3, dtype=points_obj.dtype, device=points_obj.device)
    s[_PLANE_AXIS[plane]] = -1
    return points_obj * s


def grey(colors: torch.Tensor) -> torch.Tensor:
    """(P, 3) colours -> (P, 3) grey = mean(R, G, B) in every channel (the code's aggregate)."""
    return colors.mean(-1, keepdim=True).expand_as(colors).contiguous()


def mirror_fuse(points_obj: torch.Tensor, colors: torch.Tensor, plane: str | None):
    """Mirror fusion: append the reflection of the object-frame points across ``plane`` (None =
    no fusion) with grey colours. Returns (points (P', 3), colors (P', 3), is_mirrored (P',) bool);
    originals first."""
    P = points_obj.shape[0]
    if plane is None or plane == "none":
        return points_obj, colors, torch.zeros(P, dtype=torch.bool, device=points_obj.device)
    pts = torch.cat([points_obj, mirror_points(points_obj, plane)], 0)
    col = torch.cat([colors, grey(colors)], 0)
    mir = torch.cat(
        [torch.zeros(P, dtype=torch.bool, device=pts.device), torch.ones(P, dtype=torch.bool, device=pts.device)]
    )
    return pts, col, mir


@dataclass
class SplatOutput:
    """xyz (N, H, W, 3) camera-frame mm of the winning point (0 where empty); rgb (N, H, W, 3)
    its colour (0 where empty; dtype of the colours given); valid (N, H, W) bool; index
    (N, H, W) long, the winning point's index in P (-1 where empty)."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    valid: torch.Tensor
    index: torch.Tensor

    def __iter__(self):  # allows ``xyz, rgb, valid = splat(...)`` (index dropped)
        return iter((self.xyz, self.rgb, self.valid))


def _kernel(device, dtype):
    k = torch.tensor(SPLAT_KERNEL_MM, dtype=dtype, device=device)  # [dv+1, du+1]
    dv, du = torch.meshgrid(torch.arange(-1, 2, device=device), torch.arange(-1, 2, device=device), indexing="ij")
    return du.reshape(-1), dv.reshape(-1), k.reshape(-1)


def _candidates(points_cam, K, height, width, kernel_lambda=SPLAT_LAMBDA, near_mm=1.0):
    """Splat candidates of (N, P, 3) points: flat pixel index in (N*H*W), energy E = z + lambda*K
    and flat point index (n*P + i), for the in-image 3x3 neighbours of every point with z > near."""
    if points_cam.dim() != 3 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must be (N, P, 3), got {tuple(points_cam.shape)}")
    N, P, _ = points_cam.shape
    device, dtype = points_cam.device, points_cam.dtype
    K = as_tensor(K, dtype=dtype, device=device)
    uv = project(points_cam, K)  # (N,P,2)
    z = points_cam[..., 2]
    u0 = torch.round(uv[..., 0])
    v0 = torch.round(uv[..., 1])
    ok = (z > near_mm) & torch.isfinite(u0) & torch.isfinite(v0)
    # clamp far-away coordinates so that integer conversion is safe; they fail the bounds test
    u0 = torch.where(ok, u0, torch.full_like(u0, -10)).clamp(-10, width + 10).long()
    v0 = torch.where(ok, v0, torch.full_like(v0, -10)).clamp(-10, height + 10).long()
    du, dv, kv = _kernel(device, dtype)  # (9,)
    uu = u0[..., None] + du  # (N,P,9)
    vv = v0[..., None] + dv
    inside = ok[..., None] & (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    energy = z[..., None] + kernel_lambda * kv  # (N,P,9)
    n_idx = torch.arange(N, device=device)[:, None, None]
    flat = (n_idx * height + vv) * width + uu  # (N,P,9)
    cand = (n_idx * P + torch.arange(P, device=device)[None, :, None]).expand(N, P, 9)
    return flat[inside], energy[inside], cand[inside]


def zbuffer(points_cam: torch.Tensor, K: torch.Tensor, height: int, width: int,
            kernel_lambda: float = SPLAT_LAMBDA) -> torch.Tensor:
    """Minimal splat energy per pixel (N, H, W) (mm; inf where empty): the z-buffer of
    :func:`splat` without the winner retrieval."""
    N = points_cam.shape[0]
    flat, energy, _ = _candidates(points_cam, K, height, width, kernel_lambda)
    emin = torch.full((N * height * width,), float("inf"), dtype=points_cam.dtype, device=points_cam.device)
    return emin.scatter_reduce(0, flat, energy, reduce="amin", include_self=True).reshape(N, height, width)


def splat(
    points_cam: torch.Tensor,
    colors: torch.Tensor | None,
    K: torch.Tensor,
    height: int,
    width: int,
    *,
    kernel_lambda: float = SPLAT_LAMBDA,
    near_mm: float = 1.0,
) -> SplatOutput:
    """Weighted z-buffer 3x3 splatting of N point sets into N images, in one batched call.

    points_cam (N, P, 3) mm; colors (P, 3) or (N, P, 3) (any float range) or None;
    K (3, 3) or (N, 3, 3) (per-hypothesis crops); output size height x width.
    Each point with z > near_mm projects to (u, v), rounded to the pixel (u0, v0) (pixel centres
    at integers), and competes for the 9 pixels (u0+du, v0+dv) with energy
    E = z + lambda * K[dv][du] (K in mm: 0 centre, 1 edge, 2 corner neighbours). Per pixel the
    point of minimal E wins (ties: the lower point index); its camera XYZ and colour are written.
    Implementation: two scatter_reduce(amin) passes over the flattened (N*H*W) buffer.
    """
    N, P, _ = points_cam.shape
    device, dtype = points_cam.device, points_cam.dtype
    flat, energy, cand = _candidates(points_cam, K, height, width, kernel_lambda, near_mm)
    total = N * height * width
    emin = torch.full((total,), float("inf"), dtype=dtype, device=device)
    emin = emin.scatter_reduce(0, flat, energy, reduce="amin", include_self=True)
    win = energy <= emin[flat]  # candidates achieving the minimum
    big = N * P
    best = torch.full((total,), big, dtype=torch.long, device=device)
    best = best.scatter_reduce(0, flat[win], cand[win], reduce="amin", include_self=True)
    valid = best < big
    best_c = torch.where(valid, best, torch.zeros_like(best))
    pts_flat = points_cam.reshape(N * P, 3)
    xyz = torch.where(valid[:, None], pts_flat[best_c], torch.zeros((), dtype=dtype, device=device))
    if colors is None:
        rgb = torch.zeros_like(xyz)
    else:
        colors = as_tensor(colors, device=device)
        if colors.dim() == 2:  # shared by all hypotheses
            col = colors[best_c % P]
        else:
            col = colors.reshape(N * P, -1)[best_c]
        rgb = torch.where(valid[:, None], col, torch.zeros((), dtype=col.dtype, device=device))
    index = torch.where(valid, best_c % P, torch.full_like(best_c, -1))
    return SplatOutput(
        xyz=xyz.reshape(N, height, width, 3),
        rgb=rgb.reshape(N, height, width, -1),
        valid=valid.reshape(N, height, width),
        index=index.reshape(N, height, width),
    )


def project_reference(points_obj, colors, R, t, K, height, width) -> SplatOutput:
    """Pi for object-frame (already fused) points (P, 3): transform by N poses and splat.
    R (N,3,3), t (N,3) mm, K (3,3)|(N,3,3)."""
    return splat(transform_points(points_obj, R, t), colors, K, height, width)


def self_check_distortions(points_obj, colors, R_ref, t_ref, K_ref, depth_ref_mm, valid_ref, size_mm):
    """Symmetry self-check. For each candidate plane (x, y, z) and "none": fuse, self-project at
    the reference pose P_r with the reference K, and measure the mean absolute depth discrepancy
    (mm) against the reference depth over the valid reference pixels, normalised by the object
    size D (mm). All four candidates are splatted in one batched call.

    points_obj (P,3) mm, colors (P,3), R_ref (3,3), t_ref (3,) mm, K_ref (3,3),
    depth_ref_mm (H,W), valid_ref (H,W) bool, size_mm float. Returns {plane: distortion}.
    """
    H, W = depth_ref_mm.shape
    P = points_obj.shape[0]
    # one batch of 4 "hypotheses", each with its own point set (originals + mirror, or
    # originals twice for "none" so that every batch row has 2P points)
    sets = [torch.cat([points_obj, mirror_points(points_obj, p)], 0) for p in MIRROR_PLANES]
    sets.append(torch.cat([points_obj, points_obj], 0))
    pts = torch.stack(sets, 0)  # (4, 2P, 3) object frame
    cam = torch.einsum("ij,npj->npi", R_ref, pts) + t_ref
    out = splat(cam, None, K_ref, H, W)
    zproj = out.xyz[..., 2]
    m = valid_ref[None] & out.valid
    diff = (zproj - depth_ref_mm[None]).abs()
    # pixels of the reference that received no point count as a full-size miss
    miss = valid_ref[None] & ~out.valid
    err = (diff * m).sum((1, 2)) + miss.sum((1, 2)) * size_mm
    err = err / valid_ref.sum().clamp_min(1) / size_mm
    names = list(MIRROR_PLANES) + ["none"]
    return {n: float(e) for n, e in zip(names, err)}
