"""VSD pieces on hand-made distance maps, windows, boxes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import trimesh

from bop_oneviewall.render import render_mesh
from bop_toolkit_adapter.metrics.vsd import (
    aabb_corners,
    crop_windows,
    depth_to_dist,
    distance_factor,
    hull_points,
    local_window,
    projected_bboxes,
    renders_empty,
    union_boxes,
    vsd_from_distances,
)

TAUS = np.arange(0.05, 0.51, 0.05)


def _maps(h=4, w=5):
    z = torch.zeros((1, h, w), dtype=torch.float64)
    return z.clone(), z.clone(), z.clone()


def test_identical_and_disjoint():
    test, est, gt = _maps()
    gt[0, :2, :2] = 500.0
    est[0, :2, :2] = 500.0
    assert vsd_from_distances(test, est, gt, 15.0, TAUS, [100.0]).tolist() == [[0.0] * 10]
    est[:] = 0
    est[0, 3, 3:] = 500.0  # 2 pixels elsewhere: union 6, intersection 0
    assert vsd_from_distances(test, est, gt, 15.0, TAUS, [100.0]).tolist() == [[1.0] * 10]
    est[:] = 0
    gt[:] = 0
    assert vsd_from_distances(test, est, gt, 15.0, TAUS, [100.0]).tolist() == [[1.0] * 10]  # empty union


def test_step_cost_per_tau_and_visibility():
    test, est, gt = _maps()
    gt[0, 0, :4] = 500.0
    est[0, 0, :4] = torch.tensor([500.0, 510.0, 530.0, 560.0])  # |diff| / 100 = 0, .1, .3, .6
    e = vsd_from_distances(test, est, gt, 15.0, TAUS, [100.0])[0]
    # test depth 0 everywhere: all visible; union = intersection = 4 px;
    # costs: 3 px at tau 0.05 and 0.1, 2 px at 0.15..0.25, 1 px from tau 0.3 on (the toolkit's tau
    # np.arange(...)[5] is 0.30000000000000004 > 0.3), so errors 0.75 ... 0.25
    taus = TAUS
    want = [(np.array([0.0, 0.1, 0.3, 0.6]) >= t).sum() / 4 for t in taus]
    assert e.tolist() == pytest.approx(want)
    assert want[0] == 0.75 and want[-1] == 0.25
    # an occluder 20 mm in front of the model (test = 480 < 500 - 15) hides the GT pixels; the
    # estimate is hidden too except where the OR rule keeps it (GT-visible and est > 0)
    test[0, 0, :2] = 480.0
    e = vsd_from_distances(test, est, gt, 15.0, TAUS, [100.0])[0]
    # pixels 0, 1: GT hidden; est pixel 0 (500) and 1 (510) hidden as well -> only pixels 2, 3 count
    want = [(np.array([0.3, 0.6]) >= t).sum() / 2 for t in taus]
    assert e.tolist() == pytest.approx(want)


def test_visibility_delta_is_inclusive_and_or_rule():
    test, est, gt = _maps(1, 3)
    test[0, 0, 0] = 500.0
    gt[0, 0, 0] = 515.0  # exactly delta behind the test surface: visible (<=)
    gt[0, 0, 1] = 520.0  # test depth 0 at this pixel: visible
    est[0, 0, 0] = 600.0  # far behind: not visible by itself, kept by the OR rule (GT visible, est > 0)
    e = vsd_from_distances(test, est, gt, 15.0, TAUS, [1000.0])[0]
    # union: pixels 0 (both), 1 (GT only) -> 2; intersection: pixel 0 with |diff| = 85 / 1000 = 0.085
    want = [((0.085 >= t) + 1) / 2 for t in TAUS]
    assert e.tolist() == pytest.approx(want)


def test_distance_factor_and_windows():
    K = np.array([[500.0, 0, 2.0], [0, 400.0, 1.0], [0, 0, 1]])
    f = distance_factor(K, 3, 5)
    assert f[1, 2].item() == 1.0  # the principal point (u = x convention)
    assert f[1, 3].item() == pytest.approx(np.sqrt(1 + (1 / 500) ** 2))
    d = torch.full((3, 5), 1000.0)
    assert depth_to_dist(d, f)[0, 0].item() == pytest.approx(1000 * np.sqrt(1 + (2 / 500) ** 2 + (1 / 400) ** 2))
    img = torch.arange(2 * 4 * 6, dtype=torch.float32).reshape(2, 4, 6)
    win = torch.tensor([[1, 1, 4, 3], [4, 0, 6, 4]])
    c = crop_windows(img, torch.tensor([0, 1]), win)
    assert c.shape == (2, 4, 3)
    assert torch.equal(c[0, :2, :3], img[0, 1:3, 1:4]) and (c[0, 2:] == 0).all()
    assert torch.equal(c[1, :, :2], img[1, :, 4:6]) and (c[1, :, 2] == 0).all()
    # a source with an origin: pixel (y, x) of the source is image pixel (y + 1, x + 4)
    c2 = crop_windows(
        img[1:, :, :2].clone(), torch.tensor([0]), torch.tensor([[3, 1, 6, 3]]), origin=torch.tensor([[4, 1]])
    )
    assert c2[0, 0].tolist() == [0.0, img[1, 0, 0].item(), img[1, 0, 1].item()]
    u = union_boxes(torch.tensor([[0, 0, 2, 2], [5, 5, 5, 9]]), torch.tensor([[1, 3, 4, 4], [1, 1, 2, 2]]))
    assert u.tolist() == [[0, 0, 4, 4], [1, 1, 2, 2]]  # an empty box is ignored


def test_projected_boxes_contain_the_rendered_pixels():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int64)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    R = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    t = torch.tensor([[0.0, 0, 600], [250, -180, 700], [-400, 0, 500]], dtype=torch.float64)  # the last one off-image
    boxes = projected_bboxes(torch.as_tensor(hull_points(v)), R, t, K, 480, 640)
    out = render_mesh(v, f, K, R.float(), t.float(), 480, 640, pixel_offset=0.5)
    # a sphere of radius 40 mm at 600 / 700 mm covers about pi (572 * 40 / z)^2 pixels
    for b, z in ((0, 600.0), (1, 700.0)):
        ys, xs = np.nonzero(out.depth[b].numpy() > 0)
        assert len(xs) == pytest.approx(np.pi * (572.4 * 40.0 / z) ** 2, rel=0.1)
        x0, y0, x1, y1 = boxes[b].tolist()
        assert x0 <= xs.min() and xs.max() < x1 and y0 <= ys.min() and ys.max() < y1
    assert not (out.depth[2] > 0).any() and boxes[2, 2] == boxes[2, 0]  # off-image: nothing, empty box
    assert boxes[0].tolist()[0] > 200 and boxes[0].tolist()[2] < 450
    clipped = render_mesh(v, f, K, R.float(), t.float(), 480, 640, pixel_offset=0.5, bbox=boxes).depth
    assert torch.equal(clipped, out.depth)  # the box is a pure speed hint


def test_local_window_is_inside_the_box_whatever_the_windows():
    """Windows anywhere (inside, overlapping, disjoint on any side, empty) come back inside the box,
    in its coordinates, never out of range: the class of the IndexError that once stopped
    ``eval`` in ``_hopeless_pairs`` on a valid LM-O CSV."""
    rng = np.random.default_rng(0)
    x0y0 = rng.integers(0, 50, (500, 2))
    box = torch.as_tensor(np.concatenate([x0y0, x0y0 + rng.integers(0, 30, (500, 2))], 1))
    lo = torch.as_tensor(rng.integers(-100, 150, (500, 2)))
    win = torch.cat([lo, lo + torch.as_tensor(rng.integers(-5, 60, (500, 2)))], 1)
    loc = local_window(win, box)
    w, h = box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]
    assert (loc >= 0).all() and (loc[:, 2] <= w).all() and (loc[:, 3] <= h).all()
    assert (loc[:, 2] >= loc[:, 0]).all() and (loc[:, 3] >= loc[:, 1]).all()
    # the same pixels as a brute-force intersection
    for i in range(0, 500, 7):
        ix = max(0, min(int(win[i, 2]), int(box[i, 2])) - max(int(win[i, 0]), int(box[i, 0])))
        iy = max(0, min(int(win[i, 3]), int(box[i, 3])) - max(int(win[i, 1]), int(box[i, 1])))
        assert int((loc[i, 2] - loc[i, 0]) * (loc[i, 3] - loc[i, 1])) == ix * iy


def test_the_toolkit_renderer_draws_nothing_once_the_model_box_reaches_the_camera_plane():
    """renderer_vispy clips to [min, max] camera z of the model's box corners: nothing is drawn when
    the nearest corner is at z <= 0, everything when it is in front (however close)."""
    corners = aabb_corners(np.array([[-20.0, -15, -10], [20, 15, 10], [0, 0, 0]]))
    assert corners.shape == (8, 3) and corners[:, 2].min() == -10 and corners[:, 0].max() == 20
    R = np.stack([np.eye(3)] * 5)
    t = np.array([[0, 0, 400.0], [0, 0, 10.0], [0, 0, 10.001], [0, 0, -400.0], [0, 0, 5.0]])
    assert renders_empty(corners, R, t).tolist() == [False, True, False, True, True]


# Two faces of LM-O object 1 (models_eval) under an estimate of fuzz-dense (scene 2, image 3), in camera
# coordinates (mm): a fold, face 1 in front of face 0 at pixel (423, 255). The toolkit's OpenGL render
# gives the nearest surface along the ray through the pixel centre (x + 0.5, y + 0.5); a float32
# rasterisation let the farther face win there (944.816 mm instead of 943.536 mm).
FOLD_VERTS = np.array(
    [
        [161.8136767747, 22.6627327437, 942.6168306752],
        [162.2350007038, 22.5418204756, 945.3326589285],
        [162.3470675873, 20.8250154453, 945.2549016014],
        [161.97112395, 21.7424889912, 943.8366533505],
        [162.0171206321, 23.5043873718, 944.1859640672],
    ]
)
FOLD_FACES = np.array([[1, 3, 2], [0, 3, 4]])
LMO_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _ray_hits(verts, faces, K, x, y):
    """z (mm) where the ray through image point (x, y) meets each face's plane, and whether the hit
    lies inside the face (barycentric coordinates >= 0), in float64."""
    d = np.linalg.solve(K, [x, y, 1.0])
    zs, inside = [], []
    for f in faces:
        a, b, c = verts[f]
        n = np.cross(b - a, c - a)
        s = (n @ a) / (n @ d)  # ray point s * d, with d_z = 1: s is the depth
        p = s * d
        w = [np.cross(verts[f[(i + 1) % 3]] - p, verts[f[(i + 2) % 3]] - p) @ n for i in range(3)]
        zs.append(s)
        inside.append(all(wi >= 0 for wi in w) or all(wi <= 0 for wi in w))
    return np.array(zs), np.array(inside)


def test_scorer_renders_give_the_nearest_face_at_the_pixel_centre():
    from bop_toolkit_adapter.eval import vsd_stage

    x, y = 423, 255
    zs, inside = _ray_hits(FOLD_VERTS, FOLD_FACES, LMO_K, x + 0.5, y + 0.5)
    assert inside.all()  # both faces cover the pixel centre: the nearer one must win
    want = zs.min()
    assert abs(want - 943.5362649715) < 1e-6 and zs.max() - want > 1.0
    obj = vsd_stage._Object(
        "fold",
        torch.as_tensor(FOLD_VERTS, dtype=vsd_stage.RENDER_DTYPE),
        torch.as_tensor(FOLD_FACES),
        torch.as_tensor(FOLD_VERTS),
        aabb_corners(FOLD_VERTS),
        100.0,
    )
    crops, boxes = vsd_stage.render_crops(
        obj, np.eye(3)[None], np.zeros((1, 3)), torch.as_tensor(LMO_K)[None], 480, 640
    )
    x0, y0 = int(boxes[0, 0]), int(boxes[0, 1])
    got = float(crops[0, y - y0, x - x0])
    assert abs(got - want) < 1e-3, got  # up to half a step of the toolkit's 16-bit depth buffer
    # the same faces rasterised in float32 give the farther face: the reason the scorer renders in float64
    r32 = render_mesh(
        torch.as_tensor(FOLD_VERTS, dtype=torch.float32),
        torch.as_tensor(FOLD_FACES),
        LMO_K,
        torch.eye(3)[None],
        torch.zeros(1, 3),
        480,
        640,
        pixel_offset=0.5,
        dtype=torch.float32,
    )
    assert abs(float(r32.depth[0, y, x]) - zs.max()) < 1e-2


def test_toolkit_depth_buffer_16_by_hand():
    from bop_toolkit_adapter.metrics.vsd import depth_buffer_16

    near, far = 900.0, 1000.0
    z = torch.tensor([[[950.0, 0.0, 999.9999, 900.0, 987.654321]]], dtype=torch.float64)
    got = depth_buffer_16(z, [near], [far])[0, 0]
    d = far / (far - near) * (1 - near / 950.0)  # window depth 0.5263157...
    q = np.float32(round(d * 65535)) / np.float32(65535)  # 16-bit unorm, read back as float32
    want = (near * far / (near - far)) / (np.float64(q) + far / (near - far))
    assert round(d * 65535) == 34492 and got[0].item() == want
    assert got[1].item() == 0.0  # nothing rendered stays 0
    assert got[2].item() == 0.0  # within half a step of the far plane: d == 1 reads as background
    assert got[3].item() == pytest.approx(900.0, abs=1e-9)
    step = (far - near) * 987.654321**2 / (near * far) / 65535  # mm per depth-buffer step there
    assert 0 < abs(got[4].item() - 987.654321) <= 0.5 * step + 1e-9


def test_subpixel_snapping_decides_coverage_on_the_snapped_triangles():
    """render_mesh(subpixel_bits=8): a sample is covered iff it is inside a triangle whose projected
    vertices are rounded to multiples of 1/256 pixel in sample space (pixel x samples u = x + 0.5),
    as Mesa llvmpipe's fixed-point rasteriser does; depth is unchanged (a fronto-parallel plane here)."""
    rng = np.random.default_rng(3)
    H, W = 80, 120
    K = np.array([[1000.0, 0, 0], [0, 1000.0, 0], [0, 0, 1]])  # at z = 1000 mm, u = X and v = Y (mm = px)
    corners = np.stack(np.meshgrid(np.arange(0, W, 5.0), np.arange(0, H, 5.0)), -1).reshape(-1, 2)
    n = len(corners)  # one triangle inside each 5 x 5 cell: many edge pixels
    uv = corners[:, None, :] + rng.uniform(0.2, 4.8, size=(n, 3, 2))
    verts = np.concatenate([uv.reshape(-1, 2), np.full((3 * n, 1), 1000.0)], 1)
    faces = np.arange(3 * n).reshape(n, 3)
    args = (
        torch.as_tensor(verts),
        torch.as_tensor(faces),
        K,
        torch.eye(3, dtype=torch.float64)[None],
        torch.zeros(1, 3, dtype=torch.float64),
        H,
        W,
    )
    snapped = render_mesh(*args, pixel_offset=0.5, subpixel_bits=8).depth[0].numpy()
    exact = render_mesh(*args, pixel_offset=0.5).depth[0].numpy()
    s = np.round((uv - 0.5) * 256) / 256 + 0.5  # the snapped vertices, image coordinates
    ys, xs = np.mgrid[0:H, 0:W]
    px, py = xs + 0.5, ys + 0.5
    inside = np.zeros((H, W), bool)
    on_edge = np.zeros((H, W), bool)
    for a, b, c in s:
        e = [(q[0] - p[0]) * (py - p[1]) - (q[1] - p[1]) * (px - p[0]) for p, q in ((a, b), (b, c), (c, a))]
        e = np.stack(e) * np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        inside |= (e > 0).all(0)
        on_edge |= (e >= 0).all(0) & (e == 0).any(0)
    check = ~on_edge
    assert ((snapped > 0) == inside)[check].all()
    assert ((exact > 0) != inside)[check].sum() >= 2  # the snapping changed some pixels of this case
    assert np.all(snapped[snapped > 0] == pytest.approx(1000.0))


# ---------------------------------------------------------------------------------------------
# Back-face culling of the scorer's renders: the same depth, about half the faces rasterised.
# ---------------------------------------------------------------------------------------------


def _closed_meshes():
    """Closed meshes (mm): a finely subdivided sphere, a box, and the two stuck together (two pieces)."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=60.0)
    box = trimesh.creation.box(extents=(80.0, 50.0, 30.0))
    both = trimesh.util.concatenate([sphere, box.copy().apply_translation((90.0, 0.0, 0.0))])
    return [(np.asarray(m.vertices), np.asarray(m.faces)) for m in (sphere, box, both)]


def test_back_face_signs_of_closed_flipped_and_open_meshes():
    from bop_toolkit_adapter.metrics.vsd import back_face_signs

    for v, f in _closed_meshes():
        assert np.array_equal(back_face_signs(v, f), np.ones(len(f)))  # counter-clockwise seen from outside
        assert np.array_equal(back_face_signs(v, f[:, ::-1]), -np.ones(len(f)))  # inside out
        flipped = f.copy()
        flipped[[3, 7]] = flipped[[3, 7], ::-1]  # a few faces wound the other way (as in LM-O's obj 5 and 10)
        want = np.ones(len(f))
        want[[3, 7]] = -1
        assert np.array_equal(back_face_signs(v, flipped), want)
        assert back_face_signs(v, f[1:]) is None  # a hole: nothing may be culled
        assert back_face_signs(v, np.concatenate([f, f[:1]])) is None  # an edge of three faces


def test_culled_renders_are_the_renders():
    """render_mesh(cull_planes=...) on closed meshes gives the same depth, bit for bit, as the full
    render (VSD settings: float64, 1/256-px snapping, boxes), for poses near and far, edge-on views,
    a mesh with flipped faces and one crossing the near plane; and it rasterises about half the faces."""
    from bop_oneviewall.render.raster import _facing, face_planes
    from bop_toolkit_adapter.metrics.vsd import back_face_signs

    rng = np.random.default_rng(0)
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
    H, W = 480, 640
    for v, f in _closed_meshes():
        f = f.copy()
        f[::11] = f[::11, ::-1]
        planes = face_planes(torch.as_tensor(v).t(), torch.as_tensor(f).t().contiguous(), back_face_signs(v, f))
        Rs = torch.as_tensor(
            np.stack([trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3] for _ in range(12)])
        )
        ts = torch.as_tensor(np.c_[rng.uniform(-150, 150, (12, 2)), rng.uniform(300, 1500, 12)])
        ts[0] = torch.tensor([0.0, 0.0, 40.0])  # crosses the near plane: every face kept
        Rs[1] = torch.eye(3, dtype=torch.float64)  # the box's faces edge-on at the image centre
        ts[1] = torch.tensor([0.0, 0.0, 700.0])
        box = torch.as_tensor(np.c_[rng.integers(0, 200, (12, 2)), rng.integers(400, 640, (12, 2))])
        for bbox in (None, box):
            kw = dict(pixel_offset=0.5, dtype=torch.float64, subpixel_bits=8, bbox=bbox, near=10.0)
            full = render_mesh(torch.as_tensor(v), torch.as_tensor(f), K, Rs, ts, H, W, **kw).depth
            culled = render_mesh(torch.as_tensor(v), torch.as_tensor(f), K, Rs, ts, H, W, cull_planes=planes, **kw)
            assert torch.equal(full, culled.depth)
            assert (full > 0).sum() > 1000
        zc = (Rs[2:] @ torch.as_tensor(v).t() + ts[2:, :, None]).transpose(1, 2)
        cam = (zc[..., 0].reshape(-1), zc[..., 1].reshape(-1), zc[..., 2].reshape(-1), None)
        kc = np.tile([K[0, 0], 0.0, 0.0, K[1, 1], 0.0], (10, 1))
        kept = len(_facing(planes, cam, kc, Rs[2:], ts[2:], 10.0, 8)) / (10 * len(f))
        assert 0.45 < kept < 0.7, kept


def test_scorer_object_is_built_once_per_model_file(tmp_path):
    from bop_toolkit_adapter.eval import vsd_stage

    class _Info:
        diameter = 100.0

    class _Model:
        vertices = FOLD_VERTS.astype(np.float32)
        faces = FOLD_FACES

    class _Dataset:  # what vsd_stage._object reads of a BopDataset
        models_info = {1: _Info()}

        def models_dir(self, eval_models):
            return tmp_path

        def model(self, obj_id, eval_models=True):
            self.reads += 1
            return _Model()

    ply = tmp_path / "obj_000001.ply"
    ply.write_bytes(b"ply")
    ds = _Dataset()
    ds.reads = 0
    a = vsd_stage._object(ds, 1, None)
    assert vsd_stage._object(ds, 1, None) is a and ds.reads == 1
    assert a.mesh is not None and torch.equal(a.mesh.vertices, a.verts) and a.diameter == 100.0
    ply.write_bytes(b"ply, changed")  # another file (size): built again
    b = vsd_stage._object(ds, 1, None)
    assert b is not a and ds.reads == 2
    _Info.diameter = 120.0  # another diameter: built again
    c = vsd_stage._object(ds, 1, None)
    assert c is not b and c.diameter == 120.0 and vsd_stage._object(ds, 1, None) is c
    # the eval's parent builds them before forking its workers; an object it cannot build (2: no
    # models_info entry) is left to the scorer, which reports it in its own order
    ply.write_bytes(b"ply, changed again")
    (tmp_path / "obj_000002.ply").write_bytes(b"ply")
    vsd_stage.warm_objects(ds, [1, 2], None)
    assert ds.reads == 5  # 1 again (changed), 2 read then given up
    assert vsd_stage._object(ds, 1, None) is not c and ds.reads == 5


def test_pair_windows_are_batched_by_padded_pixels():
    from bop_toolkit_adapter.eval import vsd_stage

    g = torch.Generator().manual_seed(1)
    x0 = torch.randint(0, 500, (60,), generator=g)
    y0 = torch.randint(0, 400, (60,), generator=g)
    size = torch.randint(0, 200, (60, 2), generator=g)
    win = torch.stack([x0, y0, x0 + size[:, 0], y0 + size[:, 1]], 1)
    win[:3, 2] = win[:3, 0]  # empty windows count as 1 x 1
    hw = torch.stack([win[:, 3] - win[:, 1], win[:, 2] - win[:, 0]], 1).clamp_min(1)
    seen = []
    for rows, h, w in vsd_stage.padded_batches(win):
        b = hw[torch.as_tensor(rows)]
        assert (h, w) == (int(b[:, 0].max()), int(b[:, 1].max()))
        padded = len(rows) * h * w
        if len(rows) > 1:
            assert padded <= vsd_stage.PAIR_BATCH_PIXELS
            assert padded <= vsd_stage.PAIR_BATCH_PADDING * int((b[:, 0] * b[:, 1]).sum())
        seen += list(rows)
    assert sorted(seen) == list(range(60))
