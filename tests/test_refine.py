"""bop_oneviewall.refine: the ICP refiner converges from perturbed poses (synthetic renders),
batched = one-by-one, deterministic, and the QueryContext / bad-input handling."""
import numpy as np
import pytest
import torch

from bop_oneviewall.config import PipelineConfig
from bop_oneviewall.geometry import rotation_angle_deg, so3_exp
from bop_oneviewall.reference import Reference
from bop_oneviewall.refine import Refiner, build_context, make_refiner
from bop_oneviewall.refine.icp import ICPRefiner
from bop_toolkit_adapter.errors import BopInputError

from synthetic_objects import ASYMMETRIC, K_SYN, SYMMETRIC_X, render_view, view_pose

K_Q = np.array([[600.0, 0, 99.5], [0, 600.0, 99.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene():
    torch.set_num_threads(1)
    Rr, tr = view_pose([0.5, -1.0, 0.8])
    rgb, depth, mask = render_view(SYMMETRIC_X, Rr, tr)
    ref = Reference.from_rgbd(rgb, depth, mask, K_SYN, Rr, tr)
    Rq, tq = view_pose([0.2, -1.0, 0.6], distance=500.0, inplane_deg=20.0)
    tq = tq + np.array([15.0, -10.0, 0.0])
    qrgb, qdepth, qmask = render_view(SYMMETRIC_X, Rq, tq, K=K_Q, size=200)
    return ref, (qrgb, qdepth, qmask), (Rq, tq)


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
        Ri, ti = icp.refine(ctx, R0[i:i + 1], t0[i:i + 1])
        assert torch.allclose(Ri[0], Rb[i], atol=1e-4) and torch.allclose(ti[0], tb[i], atol=1e-2)


def test_context_crop_and_bad_inputs(scene):
    ref, (rgb, depth, mask), _ = scene
    cfg = PipelineConfig(device="cpu", work_size=64)
    ctx = build_context(ref, rgb, depth, K_Q, mask, config=cfg)
    assert ctx.crop_hw == (64, 64)
    # crop pixel (u', v') samples image pixel round(x0 + u'/s): the crop depth equals the image's
    x0, y0, side = ctx.crop_box
    s = ctx.crop_scale
    for (v, u) in [(10, 20), (32, 32), (50, 40)]:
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
