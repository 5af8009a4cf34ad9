"""bop_oneviewall.masks: the detection mask's repair (densest depth band, robust centre, gate)."""

import torch

from bop_oneviewall.geometry import backproject
from bop_oneviewall.masks import densest_band, gate_mask, support_centre

K = torch.tensor([[500.0, 0.0, 40.0], [0.0, 500.0, 40.0], [0.0, 0.0, 1.0]])


def _scene():
    """An 80 x 80 image: a 20 x 20 px box face at 600 mm (the object, about 24 mm wide at that
    distance), a wall at 900 mm, and a mask that leaks 14 px to the right onto the wall."""
    depth = torch.full((80, 80), 900.0)
    depth[30:50, 30:50] = 600.0
    mask = torch.zeros(80, 80, dtype=torch.bool)
    mask[30:50, 30:64] = True
    return depth, mask, backproject(depth, K)


def test_densest_band_finds_the_object_not_the_leak():
    z = torch.tensor([600.0, 601, 602, 603, 900, 901, 902])
    lo, inb = densest_band(z, 30.0)
    assert float(lo) == 600.0 and inb.tolist() == [True] * 4 + [False] * 3
    lo, inb = densest_band(torch.tensor([5.0, 1.0, 3.0]), 2.0)  # a tie: the nearest band first
    assert float(lo) == 1.0 and inb.tolist() == [False, True, True]


def test_gate_drops_the_leak_and_keeps_pixels_without_depth():
    depth, mask, xyz = _scene()
    depth[35, 35] = 0.0  # a hole in the object's depth: kept (nothing is known against it)
    xyz = backproject(depth, K)
    out = gate_mask(mask, depth, xyz, size_mm=40.0, radius_frac=0.7)
    assert int(out.sum()) == 400 and bool(out[35, 35]) and not bool(out[40, 55])
    assert torch.equal(out, mask & (torch.arange(80) < 50)[None, :])
    c = support_centre(mask, depth, xyz, 40.0)
    # the centre of the box face: pixel 39.5 (a median of an even count: within a pixel, 1.2 mm at 600 mm)
    assert abs(float(c[2]) - 600.0) < 1e-3 and abs(float(c[0]) - 600.0 * (39.5 - 40.0) / 500.0) < 1.2


def test_gate_follows_the_majority_and_leaves_a_mask_it_cannot_repair():
    depth, mask, xyz = _scene()
    mask[:, :] = False
    mask[30:32, 30:32] = True  # 4 object pixels in a mask of 4 + 400 wall pixels
    mask[0:20, 60:80] = True
    # the densest band is the wall's (the mask is the wall's): the 4 pixels in front go
    out = gate_mask(mask, depth, xyz, 40.0, 0.7)
    assert not bool(out[30:32, 30:32].any()) and int(out.sum()) > 0.25 * 404
    # fewer than min_keep_frac of the pixels would remain: unchanged
    assert torch.equal(gate_mask(mask, depth, xyz, 40.0, 0.7, min_keep_frac=0.995), mask)
    assert torch.equal(gate_mask(mask, depth, xyz, 40.0, 0.0), mask)  # radius 0: off
    empty = torch.zeros_like(mask)
    assert (
        torch.equal(gate_mask(empty, depth, xyz, 40.0, 0.7), empty) and support_centre(empty, depth, xyz, 40.0) is None
    )


def test_predicted_mask_in_the_points_box_equals_the_full_image_splat():
    """The silhouette splatted in the posed points' own box is the full-image one (the refit's mask)."""
    from bop_oneviewall.masks import predicted_mask
    from bop_oneviewall.projection import splat_depth

    g = torch.Generator().manual_seed(0)
    pts = torch.randn(400, 3, generator=g) * torch.tensor([8.0, 6.0, 5.0]) + torch.tensor([5.0, -3.0, 600.0])
    depth = torch.full((80, 80), 900.0)
    depth[20:60, 20:60] = 600.0 + torch.randn(40, 40, generator=g) * 6.0
    depth[30:35, 30:60] = 0.0  # no depth: stays
    depth[40:45, 30:60] = 400.0  # an occluder in front: goes
    zp, V, _ = splat_depth(pts[None], K, 80, 80)
    full = V[0] & ((depth <= 0) | ((depth - zp[0]).abs() < 20.0))
    got = predicted_mask(pts, K, depth, 20.0)
    assert torch.equal(got, full) and 100 < int(got.sum()) < int(V.sum())
    assert not bool(got[40:45, 30:60].any()) and bool(got[30:35, 30:60].any())
    behind = pts * torch.tensor([1.0, 1.0, -1.0])  # every point behind the camera: empty
    assert not bool(predicted_mask(behind, K, depth, 20.0).any())


def _table_scene(noise_mm: float = 0.0):
    """An 80 x 80 image of a tilted table (depth 600 mm at the image centre, 2 mm farther per row
    down) with a box standing on it, 40 mm in front of the table at each of its 20 x 20 px, and a
    mask that leaks 4 px all round onto the table; with Gaussian depth noise of ``noise_mm``."""
    v = torch.arange(80.0)[:, None].expand(80, 80)
    depth = 600.0 + 2.0 * (v - 40)
    depth = depth.clone()
    depth[30:50, 30:50] -= 40.0
    if noise_mm:
        depth = depth + noise_mm * torch.randn(80, 80, generator=torch.Generator().manual_seed(3))
    mask = torch.zeros(80, 80, dtype=torch.bool)
    mask[26:54, 26:54] = True
    return depth, mask


def test_plane_cut_drops_the_leak_onto_the_table_and_keeps_the_object():
    from bop_oneviewall.masks import support_plane_cut

    for noise in (0.0, 1.5):  # exact depth, then Kinect-like noise well inside the 5 mm tolerance
        depth, mask = _table_scene(noise)
        depth[40, 40] = 0.0  # a hole in the object's depth: kept
        out = support_plane_cut(
            mask, depth, backproject(depth, K), (0.0, 0.0, 80.0), 5.0, torch.Generator().manual_seed(0)
        )
        assert torch.equal(out[30:50, 30:50], mask[30:50, 30:50]), noise  # every object pixel stays
        assert int(out.sum()) == 400, noise  # and the 384 table pixels of the leak go
        # the same draw gives the same cut (seeded RANSAC)
        again = support_plane_cut(
            mask, depth, backproject(depth, K), (0.0, 0.0, 80.0), 5.0, torch.Generator().manual_seed(0)
        )
        assert torch.equal(out, again)


def test_plane_cut_leaves_masks_it_must_not_cut():
    from bop_oneviewall.masks import support_plane_cut

    depth, mask = _table_scene()
    xyz = backproject(depth, K)
    win = (0.0, 0.0, 80.0)
    # a good mask: nothing of it on the table, unchanged
    good = torch.zeros_like(mask)
    good[30:50, 30:50] = True
    assert torch.equal(support_plane_cut(good, depth, xyz, win, 5.0), good)
    # a mask mostly on the table (over max_cut_frac of it would go): unchanged
    wide = torch.zeros_like(mask)
    wide[10:70, 10:70] = True
    assert torch.equal(support_plane_cut(wide, depth, xyz, win, 5.0), wide)
    # a wall behind the object (the object hides part of it) is a support too: the object's centre
    # is in front of it; but a plane through the object's centre is not (a face of the object)
    flat = torch.full((80, 80), 600.0)
    leak = torch.zeros_like(mask)
    leak[20:60, 20:60] = True
    assert torch.equal(support_plane_cut(leak, flat, backproject(flat, K), win, 5.0), leak)
    # a mask reaching out of the window (with depth there): unchanged; the same mask in a window
    # holding it is cut
    assert torch.equal(support_plane_cut(mask, depth, xyz, (30.0, 30.0, 20.0), 5.0), mask)
    assert not torch.equal(support_plane_cut(mask, depth, xyz, win, 5.0), mask)
    # surroundings without one dominant surface (random depth): unchanged
    rnd = 500.0 + 400.0 * torch.rand(80, 80, generator=torch.Generator().manual_seed(1))
    rnd[30:50, 30:50] = 560.0
    assert torch.equal(support_plane_cut(mask, rnd, backproject(rnd, K), win, 5.0), mask)


def test_context_cuts_a_leak_onto_the_supporting_table(symmetric_reference):
    """build_context with mask_plane_cut: the synthetic object standing on a table (the plane of its
    base, z = -20 mm in its frame), seen from above at an angle, its mask grown by 6 px onto the
    table: the context's mask loses the table pixels and keeps the object's (off: the mask as given,
    but for the depth gate, which cannot see a leak at the object's own depth)."""
    import numpy as np

    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.context import build_context
    from bop_oneviewall.windows import dilate
    from synthetic_objects import K_QUERY, QUERY_SIZE, SYMMETRIC_X, render_view, view_pose

    R, t = view_pose([0.3, -0.6, 1.0], distance=500.0)
    rgb, depth, mask = render_view(SYMMETRIC_X, R, t, K=K_QUERY, size=QUERY_SIZE)
    # the table: the object-frame plane z = -20, i.e. n . X = c in the camera frame
    n_cam = R @ np.array([0.0, 0.0, 1.0])
    c = float(n_cam @ (R @ np.array([0.0, 0.0, -20.0]) + t))
    u, v = np.meshgrid(np.arange(QUERY_SIZE), np.arange(QUERY_SIZE))
    rays = np.stack(
        [(u - K_QUERY[0, 2]) / K_QUERY[0, 0], (v - K_QUERY[1, 2]) / K_QUERY[1, 1], np.ones_like(u, float)], -1
    )
    z_table = c / (rays @ n_cam)
    table = np.where(z_table > 0, z_table, 0.0).astype(np.float32)
    depth = np.where(mask, depth, table).astype(np.float32)
    leak = dilate(torch.as_tensor(mask), 6).numpy()
    on = PipelineConfig(device="cpu", mask_plane_cut=True)
    off = PipelineConfig(device="cpu", mask_plane_cut=False)
    m_on = build_context(symmetric_reference, rgb, depth, K_QUERY, leak, config=on).mask.numpy()
    m_off = build_context(symmetric_reference, rgb, depth, K_QUERY, leak, config=off).mask.numpy()
    table_px = leak & ~mask
    assert table_px.sum() > 0.3 * mask.sum()  # a real leak
    assert m_off[table_px].mean() > 0.9  # the depth gate keeps it: the table is at the object's depth
    assert m_on[table_px].mean() < 0.05  # the cut drops it
    assert m_on[mask].mean() > 0.9  # and keeps the object (less the band of its base within 5 mm of the table)


def test_plane_cut_settings_are_checked():
    import pytest

    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.errors import BopInputError

    assert PipelineConfig().mask_plane_cut is True  # on by default
    for bad in (
        {"mask_plane_cut": 1},
        {"mask_plane_min_cut": 1.5},
        {"mask_plane_window": 0.0},
        {"mask_plane_min_mm": -1.0},
    ):
        with pytest.raises(BopInputError, match="mask_plane"):
            PipelineConfig(**bad)


def test_context_takes_the_callers_back_projection(symmetric_reference):
    """build_context(xyz=...) (the refit passes its detection's): the same context as computing it; a
    back-projection of another size is refused naming it."""
    import pytest

    from bop_oneviewall.config import PipelineConfig
    from bop_oneviewall.context import build_context
    from bop_oneviewall.errors import BopInputError
    from synthetic_objects import K_QUERY, QUERY_SIZE, SYMMETRIC_X, render_view, view_pose

    R, t = view_pose([0.3, -0.6, 1.0], distance=500.0)
    rgb, depth, mask = render_view(SYMMETRIC_X, R, t, K=K_QUERY, size=QUERY_SIZE)
    cfg = PipelineConfig(device="cpu")
    a = build_context(symmetric_reference, rgb, depth, K_QUERY, mask, config=cfg)
    b = build_context(symmetric_reference, rgb, depth, K_QUERY, mask, config=cfg, xyz=a.xyz)
    assert b.xyz is a.xyz
    for name in ("mask", "crop_depth_mm", "crop_xyz", "crop_mask", "crop_normals", "points_obj"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(BopInputError, match="back-projection"):
        build_context(symmetric_reference, rgb, depth, K_QUERY, mask, config=cfg, xyz=a.xyz[:-1])
