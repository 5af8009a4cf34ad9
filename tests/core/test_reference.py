"""bop_oneviewall.reference: cleaning, size estimate, symmetry self-check, bad input."""

import json

import numpy as np
import pytest
import torch

from bop_oneviewall.reference import Reference, clean_reference_mask, estimate_size_mm
from bop_oneviewall.errors import BopInputError

from synthetic_objects import ASYMMETRIC, K_SYN, SYMMETRIC_X, render_view, view_pose


def test_size_from_points_ignores_outliers():
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(20000, 3, generator=g) - 0.5) * torch.tensor([100.0, 60.0, 20.0])
    span = 0.9 * torch.tensor([100.0, 60.0, 20.0])  # 5th-95th percentile of a uniform
    D = estimate_size_mm(pts)
    assert D == pytest.approx(float(span.norm()), rel=0.01)
    bad = torch.cat([pts, torch.tensor([[5000.0, 0, 0]] * 30)])
    assert estimate_size_mm(bad) == pytest.approx(D, rel=0.01)


def test_cleaning_removes_background_bleed_and_mixed_pixels():
    K = torch.tensor([[500.0, 0, 31.5], [0, 500.0, 31.5], [0, 0, 1]])
    depth = torch.full((64, 64), 600.0)
    mask = torch.zeros(64, 64, dtype=torch.bool)
    mask[16:48, 16:48] = True
    bleed = torch.zeros_like(mask)
    bleed[16:48, 44:48] = True  # the mask bleeds onto a wall 400 mm behind
    depth[bleed] = 1000.0
    valid = clean_reference_mask(depth, mask, K)
    assert not bool(valid[bleed].any())
    assert float(valid[mask & ~bleed].float().mean()) > 0.95


def test_from_rgbd_synthetic_symmetric_object_picks_x():
    R, t = view_pose([0.5, -1.0, 0.8])
    rgb, depth, mask = render_view(SYMMETRIC_X, R, t)
    ref = Reference.from_rgbd(rgb, depth, mask, K_SYN, R, t, obj_id=7)
    assert ref.symmetry_plane == "x"
    assert ref.self_check["x"] < ref.self_check["y"] and ref.self_check["x"] < ref.self_check["z"]
    assert ref.obj_id == 7
    # object-frame points lie on the boxes
    p = ref.points_obj
    assert float(p[:, 0].abs().max()) <= 46 and float(p[:, 1].abs().max()) <= 31
    # size: between the visible extent and the full box diagonal
    assert 60 < ref.size_mm < float(np.linalg.norm([90, 60, 85]))
    # fused points: the mirror of the originals, grey
    pts, col, mir = ref.fused("auto")
    assert pts.shape[0] == 2 * p.shape[0] and int(mir.sum()) == p.shape[0]
    assert torch.allclose(pts[mir][:, 0], -p[:, 0])
    assert torch.allclose(col[mir][:, 0], col[mir][:, 1])
    assert ref.fused("off")[0].shape[0] == p.shape[0]


def test_from_rgbd_synthetic_asymmetric_object_is_none():
    R, t = view_pose([0.5, -1.0, 0.8])
    rgb, depth, mask = render_view(ASYMMETRIC, R, t)
    ref = Reference.from_rgbd(rgb, depth, mask, K_SYN, R, t)
    assert ref.symmetry_plane is None
    assert min(ref.self_check[p] for p in "xyz") > 0.3
    assert ref.fused("auto")[0].shape[0] == ref.points_obj.shape[0]
    # "on" forces the best plane anyway
    assert ref.fused("on")[0].shape[0] == 2 * ref.points_obj.shape[0]


def test_explicit_plane_and_bad_inputs():
    R, t = view_pose([0.5, -1.0, 0.8])
    rgb, depth, mask = render_view(SYMMETRIC_X, R, t)
    assert Reference.from_rgbd(rgb, depth, mask, K_SYN, R, t, symmetry_plane="z").symmetry_plane == "z"
    assert Reference.from_rgbd(rgb, depth, mask, K_SYN, R, t, symmetry_plane=None).symmetry_plane is None
    with pytest.raises(BopInputError, match="mask is empty"):
        Reference.from_rgbd(rgb, depth, np.zeros_like(mask), K_SYN, R, t)
    with pytest.raises(BopInputError, match="no valid depth"):
        Reference.from_rgbd(rgb, np.zeros_like(depth), mask, K_SYN, R, t)
    with pytest.raises(BopInputError, match="shape"):
        Reference.from_rgbd(rgb, depth, mask[:10], K_SYN, R, t)
    with pytest.raises(BopInputError, match="not a rotation"):
        Reference.from_rgbd(rgb, depth, mask, K_SYN, 2 * R, t)
    with pytest.raises(BopInputError, match="symmetry_plane"):
        Reference.from_rgbd(rgb, depth, mask, K_SYN, R, t, symmetry_plane="w")


def test_from_files_bad_path(tmp_path):
    with pytest.raises(BopInputError, match="not found"):
        Reference.from_files(
            tmp_path / "no.png", tmp_path / "d.png", tmp_path / "m.png", np.eye(3), np.eye(3), [0, 0, 0]
        )


def test_real_linemod_references_self_check(shared_dir):
    """On the real LM-O references the self-check reproduces the authors' symmetry metadata
    (ape: none; can, cat, eggbox, glue: x; driller, duck, holepuncher: y)."""
    root = shared_dir / "data" / "references" / "linemod_real"
    if not root.exists():
        pytest.skip(f"needs {root}")
    expect = {1: None, 5: "x", 6: "x", 8: "y", 9: "y", 10: "x", 11: "x", 12: "y"}
    for o, plane in expect.items():
        d = root / f"obj_{o:06d}"
        f = json.loads((d / "frame.json").read_text())
        ref = Reference.from_files(
            d / "rgb.png",
            d / "depth.png",
            d / "mask.png",
            np.array(f["cam_K"]).reshape(3, 3),
            np.array(f["cam_R_m2c"]).reshape(3, 3),
            f["cam_t_m2c"],
            depth_scale=f["depth_scale"],
            obj_id=o,
        )
        assert ref.symmetry_plane == plane, (o, ref.self_check)
        assert 80 < ref.size_mm < 320
