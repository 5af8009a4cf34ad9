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
