"""Training-free refinement: batched coarse-to-fine projective ICP.

For all N hypotheses at once, each Gauss-Newton step
  1. transforms the (fused) reference points by the current poses and z-buffers them into the
     working crop (3x3 weighted splat energies); a point is *visible* when it lies within
     ``visibility_mm`` of the z-buffer at its pixel;
  2. associates every visible point with the query point at its pixel (projective data
     association), keeping only query pixels with depth inside the (dilated) detection mask and
     pairs closer than the current trimming radius (which shrinks geometrically from
     ``icp_radius_start * D`` to ``icp_radius_end * D`` over the steps);
  3. solves one damped 6x6 Gauss-Newton system per hypothesis for a rigid update about the
     object's current centre: point-to-plane rows (query normals) plus down-weighted
     point-to-point rows (robust at large misalignment), Tukey weights at the trimming radius;
  4. applies the update (rotation step clamped to ``max_step_deg``, translation to 0.3 D).

Units: mm; poses object-to-camera; R (N, 3, 3), t (N, 3).
"""
from __future__ import annotations

import math

import torch

from ..geometry import project, skew, so3_exp
from ..projection import transform_points, zbuffer
from .base import QueryContext


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary dilation of (H, W) bool with a (2r+1)^2 square."""
    if radius <= 0:
        return mask
    m = mask[None, None].float()
    return torch.nn.functional.max_pool2d(m, 2 * radius + 1, stride=1, padding=radius)[0, 0] > 0


class ICPRefiner:
    """Batched projective ICP (see the module docstring). ``config``: a PipelineConfig;
    ``steps`` = config.iterations * config.icp_iterations Gauss-Newton steps."""

    def __init__(self, config, point_to_point_weight: float = 0.2, visibility_frac: float = 0.03,
                 max_step_deg: float = 15.0, mask_dilation_px: int = 2):
        self.config = config
        self.pt2pt = point_to_point_weight
        self.visibility_frac = visibility_frac
        self.max_step_deg = max_step_deg
        self.mask_dilation_px = mask_dilation_px

    def refine(self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, steps: int | None = None,
               radius_start: float | None = None, radius_end: float | None = None):
        cfg = self.config
        steps = cfg.iterations * cfg.icp_iterations if steps is None else steps
        D = ctx.size_mm
        r0 = (cfg.icp_radius_start if radius_start is None else radius_start) * D
        r1 = (cfg.icp_radius_end if radius_end is None else radius_end) * D
        R, t = R.clone(), t.clone()
        for k in range(steps):
            radius = r0 * (r1 / r0) ** (k / max(steps - 1, 1))
            R, t = self.step(ctx, R, t, radius)
        return R, t

    def associate(self, ctx: QueryContext, R, t, radius_mm: float):
        """Pairs of the current poses: returns (cam (N,P,3) mm, q (N,P,3) mm, nq (N,P,3),
        weight (N,P) Tukey weight, 0 = no pair)."""
        pts = ctx.points_obj
        K = ctx.crop_K
        h, w = ctx.crop_hw
        cam = transform_points(pts, R, t)  # (N,P,3)
        zb = zbuffer(cam, K, h, w)  # (N,h,w)
        uv = project(cam, K)
        u = torch.round(uv[..., 0]).clamp(-1, w).long()
        v = torch.round(uv[..., 1]).clamp(-1, h).long()
        inb = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (cam[..., 2] > 1)
        uc, vc = u.clamp(0, w - 1), v.clamp(0, h - 1)
        pix = vc * w + uc  # (N,P)
        N = cam.shape[0]
        zpix = torch.gather(zb.reshape(N, -1), 1, pix)
        vis = inb & (cam[..., 2] <= zpix + max(3.0, self.visibility_frac * ctx.size_mm))
        region = dilate(ctx.crop_mask, self.mask_dilation_px) & (ctx.crop_depth_mm > 0)
        q = ctx.crop_xyz.reshape(-1, 3)[pix]  # (N,P,3)
        nq = ctx.crop_normals.reshape(-1, 3)[pix] if ctx.crop_normals is not None else torch.zeros_like(q)
        ok = vis & region.reshape(-1)[pix]
        dist = (cam - q).norm(dim=-1)
        ok = ok & (dist < radius_mm)
        wt = torch.where(ok, (1 - (dist / radius_mm) ** 2) ** 2, torch.zeros_like(dist))
        return cam, q, nq, wt

    def step(self, ctx: QueryContext, R, t, radius_mm: float):
        cam, q, nq, wt = self.associate(ctx, R, t, radius_mm)
        c = (R @ ctx.reference.center_obj.to(R.dtype)) + t  # (N,3) current object centre
        d = cam - c[:, None]  # (N,P,3)
        diff = cam - q
        # point-to-plane: r = n.(p - q); J = [d x n, n]
        has_n = (nq.abs().sum(-1) > 0).to(wt.dtype)
        w_pl = wt * has_n
        Jpl = torch.cat([torch.cross(d, nq, dim=-1), nq], -1)  # (N,P,6)
        rpl = (nq * diff).sum(-1)
        A = torch.einsum("np,npi,npj->nij", w_pl, Jpl, Jpl)
        b = torch.einsum("np,npi,np->ni", w_pl, Jpl, rpl)
        # point-to-point: r = p - q; J = [-[d]_x, I]
        if self.pt2pt > 0:
            w_pt = self.pt2pt * wt
            S = skew(d)  # (N,P,3,3)
            # J^T J = [[S^T S, -S^T], [-S, I]]; J^T r = [-S^T r, r]
            StS = torch.einsum("np,npki,npkj->nij", w_pt, S, S)
            Ssum = torch.einsum("np,npij->nij", w_pt, S)
            wsum = w_pt.sum(1)
            eye = torch.eye(3, dtype=R.dtype, device=R.device)
            A_pt = torch.cat(
                [torch.cat([StS, -Ssum.transpose(1, 2)], 2), torch.cat([-Ssum, wsum[:, None, None] * eye], 2)], 1
            )
            b_pt = torch.cat(
                [-torch.einsum("np,npki,npk->ni", w_pt, S, diff), torch.einsum("np,npk->nk", w_pt, diff)], 1
            )
            A = A + A_pt
            b = b + b_pt
        n_pairs = (wt > 0).sum(1)
        # Levenberg damping relative to the system's scale (rotation block in mm^2)
        tr = torch.diagonal(A, dim1=1, dim2=2).sum(-1).clamp_min(1e-9)
        lam = 1e-3 * tr / 6 + 1e-6
        A = A + lam[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device)
        x = -torch.linalg.solve(A, b[..., None])[..., 0]
        good = (n_pairs >= 12) & torch.isfinite(x).all(-1)
        x = torch.where(good[:, None], x, torch.zeros_like(x))
        wv, tv = x[:, :3], x[:, 3:]
        ang = wv.norm(dim=-1, keepdim=True)
        max_a = math.radians(self.max_step_deg)
        wv = wv * torch.clamp(max_a / ang.clamp_min(1e-12), max=1.0)
        tn = tv.norm(dim=-1, keepdim=True)
        max_t = 0.3 * ctx.size_mm
        tv = tv * torch.clamp(max_t / tn.clamp_min(1e-12), max=1.0)
        dR = so3_exp(wv)
        R_new = dR @ R
        t_new = (dR @ (t - c)[..., None])[..., 0] + c + tv
        return R_new, t_new
