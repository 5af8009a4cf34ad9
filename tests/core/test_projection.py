"""bop_oneviewall.projection: splatting vs a brute-force reference, relative transform, mirror
fusion, self-projection and the symmetry self-check (synthetic; the real references when present)."""

import json

import numpy as np
import pytest
import torch

from bop_oneviewall.config import SPLAT_KERNEL_MM
from bop_oneviewall.geometry import backproject, so3_exp
from bop_oneviewall.projection import (
    grey,
    mirror_fuse,
    mirror_points,
    relative_transform,
    splat,
    transform_points,
    zbuffer,
)


def brute_force_splat(points, K, H, W):
    """Per pixel, per point loop: the minimal E = z + K(du, dv) among points whose rounded
    projection is within one pixel; ties -> lower index. Returns (index (N,H,W), energy)."""
    N, P, _ = points.shape
    idx = np.full((N, H, W), -1)
    en = np.full((N, H, W), np.inf)
    for n in range(N):
        for i in range(P):
            X, Y, Z = points[n, i].tolist()
            if Z <= 1.0:
                continue
            u0 = int(np.round(K[0, 0] * X / Z + K[0, 2]))
            v0 = int(np.round(K[1, 1] * Y / Z + K[1, 2]))
            for y in range(H):
                for x in range(W):
                    du, dv = x - u0, y - v0
                    if abs(du) <= 1 and abs(dv) <= 1:
                        e = Z + SPLAT_KERNEL_MM[dv + 1][du + 1]
                        if e < en[n, y, x]:  # strict: an earlier (lower) index keeps a tie
                            en[n, y, x] = e
                            idx[n, y, x] = i
    return idx, en


def test_splat_matches_brute_force():
    g = torch.Generator().manual_seed(3)
    N, P, H, W = 3, 60, 11, 13
    K = torch.tensor([[40.0, 0, 6.0], [0, 42.0, 5.0], [0, 0, 1]], dtype=torch.float64)
    uv = (
        torch.rand(N, P, 2, generator=g, dtype=torch.float64) * torch.tensor([W + 2.0, H + 2.0], dtype=torch.float64)
        - 1.5
    )
    # distinct depths 0.05 mm apart at least, spread over 8 mm so the kernel matters
    z = 500 + torch.randperm(N * P, generator=g).reshape(N, P).double() * 0.05 * (8 / (0.05 * N * P))
    z[0, :5] = -3.0  # behind the camera: ignored
    X = (uv[..., 0] - K[0, 2]) * z / K[0, 0]
    Y = (uv[..., 1] - K[1, 2]) * z / K[1, 1]
    pts = torch.stack([X, Y, z], -1)
    col = torch.rand(P, 3, generator=g, dtype=torch.float64)
    out = splat(pts, col, K, H, W)
    idx, en = brute_force_splat(pts.numpy(), K.numpy(), H, W)
    assert (out.index.numpy() == idx).all()
    assert (out.valid.numpy() == (idx >= 0)).all()
    ii = torch.as_tensor(idx).clamp_min(0)
    exp_xyz = torch.gather(pts, 1, ii.reshape(N, -1, 1).expand(-1, -1, 3)).reshape(N, H, W, 3)
    assert torch.allclose(out.xyz[out.valid], exp_xyz[out.valid])
    assert torch.allclose(out.rgb[out.valid], col[ii][out.valid])
    assert (out.xyz[~out.valid] == 0).all()
    zb = zbuffer(pts, K, H, W)
    fin = np.isfinite(en)
    assert np.allclose(zb.numpy()[fin], en[fin], atol=1 / 256)
    assert np.isinf(zb.numpy()[~fin]).all()


def test_splat_ties_and_per_hypothesis_K():
    # two points at the same pixel and depth: the lower index wins; neighbours get z + kernel
    pts = torch.tensor([[[0.0, 0.0, 100.0], [0.0, 0.0, 100.0]]]).expand(2, 2, 3).contiguous()
    K = torch.tensor([[[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]], [[10.0, 0, 1], [0, 10.0, 1], [0, 0, 1]]])
    out = splat(pts, None, K, 5, 5)
    assert out.index[0, 2, 2] == 0 and out.index[1, 1, 1] == 0
    assert out.valid[0].sum() == 9 and out.valid[1].sum() == 9
    assert not out.valid[0, 0, 0] and out.valid[1, 0, 0]
    zb = zbuffer(pts, K, 5, 5)
    assert zb[0, 2, 2] == 100.0 and zb[0, 2, 3] == 101.0 and zb[0, 1, 1] == 102.0


def test_splat_nearer_point_wins_and_kernel_lets_centre_beat_neighbour():
    K = torch.tensor([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]])
    # A at pixel (2,2) z=100, B at pixel (3,2) z=99.5: at pixel (3,2) B wins (99.5 < 101);
    # at pixel (2,2) A wins (100 < 99.5 + 1)
    pts = torch.tensor([[[0.0, 0.0, 100.0], [0.1 * 99.5, 0.0, 99.5]]])
    out = splat(pts, None, K, 5, 5)
    assert out.index[0, 2, 2] == 0
    assert out.index[0, 2, 3] == 1
    assert out.index[0, 2, 4] == 1


def test_relative_transform_and_batched_hypotheses():
    g = torch.Generator().manual_seed(0)
    Rr = so3_exp(torch.tensor([0.3, -0.2, 0.9]))
    tr = torch.tensor([10.0, -20.0, 700.0])
    pts_obj = torch.randn(50, 3, generator=g) * 30
    pts_ref = pts_obj @ Rr.T + tr
    R = so3_exp(torch.randn(4, 3, generator=g))
    t = torch.randn(4, 3, generator=g) * 10 + torch.tensor([0, 0, 800.0])
    out = relative_transform(pts_ref, Rr, tr, R, t)
    assert torch.allclose(out, transform_points(pts_obj, R, t), atol=1e-3)
    assert torch.allclose(out[2], pts_obj @ R[2].T + t[2], atol=1e-3)


def test_mirror_fusion():
    pts = torch.tensor([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    col = torch.tensor([[0.9, 0.3, 0.0], [0.0, 0.6, 0.3]])
    assert mirror_points(pts, "y").tolist() == [[1.0, -2.0, 3.0], [-4.0, -5.0, -6.0]]
    p, c, m = mirror_fuse(pts, col, "x")
    assert p.tolist() == [[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0], [-1.0, 2.0, 3.0], [4.0, 5.0, -6.0]]
    assert torch.allclose(c[2:], torch.tensor([[0.4] * 3, [0.3] * 3]))
    assert torch.allclose(c[:2], col)
    assert m.tolist() == [False, False, True, True]
    p0, c0, m0 = mirror_fuse(pts, col, None)
    assert p0.shape == (2, 3) and not m0.any()
    assert torch.allclose(grey(col), torch.tensor([[0.4] * 3, [0.3] * 3]))


def _reference_frame_path(shared_dir, obj_id=6):
    d = shared_dir / "data" / "references" / "linemod_real" / f"obj_{obj_id:06d}"
    if not d.exists():
        pytest.skip(f"needs {d}")
    return d


def test_self_projection_returns_the_reference_on_real_data(shared_dir):
    """Splatting the reference's own points at the reference pose reproduces its depth."""
    from bop_oneviewall.reference import Reference

    d = _reference_frame_path(shared_dir)
    f = json.loads((d / "frame.json").read_text())
    ref = Reference.from_files(
        d / "rgb.png",
        d / "depth.png",
        d / "mask.png",
        np.array(f["cam_K"]).reshape(3, 3),
        np.array(f["cam_R_m2c"]).reshape(3, 3),
        f["cam_t_m2c"],
        depth_scale=f["depth_scale"],
    )
    H, W = ref.depth_mm.shape
    out = splat(transform_points(ref.points_obj, ref.R_m2c[None], ref.t_m2c[None]), ref.colors, ref.K, H, W)
    v = ref.valid
    assert bool(out.valid[0][v].all())
    err = (out.xyz[0, ..., 2] - ref.depth_mm)[v].abs()
    # the pixel's own point wins on most pixels; elsewhere a neighbour less than 2 mm nearer
    # (E = z + kernel) or, on steep slopes, a nearer neighbour wins
    assert float((err < 0.01).float().mean()) > 0.75
    assert float(err.median()) < 1e-3
    assert float(torch.quantile(err, 0.95)) < 10.0
    own = err < 0.01
    assert torch.allclose(out.xyz[0][v][own], backproject(ref.depth_mm, ref.K)[v][own], atol=0.05)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (the CPU path is tested above)")
def test_splat_cuda_matches_cpu():
    g = torch.Generator().manual_seed(5)
    pts = torch.randn(8, 500, 3, generator=g) * 20 + torch.tensor([0.0, 0.0, 600.0])
    col = torch.rand(500, 3, generator=g)
    K = torch.tensor([[500.0, 0, 31.5], [0, 500.0, 31.5], [0, 0, 1]])
    a = splat(pts, col, K, 64, 64)
    b = splat(pts.cuda(), col.cuda(), K.cuda(), 64, 64)
    assert b.xyz.device.type == "cuda"
    assert torch.equal(a.index, b.index.cpu())
    assert torch.allclose(a.xyz, b.xyz.cpu(), atol=1e-3)


def test_float_zbuffer_and_per_point_lookup_match_brute_force():
    """zbuffer (float keys, separable 3x3 min) equals the brute-force minimal energy (to the
    1/256 mm quantisation), and zbuffer_at_points reads it at each point's own pixel."""
    from bop_oneviewall.projection import zbuffer_at_points

    g = torch.Generator().manual_seed(3)
    N, P, H, W = 3, 60, 9, 11
    pts = torch.randn(N, P, 3, generator=g) * torch.tensor([8.0, 8.0, 20.0]) + torch.tensor([0.0, 0.0, 300.0])
    pts[0, :5, 2] = 0.5  # behind the near plane: ignored
    K = torch.tensor([[60.0, 0, 5.0], [0, 60.0, 4.0], [0, 0, 1]])
    _, en = brute_force_splat(pts.double().numpy(), K.double().numpy(), H, W)
    zb = zbuffer(pts, K, H, W)
    fin = np.isfinite(en)
    assert np.array_equal(fin, torch.isfinite(zb).numpy())
    assert np.abs(zb.numpy()[fin] - en[fin]).max() <= 1 / 256 + 1e-4
    e, u0, v0, inside = zbuffer_at_points(pts, K, H, W)
    n_idx = torch.arange(N)[:, None].expand(N, P)
    want = zb[n_idx[inside], v0[inside], u0[inside]]
    assert inside.sum() > 50 and not inside[0, :5].any()
    assert torch.equal(e[inside], want)
    assert torch.isinf(e[~inside]).all()
    # each point's own pixel can only be as far as the point itself (it competes there)
    assert (e[inside] <= pts[..., 2][inside] + 1 / 256).all()


def test_splat_depth_equals_splat_winners():
    from bop_oneviewall.projection import splat_depth

    g = torch.Generator().manual_seed(5)
    pts = torch.randn(4, 80, 3, generator=g) * torch.tensor([10.0, 10.0, 15.0]) + torch.tensor([0.0, 0.0, 400.0])
    K = torch.tensor([[50.0, 0, 6.0], [0, 50.0, 6.0], [0, 0, 1]])
    out = splat(pts, None, K, 13, 13)
    z, valid, idx = splat_depth(pts, K, 13, 13)
    assert torch.equal(valid, out.valid) and 0.3 < valid.float().mean() < 1
    assert torch.equal(idx[valid], out.index[valid]) and (idx[~valid] == 0).all()
    assert torch.equal(z[valid], out.xyz[..., 2][valid])
