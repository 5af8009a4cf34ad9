"""bop_oneviewall.refine: the ICP refiner converges from perturbed poses (synthetic renders),
batched = one-by-one, deterministic, and the QueryContext / bad-input handling."""

import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.geometry import rotation_angle_deg, so3_exp
from bop_oneviewall.context import build_context
from bop_oneviewall.refine import Refiner, make_refiner
from bop_oneviewall.refine.icp import ICPRefiner
from bop_oneviewall.errors import BopInputError

from synthetic_objects import K_QUERY as K_Q, symmetric_query


@pytest.fixture(scope="module")
def scene(symmetric_reference):
    q, Rq, tq = symmetric_query([0.2, -1.0, 0.6], 500.0, 20.0, shift_mm=(15.0, -10.0, 0.0))
    return symmetric_reference, q, (Rq, tq)


def perturb(R, t, angle_deg, shift_mm, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    ax = torch.randn(n, 3, generator=g)
    ax = ax / ax.norm(dim=-1, keepdim=True)
    dR = so3_exp(ax * np.radians(angle_deg))
    dt = torch.randn(n, 3, generator=g)
    dt = dt / dt.norm(dim=-1, keepdim=True) * shift_mm
    R = torch.as_tensor(R, dtype=torch.float32)
    t = torch.as_tensor(t, dtype=torch.float32)
    return dR @ R, t + dt


def test_icp_converges_from_perturbed_poses(scene):
    ref, (rgb, depth, mask), (Rq, tq) = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    R0, t0 = perturb(Rq, tq, 15.0, 10.0, 6)
    icp = ICPRefiner(cfg)
    assert isinstance(icp, Refiner)
    R1, t1 = icp.refine(ctx, R0, t0)
    Rg = torch.as_tensor(Rq, dtype=torch.float32)
    tg = torch.as_tensor(tq, dtype=torch.float32)
    e_r0 = rotation_angle_deg(R0, Rg)
    e_r = rotation_angle_deg(R1, Rg)
    e_t = (t1 - tg).norm(dim=-1)
    assert torch.allclose(e_r0, torch.full((6,), 15.0), atol=0.01)
    ok = (e_r < 1.0) & (e_t < 2.0)
    assert int(ok.sum()) >= 5, (e_r, e_t)  # (one start of the six stalls at ~5 deg)
    assert bool((e_r < e_r0).all())
    assert float(e_r.median()) < 2.0
    # refining the GT itself stays there
    Rg1, tg1 = icp.refine(ctx, Rg[None], tg[None])
    assert float(rotation_angle_deg(Rg1[0], Rg)) < 1.5 and float((tg1[0] - tg).norm()) < 2.0


def test_icp_batched_equals_one_by_one_and_is_deterministic(scene):
    ref, (rgb, depth, mask), (Rq, tq) = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    R0, t0 = perturb(Rq, tq, 25.0, 15.0, 4, seed=1)
    icp = make_refiner(cfg)
    Rb, tb = icp.refine(ctx, R0, t0)
    Rb2, tb2 = icp.refine(build_context(ref, rgb, depth, K_Q, mask, config=cfg), R0, t0)
    assert torch.equal(Rb, Rb2) and torch.equal(tb, tb2)
    for i in range(4):
        Ri, ti = icp.refine(ctx, R0[i : i + 1], t0[i : i + 1])
        assert torch.allclose(Ri[0], Rb[i], atol=1e-4) and torch.allclose(ti[0], tb[i], atol=1e-2)


def test_context_crop_and_bad_inputs(scene):
    ref, (rgb, depth, mask), _ = scene
    cfg = PipelineConfig(device="cpu", work_size=64)
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    assert ctx.crop_hw == (64, 64)
    # crop pixel (u', v') samples image pixel round(x0 + u'/s): the crop depth equals the image's
    x0, y0, side = ctx.crop_box
    s = ctx.crop_scale
    for v, u in [(10, 20), (32, 32), (50, 40)]:
        iu, iv = int(round(x0 + u / s)), int(round(y0 + v / s))
        assert float(ctx.crop_depth_mm[v, u]) == float(depth[iv, iu])
    # crop K maps a 3-D point to the crop pixel that samples it
    vs, us = np.nonzero(mask & (depth > 0))
    v, u = int(vs[len(vs) // 2]), int(us[len(us) // 2])
    q = ctx.xyz[v, u]
    uv = ctx.crop_K @ q / q[2]
    assert float(uv[0]) == pytest.approx((u - x0) * s, abs=1e-3)
    assert float(uv[1]) == pytest.approx((v - y0) * s, abs=1e-3)
    assert ctx.points_obj.shape[0] <= cfg.max_reference_points
    with pytest.raises(BopInputError, match="empty"):
        build_context(ref, rgb, depth, K_Q, np.zeros_like(mask), config=cfg)
    with pytest.raises(BopInputError, match="no valid depth"):
        build_context(ref, rgb, np.zeros_like(depth), K_Q, mask, config=cfg)
    with pytest.raises(BopInputError, match="shape"):
        build_context(ref, rgb, depth, K_Q, mask[:5], config=cfg)


@pytest.mark.parametrize("sp", [1, 2])
def test_local_search_association_equals_brute_force(scene, sp):
    """associate(search_px=sp) pairs each visible point with the nearest query point among the
    3x3 pixels at stride sp (checked against a plain loop over the 9 candidates), with the
    Tukey weight of its distance, and drops the occluded / out-of-radius ones."""
    from bop_oneviewall.geometry import project
    from bop_oneviewall.projection import transform_points, zbuffer
    from bop_oneviewall.windows import dilate

    ref, (rgb, depth, mask), (Rq, tq) = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    R0, t0 = perturb(Rq, tq, 10.0, 8.0, 3, seed=2)
    icp = ICPRefiner(cfg)
    view = ctx.view(None)
    region = dilate(view.mask, icp.mask_dilation_px) & (view.depth_mm > 0)
    pts = ctx.subset(800)[0]
    radius = 0.3 * ctx.size_mm
    cam, q, nq, wt = icp.associate(ctx, view, region, pts, R0, t0, radius, search_px=sp)
    # brute force
    h, w = view.hw
    zb = zbuffer(transform_points(pts, R0, t0), view.K, h, w)
    uv = torch.round(project(cam, view.K)).long()
    X = torch.where(region[..., None], view.xyz, torch.full_like(view.xyz, 1e6))
    n_checked = 0
    for n in range(3):
        for i in range(0, pts.shape[0], 7):
            u, v = int(uv[n, i, 0]), int(uv[n, i, 1])
            if not (0 <= u < w and 0 <= v < h) or cam[n, i, 2] > zb[n, v, u] + max(
                3.0, icp.visibility_frac * ctx.size_mm
            ):
                assert wt[n, i] == 0
                continue
            best, bq = float("inf"), None
            for dv in (-sp, 0, sp):
                for du in (-sp, 0, sp):
                    uu, vv = u + du, v + dv
                    x = X[vv, uu] if (0 <= uu < w and 0 <= vv < h) else torch.full((3,), 1e6)
                    d = float((cam[n, i] - x).norm())
                    if d < best:
                        best, bq = d, x
            if best < radius - 0.05:
                n_checked += 1
                assert wt[n, i] > 0 and torch.allclose(q[n, i], bq, atol=1e-3)
                assert abs(float(wt[n, i]) - (1 - (best / radius) ** 2) ** 2) < 1e-3
            elif best > radius + 0.05:
                assert wt[n, i] == 0
    assert n_checked > 100


def test_step_normal_equations_equal_textbook_sums(scene):
    """step() builds A = sum_i J_i^T W_i J_i and b = sum_i J_i^T W_i r_i from two small matrix
    products; check against explicit per-point Jacobians (point-to-plane rows [d x n, n] and
    point-to-point rows [-[d]_x, I]) in float64."""
    from bop_oneviewall.geometry import skew, so3_exp
    from bop_oneviewall.windows import dilate

    ref, (rgb, depth, mask), (Rq, tq) = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    R0, t0 = perturb(Rq, tq, 6.0, 5.0, 2, seed=4)
    icp = ICPRefiner(cfg)
    view = ctx.view(None)
    region = dilate(view.mask, icp.mask_dilation_px) & (view.depth_mm > 0)
    pts = ctx.subset(600)[0]
    radius = 0.1 * ctx.size_mm
    R1, t1 = icp.step(ctx, view, region, pts, R0, t0, radius, search_px=2)
    cam, q, nq, wt = icp.associate(ctx, view, region, pts, R0, t0, radius, search_px=2)
    for n in range(2):
        c = (R0[n] @ ctx.reference.center_obj + t0[n]).double()
        d, r = cam[n].double() - c, (cam[n] - q[n]).double()
        nn, w = nq[n].double(), wt[n].double()
        has_n = (nn.abs().sum(-1) > 0).double()
        Jpl = torch.cat([torch.linalg.cross(d, nn), nn], -1)  # (P, 6)
        rpl = (nn * r).sum(-1)
        A = (Jpl.T * (w * has_n)) @ Jpl
        b = (Jpl.T * (w * has_n)) @ rpl
        Jpt = torch.cat([-skew(d), torch.eye(3, dtype=torch.float64).expand(d.shape[0], 3, 3)], -1)  # (P, 3, 6)
        wp = icp.pt2pt * w
        A = A + torch.einsum("p,pki,pkj->ij", wp, Jpt, Jpt)
        b = b + torch.einsum("p,pki,pk->i", wp, Jpt, r)
        diag = torch.diagonal(A)
        A = A + torch.diag(1e-3 * diag + 1e-6 * (1 + diag.mean()))
        x = -torch.linalg.solve(A, b)
        wv, tv = x[:3], x[3:]
        assert float(wv.norm()) < np.radians(icp.max_step_deg) and float(tv.norm()) < 0.3 * ctx.size_mm
        dR = so3_exp(wv[None])[0]
        R_exp = dR @ R0[n].double()
        t_exp = dR @ (t0[n].double() - c) + c + tv
        assert torch.allclose(R1[n].double(), R_exp, atol=2e-4), (R1[n], R_exp)
        assert torch.allclose(t1[n].double(), t_exp, atol=0.05), (t1[n], t_exp)
        assert float((t_exp - t0[n].double()).norm()) > 0.5  # the step moves (the test can fail)


def test_early_stop_keeps_the_poses_that_fit_and_changes_nothing_else(scene):
    """ICPRefiner._run with early=(after, keep): after ``after`` steps the ``keep`` poses of best
    fit (mean Tukey weight of the visible points) go on, in index order; the near-GT starts fit
    (close to 1), the far ones do not; keep >= N stops none and is the plain run bit for bit."""
    ref, (rgb, depth, mask), (Rq, tq) = scene
    cfg = PipelineConfig(device="cpu")
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    Rn, tn = perturb(Rq, tq, 4.0, 3.0, 3, seed=3)  # near the truth
    Rf, tf = perturb(Rq, tq, 120.0, 60.0, 4, seed=4)  # far from it
    order = torch.tensor([3, 0, 4, 1, 5, 6, 2])  # near ones at 1, 3, 6
    R0, t0 = torch.cat([Rn, Rf])[order], torch.cat([tn, tf])[order]
    icp = ICPRefiner(cfg)
    args = (ctx, R0, t0, 4, 0.3, 0.05)
    R1, t1, kept = icp._run(*args, size=None, n_points=800, search_px=2, early=(1, 3))
    assert kept.tolist() == [1, 3, 6]
    # the stopped run equals the plain run of the kept ones from the first step's poses
    view = ctx.view(None)
    from bop_oneviewall.windows import dilate

    region = dilate(view.mask, icp.mask_dilation_px) & (view.depth_mm > 0)
    pts = ctx.subset(800)[0]
    Ra, ta, fit = icp._step(ctx, view, region, pts, R0, t0, 0.3 * ctx.size_mm, 2, with_fit=True)
    assert icp._step(ctx, view, region, pts, R0, t0, 0.3 * ctx.size_mm, 2)[2] is None
    assert torch.equal(Ra, icp.step(ctx, view, region, pts, R0, t0, 0.3 * ctx.size_mm, 2)[0])
    assert bool((fit[kept] > 0.6).all()) and bool((fit[[0, 2, 4, 5]] < 0.4).all()), fit
    assert bool(((fit >= 0) & (fit <= 1)).all())
    Rr, tr = icp.run(ctx, R0, t0, 4, 0.3, 0.05, size=None, n_points=800, search_px=2)
    assert torch.allclose(R1, Rr[kept], atol=1e-4) and torch.allclose(t1, tr[kept], atol=1e-2)
    # keep >= N: nothing stops, the same bits as run()
    R2, t2, none = icp._run(*args, size=None, n_points=800, search_px=2, early=(1, 7))
    assert none is None and torch.equal(R2, Rr) and torch.equal(t2, tr)


@pytest.mark.float_sensitive
def test_pipeline_early_stop_per_detection_of_a_stacked_pass(scene):
    """OneViewAll with early stopping: each detection of a stacked pass keeps its own best (the
    same poses as one pass per detection, within float32 rounding), and the early stop gives the
    pose it gives without on this scene (the truth, within 1 deg / 2 mm)."""
    from bop_oneviewall.pipeline import OneViewAll
    from bop_oneviewall.geometry import rotation_angle_deg

    ref, (rgb, depth, mask), (Rq, tq) = scene
    base = PipelineConfig(mode="standard", device="cpu", upright_pruning=True)
    on = OneViewAll(base.replace(max_batch_detections=2))
    off = OneViewAll(base.replace(coarse_early_steps=0, fine_early_steps=0))
    assert on.config.coarse_early_steps == 2 and on.config.fine_early_steps == 3  # the defaults
    # two detections: the mask, and the mask with its left third cut
    cols = np.nonzero(mask.any(0))[0]
    cut = mask.copy()
    cut[:, : cols[0] + (cols[-1] - cols[0]) // 3] = False
    torch.manual_seed(0)
    many = on.estimate_many(ref, rgb, depth, K_Q, [mask, cut])
    for m, e in zip([mask, cut], many):
        torch.manual_seed(0)
        one = OneViewAll(base).estimate(ref, rgb, depth, K_Q, m)
        assert float(rotation_angle_deg(torch.tensor(e.R), torch.tensor(one.R))) < 0.05
        assert np.abs(e.t - one.t).max() < 0.05 and abs(e.score - one.score) < 1e-4
    torch.manual_seed(0)
    e_off = off.estimate(ref, rgb, depth, K_Q, mask)
    Rg = torch.as_tensor(Rq, dtype=torch.float64)
    for e in (many[0], e_off):
        assert float(rotation_angle_deg(torch.tensor(e.R), Rg)) < 1.0
        assert np.linalg.norm(e.t - np.asarray(tq)) < 2.0
