"""Training-free refinement: batched coarse-to-fine projective ICP.

For all N hypotheses at once, each Gauss-Newton step
  1. transforms the (fused, subsampled) reference points by the current poses and z-buffers
     them into a crop of the query (3x3 weighted splat energies); a point is *visible* when it
     lies within max(``icp_visibility_min_mm``, ``icp_visibility_frac`` D) of the z-buffer at its pixel;
  2. associates every visible point with the query point at its pixel (projective data
     association + local search: the nearest query point among the 3x3 pixels at stride s around
     its pixel, s = 1 coarse / 2 fine, which also sees lateral offsets), keeping only query
     pixels with depth inside the (dilated) detection mask and pairs closer than the current
     trimming radius (which shrinks geometrically over the steps);
  3. solves one damped 6x6 Gauss-Newton system per hypothesis for a rigid update about the
     object's current centre: point-to-plane rows (query normals) plus down-weighted
     point-to-point rows (weight ``icp_point_to_point_weight``, robust at large misalignment),
     Tukey weights (1 - (d / r)^2)^2 at the trimming radius r; Marquardt damping
     ``icp_damping_rel`` x diagonal + ``icp_damping_abs`` (1 + mean diagonal); a hypothesis with
     fewer than ``icp_min_pairs`` pairs keeps its pose for that step;
  4. applies the update (rotation step clamped to ``icp_max_step_deg``, translation to
     ``icp_max_translation_frac`` D).

Four stages (see :class:`ICPRefiner.refine`; every constant is a field of PipelineConfig):
*coarse* (small crop, few points, wide radius) for all hypotheses, *fine* (working crop, all
points, narrow radius) for the ones the scorer keeps, *polish* (more steps at the narrowest
radius) for the best few after scoring, and *track* (fine, then polish steps) for a single
hypothesis from the previous frame.

Units: mm; poses object-to-camera; R (N, 3, 3), t (N, 3).
"""

from __future__ import annotations

import math

import torch

from ..config import config_value
from ..context import CropView, QueryContext
from ..geometry import cross, norm3, skew, skew_basis, so3_exp
from ..projection import transform_points, zbuffer_at_points
from ..shapes import check_poses
from ..windows import dilate


class ICPRefiner:
    """Batched projective ICP (see the module docstring) configured by a PipelineConfig."""

    #: the pipeline prunes hypotheses between "coarse" and "fine", polishes the best few, tracks
    stages: tuple[str, ...] = ("coarse", "fine", "polish", "track")

    def __init__(
        self,
        config,
        point_to_point_weight: float | None = None,
        visibility_frac: float | None = None,
        max_step_deg: float | None = None,
        mask_dilation_px: int | None = None,
        search_px: tuple | None = None,
    ):
        """Constants from ``config`` (a PipelineConfig, fields ``icp_*``); an argument given here
        overrides its field."""
        self.config = config
        self.pt2pt = config_value(config, point_to_point_weight, "icp_point_to_point_weight")
        self.visibility_frac = config_value(config, visibility_frac, "icp_visibility_frac")
        self.max_step_deg = config_value(config, max_step_deg, "icp_max_step_deg")
        self.mask_dilation_px = config_value(config, mask_dilation_px, "icp_mask_dilation_px")
        self.search_px = config_value(config, search_px, "icp_search_stride_px")

    # -- the Refiner protocol -------------------------------------------------------------
    def refine(
        self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, stage: str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine N poses. ``stage``: "coarse", "fine", "polish", "track" (fine, then
        track_polish_steps polish steps) or None / "full" (coarse then fine)."""
        check_poses(R, t, "ICPRefiner.refine")
        cfg = self.config
        stage = stage or "full"
        if stage in ("coarse", "full"):
            R, t = self.run(ctx, R, t, **self._stage_args("coarse"))
        if stage in ("fine", "full", "track"):  # track: the fine stage, then polish steps
            R, t = self.run(ctx, R, t, **self._stage_args("fine"))
        if stage in ("polish", "track"):
            steps = cfg.polish_steps if stage == "polish" else cfg.track_polish_steps
            R, t = self.run(ctx, R, t, steps, *cfg.polish_radius, size=None, n_points=None, search_px=self.search_px[1])
        return R, t

    def refine_early(
        self, ctx: QueryContext, R: torch.Tensor, t: torch.Tensor, stage: str, early: tuple[int, int] | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The "coarse" or "fine" stage with early stopping (see :meth:`_run`): (R, t, kept), kept
        the indices of the returned poses in the input (None: all of them, the same as :meth:`refine`)."""
        check_poses(R, t, "ICPRefiner.refine_early")
        if stage not in ("coarse", "fine"):
            raise ValueError(f"refine_early: stage must be 'coarse' or 'fine', got {stage!r}")
        return self._run(ctx, R, t, **self._stage_args(stage), early=early)

    def _stage_args(self, stage: str) -> dict:
        """The :meth:`run` arguments of the "coarse" or "fine" stage (steps, trimming radii, crop
        size, reference points, local-search stride) from the config."""
        cfg = self.config
        if stage == "coarse":
            return dict(
                steps=cfg.coarse_steps,
                radius_start=cfg.coarse_radius[0],
                radius_end=cfg.coarse_radius[1],
                size=cfg.coarse_size,
                n_points=cfg.coarse_points,
                search_px=self.search_px[0],
                search_last=cfg.icp_coarse_search_last_steps,
            )
        return dict(
            steps=cfg.fine_steps,
            radius_start=cfg.fine_radius[0],
            radius_end=cfg.fine_radius[1],
            size=None,
            n_points=cfg.fine_points,
            search_px=self.search_px[1],
        )

    def run(
        self,
        ctx: QueryContext,
        R,
        t,
        steps: int,
        radius_start: float,
        radius_end: float,
        size: int | None = None,
        n_points: int | None = None,
        search_px: int = 0,
        search_last: int | None = None,
    ):
        """``steps`` Gauss-Newton steps, trimming radius from radius_start * D to radius_end * D
        (geometric), in the crop view of side ``size`` px with ``n_points`` reference points;
        the local search (stride ``search_px``) in the last ``search_last`` steps (None = all)."""
        return self._run(ctx, R, t, steps, radius_start, radius_end, size, n_points, search_px, search_last)[:2]

    def _run(
        self,
        ctx: QueryContext,
        R,
        t,
        steps: int,
        radius_start: float,
        radius_end: float,
        size: int | None = None,
        n_points: int | None = None,
        search_px: int = 0,
        search_last: int | None = None,
        early: tuple[int, int] | None = None,
    ):
        """:meth:`run`, with early stopping: ``early`` = (after, keep): after ``after`` steps only
        the ``keep`` hypotheses of each detection that fit best go on (in index order; the others
        stop there), the fit of a pose being the mean Tukey weight of its visible points in that
        step's association (1 = every visible point on the query surface, 0 = none paired: points
        spilling outside the detection or far from its surface lower it). Returns (R, t, kept):
        kept (M,) long, the input indices of the returned poses, or None when none stopped."""
        view = ctx.view(size)
        pts = ctx.subset(n_points)[0]
        D = ctx.size_mm
        r0, r1 = radius_start * D, radius_end * D
        region = dilate(view.mask, self.mask_dilation_px) & (view.depth_mm > 0)
        kept = None
        for k in range(steps):
            radius = r0 * (r1 / r0) ** (k / max(steps - 1, 1))
            sp = search_px if search_last is None or k >= steps - search_last else 0
            stop_here = early is not None and k + 1 == early[0] and k + 1 < steps
            R, t, fit = self._step(ctx, view, region, pts, R, t, radius, sp, with_fit=stop_here)
            if stop_here:
                G = ctx.groups or 1
                n = R.shape[0] // G
                if int(early[1]) < n:
                    top = torch.topk(fit.reshape(G, n), int(early[1]), dim=1).indices.sort(1).values
                    kept = (top + torch.arange(G, device=top.device)[:, None] * n).reshape(-1)
                    R, t = R[kept], t[kept]
        return R, t, kept

    def _padded(self, ctx: QueryContext, view: CropView, region, pad: int):
        """The view's query points and normals, padded by ``pad`` px and flattened ((h+2p)(w+2p), 3),
        and whether each pixel has a normal ((h+2p)(w+2p),) float 0 / 1 (the point-to-plane rows'
        mask, read with one gather per point); pixels outside the association region (no depth,
        outside the dilated detection) are put 1e6 mm away so they never pair. Cached per view and pad."""
        key = ("icp_padded", view.size, pad, self.mask_dilation_px)
        if key not in ctx.extras:
            far = torch.full_like(view.xyz, 1e6)
            X = torch.where(region[..., None], view.xyz, far)
            # channels first for the padding of the two pixel axes; stacked views: one padded grid
            # per detection, flattened one after the other (detection g at offset g (h+2p)(w+2p))
            X = torch.nn.functional.pad(X.movedim(-1, -3), (pad, pad, pad, pad), value=1e6).movedim(-3, -1)
            Nn = torch.nn.functional.pad(view.normals.movedim(-1, -3), (pad, pad, pad, pad)).movedim(-3, -1)
            Nn = Nn.reshape(-1, 3).contiguous()
            has_normal = ((Nn * Nn).sum(-1) > 0).to(Nn.dtype)
            ctx.extras[key] = (X.reshape(-1, 3).contiguous(), Nn, has_normal)
        return ctx.extras[key]

    def _neighbourhoods(self, ctx: QueryContext, view: CropView, region, sp: int):
        """For the local search at stride ``sp``: (table (M, 36) = [-2 Xn_x, -2 Xn_y, -2 Xn_z (M, 9)
        each, Xsq (M, 9)], centre (3,) mm, offs (9,) long) with M = (h+2p)(w+2p), p = sp + 1:
        Xn[m, j] (mm) = the padded query point at flat pixel m + offs[j] minus ``centre`` (the mean
        query point of the region; 1e6 mm where outside the region or the grid), Xsq its squared
        norm, so that one contiguous row gather per point fetches its 3x3 candidates and the
        distances come from three multiply-adds (|c - x|^2 = |c|^2 - 2 c.x + |x|^2, centred to
        keep float32 precise). Cached per view and stride."""
        key = ("icp_nbhd", view.size, sp, self.mask_dilation_px)
        if key not in ctx.extras:
            pad = sp + 1
            X = self._padded(ctx, view, region, pad)[0]
            h, w = view.hw
            Hp, Wp = h + 2 * pad, w + 2 * pad
            o = (-sp, 0, sp)
            offs = torch.tensor([dv * Wp + du for dv in o for du in o], device=X.device)
            # one table per detection (stacked views: G tables one after the other, G centres)
            parts = [self._neighbourhood_table(Xg, Hp, Wp, sp) for Xg in X.reshape(-1, Hp * Wp, 3)]
            table = torch.cat([p[0] for p in parts], 0) if len(parts) > 1 else parts[0][0]
            centre = torch.stack([p[1] for p in parts]) if ctx.groups is not None else parts[0][1]
            ctx.extras[key] = (table, centre, offs)
        return ctx.extras[key]

    @staticmethod
    def _neighbourhood_table(X, Hp: int, Wp: int, sp: int):
        """(table (Hp Wp, 36), centre (3,)) of one detection's padded query points X (Hp Wp, 3)."""
        real = X[:, 2] < 1e5
        centre = X[real].mean(0) if bool(real.any()) else torch.zeros(3, dtype=X.dtype, device=X.device)
        Xc = torch.where(real[:, None], X - centre, X)
        G = torch.nn.functional.pad(Xc.reshape(Hp, Wp, 3).permute(2, 0, 1), (sp, sp, sp, sp), value=1e6)
        o = (-sp, 0, sp)
        shifted = [G[:, sp + dv : sp + dv + Hp, sp + du : sp + du + Wp] for dv in o for du in o]  # (3, Hp, Wp) each
        Xn = torch.stack(shifted, 0).permute(2, 3, 0, 1).reshape(Hp * Wp, 9, 3).contiguous()
        Xsq = (Xn * Xn).sum(-1)
        # one row of 36 floats per pixel, coordinate-major: -2 x, -2 y, -2 z of the 9 centred
        # candidates (9 each; the factor -2 is exact) and their |x|^2 (9), so that
        # |c - x|^2 - |c|^2 = |x|^2 - 2 c.x is three multiply-adds over 9 contiguous floats
        return torch.cat([(-2 * Xn).transpose(1, 2).reshape(-1, 27), Xsq], 1).contiguous(), centre

    def associate(self, ctx: QueryContext, view: CropView, region, pts, R, t, radius_mm: float, search_px: int = 0):
        """Pairs at the current poses: (cam (N,P,3) mm, q (N,P,3) mm, nq (N,P,3), weight (N,P),
        Tukey weight, 0 = no pair)."""
        return self._associate(ctx, view, region, pts, R, t, radius_mm, search_px)[:4]

    def _associate(self, ctx: QueryContext, view: CropView, region, pts, R, t, radius_mm: float, search_px: int = 0):
        """:meth:`associate`, the visible points (N,P) bool and whether each pair's query pixel has a
        normal (N,P) float 0 / 1."""
        h, w = view.hw
        N = R.shape[0]
        cam = transform_points(pts, R, t)  # (N,P,3)
        # splat z-buffer read at each point's own pixel (no full (N,h,w) image needed)
        cfg = self.config
        K = view.K if ctx.groups is None else ctx.per_hypothesis(view.K, N)  # (3,3) | (N,3,3)
        zpix, u, v, inb = zbuffer_at_points(cam, K, h, w, kernel_lambda=cfg.splat_lambda, near_mm=cfg.splat_near_mm)
        vis = inb & (cam[..., 2] <= zpix + max(cfg.icp_visibility_min_mm, self.visibility_frac * ctx.size_mm))
        u = u.clamp(-1, w)
        v = v.clamp(-1, h)
        # association: the nearest (3-D) query point with depth inside the detection among the
        # 3x3 pixels at stride sp around the point's pixel (sp = 0: plain projective)
        sp = int(search_px)
        pad = sp + 1
        X, Nn, has_normal = self._padded(ctx, view, region, pad)
        Wp = w + 2 * pad
        base = (v + pad) * Wp + (u + pad)  # (N,P), valid for u, v in [-1, w] x [-1, h]
        if ctx.groups is not None:  # each hypothesis reads its own detection's padded grid
            grid = torch.arange(ctx.groups, device=base.device) * ((h + 2 * pad) * Wp)
            base = base + ctx.per_hypothesis(grid, N)[:, None]
        if sp <= 0:
            bpix = base
            q = X.index_select(0, bpix.reshape(-1)).reshape(*bpix.shape, 3)
            dist = norm3(cam - q)
        else:
            table, centre, offs = self._neighbourhoods(ctx, view, region, sp)
            if ctx.groups is not None:
                centre = ctx.per_hypothesis(centre, N)[:, None, :]  # (N,1,3)
            rows = table.index_select(0, base.reshape(-1)).reshape(*base.shape, 36)
            camc = cam - centre
            # (N,P,9) = |c - x|^2 - |c|^2 = |x|^2 - 2 c.x over the 9 candidates
            d2 = torch.addcmul(rows[..., 27:], rows[..., 0:9], camc[..., 0:1])
            d2 = torch.addcmul(d2, rows[..., 9:18], camc[..., 1:2])
            d2 = torch.addcmul(d2, rows[..., 18:27], camc[..., 2:3])
            d2min, best = d2.min(-1)  # (N,P)
            bpix = base + offs[best]
            q = X.index_select(0, bpix.reshape(-1)).reshape(*bpix.shape, 3)  # the chosen query point (mm)
            dist = (d2min + (camc * camc).sum(-1)).clamp_min(0).sqrt()
        flat = bpix.reshape(-1)
        nq = Nn.index_select(0, flat).reshape(*bpix.shape, 3)
        hasn = has_normal.index_select(0, flat).reshape(bpix.shape)  # (N,P) 1 where nq is a normal
        ok = vis & (dist < radius_mm)
        # masked by a product (dist >= 0 and the Tukey weight are finite: x * 0 = 0, x * 1 = x exactly;
        # about 3x cheaper than torch.where on the CPU)
        okf = ok.to(dist.dtype)
        dist = dist * okf
        wt = (1 - (dist / radius_mm) ** 2) ** 2 * okf
        return cam, q, nq, wt, vis, hasn

    def step(self, ctx: QueryContext, view: CropView, region, pts, R, t, radius_mm: float, search_px: int = 0):
        """One Gauss-Newton step of all N poses: (R (N,3,3), t (N,3) mm)."""
        return self._step(ctx, view, region, pts, R, t, radius_mm, search_px)[:2]

    def _step(
        self,
        ctx: QueryContext,
        view: CropView,
        region,
        pts,
        R,
        t,
        radius_mm: float,
        search_px: int = 0,
        with_fit: bool = False,
    ):
        """:meth:`step`, and each pose's fit (N,) at the pose it started from: the mean Tukey
        weight of its visible points (see :meth:`_run`); None unless ``with_fit``."""
        cam, q, nq, wt, vis, hasn = self._associate(ctx, view, region, pts, R, t, radius_mm, search_px)
        basis = skew_basis(R.dtype, R.device)
        c = (R @ ctx.reference.center_obj.to(R.dtype)) + t  # (N,3) current object centre
        N, P = cam.shape[:2]
        # G = [d, r, 1] (N,P,7) for the point-to-point sums below, written in place: d = p - c and
        # r = p - q are its column views (no separate tensors, no concatenation)
        G = torch.empty((N, P, 7), dtype=cam.dtype, device=cam.device)
        d = torch.sub(cam, c[:, None], out=G[..., 0:3])  # (N,P,3)
        diff = torch.sub(cam, q, out=G[..., 3:6])
        G[..., 6] = 1.0
        # point-to-plane: r = n.(p - q); J = [d x n, n]. One product gives A = J^T W J and
        # b = J^T W r: F = [J, r] (N,P,7), F^T W F = [[A, b], [b^T, .]] (F's columns written in place)
        w_pl = wt * hasn  # point-to-plane rows only where the query pixel has a normal
        F = torch.empty((N, P, 7), dtype=cam.dtype, device=cam.device)
        cross(d, nq, out=F[..., 0:3])
        F[..., 3:6] = nq
        torch.sum(nq * diff, -1, keepdim=True, out=F[..., 6:7])
        M = (F * w_pl[..., None]).transpose(1, 2) @ F  # (N,7,7)
        A = M[:, :6, :6]
        b = M[:, :6, 6]
        if self.pt2pt > 0:
            # point-to-point: r = p - q; J = [-[d]_x, I]:
            # J^T J = [[|d|^2 I - d d^T, [d]_x], [-[d]_x, I]],  J^T r = [d x r, r]; all sums
            # from one product: G = [d, r, 1] (N,P,7), G^T W G holds sum w d d^T, sum w d r^T,
            # sum w d, sum w r, sum w
            wp = self.pt2pt * wt
            S = (G * wp[..., None]).transpose(1, 2) @ G  # (N,7,7)
            dd, de = S[:, :3, :3], S[:, :3, 3:6]
            swd, swr, sw = S[:, :3, 6], S[:, 3:6, 6], S[:, 6, 6]
            eye = torch.eye(3, dtype=R.dtype, device=R.device)
            tr = torch.diagonal(dd, dim1=1, dim2=2).sum(-1)
            Sx = skew(swd)
            A_pt = torch.cat(
                [torch.cat([tr[:, None, None] * eye - dd, Sx], 2), torch.cat([-Sx, sw[:, None, None] * eye], 2)], 1
            )
            dxr = -(de.reshape(-1, 9) @ basis.T)  # sum w d x r: (de_12 - de_21, de_20 - de_02, de_01 - de_10)
            A = A + A_pt
            b = b + torch.cat([dxr, swr], 1)
        n_pairs = (wt > 0).sum(1)
        # Marquardt damping (relative to each diagonal entry, so that weakly constrained
        # directions are not swamped by the rotation block's mm^2 scale) + a tiny absolute term
        diag = torch.diagonal(A, dim1=1, dim2=2)
        cfg = self.config
        A = A + torch.diag_embed(cfg.icp_damping_rel * diag + cfg.icp_damping_abs * (1 + diag.mean(-1, keepdim=True)))
        x = -torch.linalg.solve(A, b[..., None])[..., 0]
        good = (n_pairs >= cfg.icp_min_pairs) & torch.isfinite(x).all(-1)
        x = torch.where(good[:, None], x, 0.0)
        wv, tv = x[:, :3], x[:, 3:]
        ang = wv.norm(dim=-1, keepdim=True)
        wv = wv * torch.clamp(math.radians(self.max_step_deg) / ang.clamp_min(1e-12), max=1.0)
        tn = tv.norm(dim=-1, keepdim=True)
        tv = tv * torch.clamp(cfg.icp_max_translation_frac * ctx.size_mm / tn.clamp_min(1e-12), max=1.0)
        dR = so3_exp(wv)
        R_new = dR @ R
        t_new = (dR @ (t - c)[..., None])[..., 0] + c + tv
        # how well the pose's visible points are explained: their mean Tukey weight (the early stop's ranking)
        fit = None
        if with_fit:
            fit = wt.sum(1) / vis.sum(1).clamp_min(1).to(wt.dtype)
        return R_new, t_new, fit
