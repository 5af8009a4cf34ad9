"""Tests of bop_oneviewall.render against an independent method: brute-force Moller-Trumbore ray
casting in numpy (float64) through the pixel sample points (x + offset, y + offset).

(trimesh's RayMeshIntersector needs the optional ``rtree`` package, which is not installed, so the
ray caster is written here; it shares no code with the rasteriser.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from bop_oneviewall.geometry import look_at as geometry_look_at
from bop_oneviewall.render import PreparedMesh, prepare_mesh, render_depth, render_mesh
from bop_oneviewall.errors import BopInputError

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------
# independent reference: ray casting
# ---------------------------------------------------------------------------------------------


def raycast(vertices, faces, K, R, t, height, width, offset=0.5, near=1.0, colors=None):
    """Depth (H,W) mm (0 = miss), face index (H,W) (-1) and barycentric colour by casting one ray per
    pixel through (x + offset, y + offset), all triangles tested (float64)."""
    P = np.asarray(vertices, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
    tri = P[np.asarray(faces)]  # (F,3,3)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    xs, ys = np.meshgrid(np.arange(width) + offset, np.arange(height) + offset)
    q = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], 1)
    d = q @ np.linalg.inv(np.asarray(K, np.float64)).T  # (N,3), z = 1
    depth = np.zeros(len(d))
    face = np.full(len(d), -1)
    wts = np.zeros((len(d), 3))
    # speed-up only when every vertex is in front: a ray through image row band [r0, r1) can only hit
    # triangles whose projection overlaps the band (conservative, 1 px margin)
    in_front = bool((tri[..., 2] > near).all())
    if in_front:
        vy = (tri[..., 1] * K[1][1] / tri[..., 2] + K[1][2]) - offset
        vlo, vhi = vy.min(1) - 1, vy.max(1) + 1
    rows = max(1, 200_000 // max(len(faces) * width, 1)) if not in_front else 2
    for r0 in range(0, height, rows):
        s, e = r0 * width, min(height, r0 + rows) * width
        fsel = np.arange(len(faces)) if not in_front else np.nonzero((vhi >= r0) & (vlo <= r0 + rows))[0]
        if len(fsel) == 0:
            continue
        dd = d[s:e, None, :]  # (n,1,3)
        a0, a1, a2 = v0[fsel][None], e1[fsel][None], e2[fsel][None]
        p = np.cross(dd, a2)
        det = (a1 * p).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tv = -a0
            u = (tv * p).sum(-1) * inv
            qv = np.cross(tv, a1)
            v = (dd * qv).sum(-1) * inv
            z = (a2 * qv).sum(-1) * inv
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (z > near)
        z = np.where(hit, z, np.inf)
        k = z.argmin(1)
        zk = z[np.arange(len(k)), k]
        ok = np.isfinite(zk)
        depth[s:e] = np.where(ok, zk, 0)
        face[s:e] = np.where(ok, fsel[k], -1)
        uu, vv = u[np.arange(len(k)), k], v[np.arange(len(k)), k]
        wts[s:e] = np.stack([1 - uu - vv, uu, vv], 1) * ok[:, None]
    out = [depth.reshape(height, width), face.reshape(height, width)]
    if colors is not None:
        fc = np.asarray(colors, np.float64)[np.asarray(faces)[np.maximum(face, 0)]]  # (N,3,3)
        out.append(((fc * wts[:, :, None]).sum(1) * (face >= 0)[:, None]).reshape(height, width, 3))
    return out


def look_at(eye, target, up=(0.0, -1.0, 0.0)):
    """Model-to-camera (R, t) of a camera at ``eye`` (mm) looking at ``target`` (OpenCV axes), from
    the core's camera-to-world :func:`bop_oneviewall.geometry.look_at`."""
    eye, target, up = (torch.as_tensor(np.asarray(a, np.float64)) for a in (eye, target, up))
    R = geometry_look_at(eye[None], target[None], up)[0].T.numpy()
    return R, -R @ eye.numpy()


def make_mesh():
    """Two overlapping closed parts (a sphere and a box, mm) so that the z-test matters."""
    sph = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    box = trimesh.creation.box(extents=(60.0, 30.0, 90.0))
    box.apply_translation((30.0, 10.0, -10.0))
    m = trimesh.util.concatenate([sph, box])
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


K_SMALL = np.array([[70.0, 0.0, 31.7], [0.0, 72.0, 23.2], [0.0, 0.0, 1.0]])
H_SMALL, W_SMALL = 48, 64


def poses(n=3, seed=0, dist=260.0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        eye = rng.normal(size=3)
        eye = eye / np.linalg.norm(eye) * dist
        out.append(look_at(eye, rng.normal(scale=5.0, size=3)))
    return np.stack([p[0] for p in out]), np.stack([p[1] for p in out])


def compare(depth, ref, name=""):
    depth = np.asarray(depth, np.float64)
    m, mr = depth > 0, ref > 0
    agree = (m == mr).mean()
    both = m & mr
    err = np.abs(depth[both] - ref[both])
    assert agree > 0.995, f"{name}: mask agreement {agree:.4f}"
    assert both.sum() > 100, f"{name}: too few pixels ({both.sum()})"
    return agree, err


# ---------------------------------------------------------------------------------------------
# accuracy against ray casting
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_depth_and_mask_match_raycast(dtype):
    V, F = make_mesh()
    R, t = poses(3)
    out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=dtype)
    assert out.depth.dtype == dtype and out.depth.shape == (3, H_SMALL, W_SMALL)
    assert torch.equal(out.mask, out.depth > 0)
    for b in range(3):
        ref, _ = raycast(V, F, K_SMALL, R[b], t[b], H_SMALL, W_SMALL)
        agree, err = compare(out.depth[b].numpy(), ref, f"pose {b}")
        # float32: a sample within ~1e-5 px of an occluding contour may pick the other surface
        assert np.quantile(err, 0.995) < 1e-3, f"pose {b}: depth error {np.quantile(err, 0.995)} mm"
        if dtype == torch.float64:
            assert agree == 1.0
            assert err.max() < 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_equals_single_calls_and_is_deterministic(dtype):
    V, F = make_mesh()
    V = V.astype(np.float32) if dtype == torch.float32 else V
    R, t = poses(4, seed=1)
    Kb = np.stack([K_SMALL.copy() for _ in range(4)])
    Kb[2, 0, 0] *= 1.3  # per-pose intrinsics
    out = render_mesh(V, F, Kb, R, t, H_SMALL, W_SMALL, return_face_id=True)
    again = render_mesh(V, F, Kb, R, t, H_SMALL, W_SMALL, return_face_id=True)
    assert torch.equal(out.depth, again.depth) and torch.equal(out.face_id, again.face_id)
    # tiny chunks (one pose per chunk, few pairs per chunk) give the same images
    small = render_mesh(V, F, Kb, R, t, H_SMALL, W_SMALL, return_face_id=True, max_pairs=97, max_faces_per_chunk=1)
    assert torch.equal(out.depth, small.depth) and torch.equal(out.face_id, small.face_id)
    for b in range(4):
        one = render_mesh(V, F, Kb[b], R[b], t[b], H_SMALL, W_SMALL, return_face_id=True)
        assert torch.equal(one.depth[0], out.depth[b])
        assert torch.equal(one.face_id[0], out.face_id[b])
        assert int((out.face_id[b] >= 0).sum()) == int(out.mask[b].sum()) > 100


def test_face_ids_match_raycast_on_closed_mesh():
    V, F = make_mesh()
    R, t = poses(1, seed=3)
    out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=torch.float64, return_face_id=True)
    ref, rf = raycast(V, F, K_SMALL, R[0], t[0], H_SMALL, W_SMALL)
    both = (rf >= 0) & (out.face_id[0].numpy() >= 0)
    # the same face wins except on samples exactly on a shared edge (either side is correct there)
    assert (out.face_id[0].numpy()[both] == rf[both]).mean() > 0.99


@pytest.mark.shared
def test_lmo_model_matches_raycast(lmo_dataset):
    model = lmo_dataset.model(1)
    scene = lmo_dataset.scene(2)
    im = scene.im_ids[1]
    gt = [g for g in scene.gt[im] if g.obj_id == 1][0]
    # downscaled camera centred on the object: a 40 x 36 image
    K = np.array([[450.0, 0.0, 20.3], [0.0, 450.0, 18.1], [0.0, 0.0, 1.0]])
    t = np.array([0.0, 0.0, gt.t[2]])
    R = gt.R
    out = render_mesh(model.vertices, model.faces, K, R, t, 36, 40)
    ref, _ = raycast(model.vertices, model.faces, K, R, t, 36, 40)
    agree, err = compare(out.depth[0].numpy(), ref, "lmo obj 1")
    assert np.quantile(err, 0.99) < 1e-3 and np.median(err) < 1e-4


# ---------------------------------------------------------------------------------------------
# pixel convention
# ---------------------------------------------------------------------------------------------


def test_pixel_offset_equals_principal_point_shift():
    V, F = make_mesh()
    R, t = poses(2, seed=4)
    a = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, pixel_offset=0.5, dtype=torch.float64)
    K2 = K_SMALL.copy()
    K2[0, 2] -= 0.5
    K2[1, 2] -= 0.5
    b = render_mesh(V, F, K2, R, t, H_SMALL, W_SMALL, pixel_offset=0.0, dtype=torch.float64)
    assert (a.mask == b.mask).float().mean() > 0.999
    both = a.mask & b.mask
    assert torch.allclose(a.depth[both], b.depth[both], atol=1e-6)
    # offset 1 = the image shifted by exactly one pixel: pixel (x, y) at offset 1 = (x+1, y+1) at offset 0
    c0 = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, pixel_offset=0.0, dtype=torch.float64)
    c1 = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, pixel_offset=1.0, dtype=torch.float64)
    s0, s1 = c0.depth[:, 1:, 1:], c1.depth[:, :-1, :-1]
    assert ((s0 > 0) == (s1 > 0)).float().mean() > 0.999
    m = (s0 > 0) & (s1 > 0)
    assert torch.allclose(s0[m], s1[m], atol=1e-6)
    # and offsets 0 and 0.5 really differ
    assert (c0.mask != a.mask).sum() > 10


def test_pixel_offset_matches_raycast_offset():
    V, F = make_mesh()
    R, t = poses(1, seed=5)
    for off in (0.0, 0.5):
        out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, pixel_offset=off, dtype=torch.float64)
        ref, _ = raycast(V, F, K_SMALL, R[0], t[0], H_SMALL, W_SMALL, offset=off)
        assert ((out.depth[0].numpy() > 0) == (ref > 0)).all()


def test_watertight_grid_with_vertices_on_sample_points():
    """A planar grid whose vertices and edges pass exactly through sample points: every sample inside
    is drawn by exactly one face (no holes; even and odd faces rendered apart are disjoint)."""
    n = 8  # 8 x 8 cells of 2 x 2 px, vertices at integer sample coordinates
    gx, gy = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    diag = np.arange(len(quads)) % 3 == 0  # mix both diagonals
    f1 = np.where(diag[:, None], quads[:, [0, 1, 2]], quads[:, [0, 1, 3]])
    f2 = np.where(diag[:, None], quads[:, [0, 2, 3]], quads[:, [1, 2, 3]])
    F = np.concatenate([f1, f2])
    z = 500.0
    f = 100.0
    K = np.array([[f, 0, 0.0], [0, f, 0.0], [0, 0, 1]])
    # plane z = 500 mm; grid vertex (i, j) projects to pixel sample (3 + 2 i, 2 + 2 j) with offset 0
    V = np.stack([(3 + 2 * gx.ravel()) * z / f, (2 + 2 * gy.ravel()) * z / f, np.full(gx.size, z)], 1)
    eye = (np.eye(3), np.zeros(3))
    full = render_mesh(V, F, K, eye[0], eye[1], 24, 24, pixel_offset=0.0, dtype=torch.float64)
    inside = np.zeros((24, 24), bool)
    inside[2 : 2 + 2 * n + 1, 3 : 3 + 2 * n + 1] = True  # closed square of samples (boundary included or not)
    m = full.mask[0].numpy()
    inner = np.zeros_like(inside)
    inner[3 : 2 + 2 * n, 4 : 3 + 2 * n] = True
    assert m[inner].all(), "hole inside the grid"
    assert not m[~inside].any()
    assert np.allclose(full.depth[0].numpy()[m], z)
    ea = render_mesh(V, F[0::2], K, eye[0], eye[1], 24, 24, pixel_offset=0.0).mask[0].numpy()
    eb = render_mesh(V, F[1::2], K, eye[0], eye[1], 24, 24, pixel_offset=0.0).mask[0].numpy()
    assert not (ea & eb).any(), "a sample drawn by two faces of a planar mesh"
    assert np.array_equal(ea | eb, m)


# ---------------------------------------------------------------------------------------------
# colour
# ---------------------------------------------------------------------------------------------


def oblique_quad():
    """A 200 x 200 mm quad in the model plane z = 0, seen obliquely (strong perspective)."""
    V = np.array([[-100.0, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    R, t = look_at((0.0, -260.0, 160.0), (0.0, 0.0, 0.0))
    return V, F, R, t


def test_vertex_colors_are_perspective_correct():
    V, F, R, t = oblique_quad()
    # colour = linear in the model x, y coordinate: red = (x + 100) / 200, green = (y + 100) / 200
    C = np.stack([(V[:, 0] + 100) / 200, (V[:, 1] + 100) / 200, np.full(4, 0.25)], 1)
    out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, vertex_colors=C, dtype=torch.float64)
    ref, rf, rc = raycast(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, colors=C)
    m = out.mask[0].numpy() & (ref > 0)
    assert m.sum() > 300
    rgb = out.rgb[0].numpy()
    assert np.abs(rgb[m] - rc[m]).max() < 1e-6
    assert (rgb[~out.mask[0].numpy()] == 0).all()
    assert np.ptp(rgb[m][:, 1]) > 0.5
    # the test is sensitive: screen-space (affine, not perspective-correct) interpolation of the
    # colours differs by more than 2 % somewhere on this oblique quad
    P = V @ R.T + t
    uv2 = np.stack(
        [K_SMALL[0, 0] * P[:, 0] / P[:, 2] + K_SMALL[0, 2], K_SMALL[1, 1] * P[:, 1] / P[:, 2] + K_SMALL[1, 2]], 1
    )
    ys, xs = np.nonzero(m)
    q = np.stack([xs + 0.5, ys + 0.5], 1)
    tri = uv2[F[rf[ys, xs]]]  # (n,3,2)
    T2 = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], 2)  # (n,2,2)
    w12 = np.linalg.solve(T2, (q - tri[:, 0])[..., None])[..., 0]
    w = np.concatenate([1 - w12.sum(1, keepdims=True), w12], 1)
    affine = (C[F[rf[ys, xs]]] * w[..., None]).sum(1)
    assert np.abs(affine - rgb[ys, xs]).max() > 0.02


def test_two_colour_mesh():
    sph = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    a, b = sph.copy(), sph.copy()
    a.apply_translation((-35.0, 0, 0))
    b.apply_translation((35.0, 0, 0))
    V = np.concatenate([a.vertices, b.vertices])
    F = np.concatenate([a.faces, b.faces + len(a.vertices)])
    col = np.zeros((len(V), 3), np.uint8)
    col[: len(a.vertices)] = (255, 0, 0)
    col[len(a.vertices) :] = (0, 0, 255)
    out = render_mesh(V, F, K_SMALL, np.eye(3), (0, 0, 300.0), H_SMALL, W_SMALL, vertex_colors=col)
    ref, rf = raycast(V, F, K_SMALL, np.eye(3), (0, 0, 300.0), H_SMALL, W_SMALL)
    rgb = out.rgb[0].numpy()
    left = (rf >= 0) & (rf < len(a.faces)) & out.mask[0].numpy()
    right = (rf >= len(a.faces)) & out.mask[0].numpy()
    assert left.sum() > 50 and right.sum() > 50
    assert np.allclose(rgb[left], (1, 0, 0)) and np.allclose(rgb[right], (0, 0, 1))


def test_texture_sampling_convention():
    """Texture with R = 10 * column, G = 10 * row (from the top): bilinear sampling reproduces a linear
    function exactly, so every pixel's colour tells its (u, v) under the OpenGL convention
    (texel centres at (i + 0.5) / W, v = 0 at the bottom row)."""
    Wt, Ht = 16, 8
    tex = np.zeros((Ht, Wt, 3), np.uint8)
    tex[..., 0] = 10 * np.arange(Wt)[None, :]
    tex[..., 1] = 10 * np.arange(Ht)[:, None]
    tex[..., 2] = 77
    V, F, R, t = oblique_quad()
    uv = (V[:, :2] + 100) / 200  # u along model x, v along model y
    out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, uv=uv, texture=tex, dtype=torch.float64)
    # expected: from the ray-cast surface point
    _, rf, ruv = raycast(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, colors=np.c_[uv, np.zeros(4)])
    tx = ruv[..., 0] * Wt - 0.5
    ty = (1 - ruv[..., 1]) * Ht - 0.5
    ok = out.mask[0].numpy() & (rf >= 0) & (tx >= 0) & (tx <= Wt - 1) & (ty >= 0) & (ty <= Ht - 1)
    assert ok.sum() > 200
    rgb = out.rgb[0].numpy() * 255
    assert np.abs(rgb[ok, 0] - 10 * tx[ok]).max() < 1e-6
    assert np.abs(rgb[ok, 1] - 10 * ty[ok]).max() < 1e-6
    assert np.allclose(rgb[out.mask[0].numpy(), 2], 77)


# ---------------------------------------------------------------------------------------------
# near plane, windows, inputs, devices
# ---------------------------------------------------------------------------------------------


def test_mesh_partly_behind_camera_is_clipped():
    # a floor plane y = 40 mm from z = -300 (behind) to z = 2000 mm, plus a box straddling z = 0
    floor = np.array([[-500.0, 40, -300], [500, 40, -300], [500, 40, 2000], [-500, 40, 2000]])
    ff = np.array([[0, 1, 2], [0, 2, 3]])
    box = trimesh.creation.box(extents=(40.0, 40.0, 200.0))
    box.apply_translation((-25.0, -10.0, 20.0))  # z from -80 to 120 mm
    V = np.concatenate([floor, box.vertices])
    F = np.concatenate([ff, box.faces + 4])
    eye3 = np.eye(3)
    out = render_mesh(V, F, K_SMALL, eye3, np.zeros(3), H_SMALL, W_SMALL, dtype=torch.float64)
    ref, _ = raycast(V, F, K_SMALL, eye3, np.zeros(3), H_SMALL, W_SMALL)
    d = out.depth[0].numpy()
    assert ((d > 0) == (ref > 0)).mean() > 0.995
    both = (d > 0) & (ref > 0)
    assert np.abs(d[both] - ref[both]).max() < 1e-6
    assert d.max() <= 2000 + 1e-6 and (d[d > 0] >= 1.0).all()
    # entirely behind the camera: nothing
    behind = render_mesh(V, F, K_SMALL, eye3, np.array([0.0, 0.0, -2500.0]), H_SMALL, W_SMALL)
    assert not behind.mask.any()
    # a larger near plane cuts more
    far_near = render_mesh(V, F, K_SMALL, eye3, np.zeros(3), H_SMALL, W_SMALL, near=150.0, dtype=torch.float64)
    ref2, _ = raycast(V, F, K_SMALL, eye3, np.zeros(3), H_SMALL, W_SMALL, near=150.0)
    d2 = far_near.depth[0].numpy()
    assert ((d2 > 0) == (ref2 > 0)).mean() > 0.995 and (d2[d2 > 0] >= 150.0).all()


def test_big_faces_batched_match_raycast():
    """Faces covering most of the image (the tiled path) in front of small ones, two poses at once."""
    quad = np.array([[-300.0, -300, 0], [300, -300, 0], [300, 300, 0], [-300, 300, 0]])
    sph = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    V = np.concatenate([quad, np.asarray(sph.vertices) + (0, 0, 40.0)])
    F = np.concatenate([[[0, 1, 2], [0, 2, 3]], np.asarray(sph.faces) + 4])
    R = np.stack([look_at((0, 0, 400.0), (0, 0, 0))[0], look_at((120.0, -80, 380), (0, 0, 0))[0]])
    t = np.stack([look_at((0, 0, 400.0), (0, 0, 0))[1], look_at((120.0, -80, 380), (0, 0, 0))[1]])
    out = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=torch.float64, return_face_id=True)
    tiny = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=torch.float64, return_face_id=True, max_pairs=1)
    assert torch.equal(out.depth, tiny.depth) and torch.equal(out.face_id, tiny.face_id)
    for b in range(2):
        ref, rf = raycast(V, F, K_SMALL, R[b], t[b], H_SMALL, W_SMALL)
        d = out.depth[b].numpy()
        assert ((d > 0) == (ref > 0)).all()
        assert np.abs(d - ref).max() < 1e-6
        assert (rf < 2).sum() > 1000 and ((out.face_id[b].numpy() < 2) == (rf < 2)).mean() > 0.995


def test_bbox_window():
    V, F = make_mesh()
    R, t = poses(2, seed=6)
    full = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL)
    win = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, bbox=(20, 10, 45, 38))
    inside = torch.zeros(H_SMALL, W_SMALL, dtype=torch.bool)
    inside[10:38, 20:45] = True
    assert torch.equal(win.depth[:, inside], full.depth[:, inside])
    assert not win.mask[:, ~inside].any()
    per_pose = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, bbox=[(20, 10, 45, 38), (0, 0, 64, 48)])
    assert torch.equal(per_pose.depth[0], win.depth[0]) and torch.equal(per_pose.depth[1], full.depth[1])


def test_prepared_mesh_and_render_depth():
    V, F = make_mesh()
    R, t = poses(2, seed=7)
    mesh = prepare_mesh(V, F, dtype=torch.float64)
    assert isinstance(mesh, PreparedMesh) and mesh.faces.shape == F.shape
    a = render_mesh(mesh, None, K_SMALL, R, t, H_SMALL, W_SMALL)
    b = render_depth(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=torch.float64)
    assert torch.equal(a.depth, b)
    # torch inputs work too and keep float64 by default
    c = render_mesh(
        torch.as_tensor(V),
        torch.as_tensor(F),
        torch.as_tensor(K_SMALL),
        torch.as_tensor(R),
        torch.as_tensor(t),
        H_SMALL,
        W_SMALL,
    )
    assert c.depth.dtype == torch.float64 and torch.equal(c.depth, a.depth)


def test_cpu_threads_are_restored():
    V, F = make_mesh()
    R, t = poses(1)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        a = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL)  # renders with 1 thread
        assert torch.get_num_threads() == 2
        b = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, cpu_threads=None)  # caller's setting
        assert torch.get_num_threads() == 2
        assert torch.equal(a.depth, b.depth)
    finally:
        torch.set_num_threads(before)


def test_bad_inputs_raise():
    V, F = make_mesh()
    R, t = poses(1)
    with pytest.raises(BopInputError, match="vertices"):
        render_mesh(V[:, :2], F, K_SMALL, R, t, 10, 10)
    with pytest.raises(BopInputError, match="faces"):
        render_mesh(V, F + len(V), K_SMALL, R, t, 10, 10)
    with pytest.raises(BopInputError, match="'t'"):
        render_mesh(V, F, K_SMALL, R, np.zeros((2, 3)), 10, 10)
    with pytest.raises(BopInputError, match="'K'"):
        render_mesh(V, F, np.zeros((3, 3)), R, t, 10, 10)
    with pytest.raises(BopInputError, match="vertex_colors"):
        render_mesh(V, F, K_SMALL, R, t, 10, 10, vertex_colors=np.zeros((3, 3)))
    with pytest.raises(BopInputError, match="uv"):
        render_mesh(V, F, K_SMALL, R, t, 10, 10, texture=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(BopInputError, match="NaN"):
        render_mesh(np.full_like(V, np.nan), F, K_SMALL, R, t, 10, 10)


def test_empty_mesh_and_empty_view():
    out = render_mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), K_SMALL, np.eye(3), np.zeros(3), 8, 9)
    assert out.depth.shape == (1, 8, 9) and not out.mask.any()
    V, F = make_mesh()
    off = render_mesh(V, F, K_SMALL, np.eye(3), np.array([5000.0, 0, 300]), 8, 9)  # far off-screen
    assert not off.mask.any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available on this machine")
def test_cuda_matches_cpu():
    V, F = make_mesh()
    R, t = poses(3, seed=8)
    C = np.abs(np.sin(V / 17.0))
    cpu = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, vertex_colors=C, dtype=torch.float64)
    gpu = render_mesh(
        torch.as_tensor(V, device="cuda"),
        torch.as_tensor(F, device="cuda"),
        K_SMALL,
        R,
        t,
        H_SMALL,
        W_SMALL,
        vertex_colors=C,
    )
    assert gpu.depth.device.type == "cuda"
    assert torch.equal(gpu.mask.cpu(), cpu.mask)
    assert torch.allclose(gpu.depth.cpu(), cpu.depth, atol=1e-9)
    assert torch.allclose(gpu.rgb.cpu(), cpu.rgb, atol=1e-9)
    g32 = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, device="cuda", dtype=torch.float32)
    c32 = render_mesh(V, F, K_SMALL, R, t, H_SMALL, W_SMALL, dtype=torch.float32)
    assert (g32.mask.cpu() == c32.mask).float().mean() > 0.999


# ---------------------------------------------------------------------------------------------
# the BOP toolkit's renders (shared LM-O data)
# ---------------------------------------------------------------------------------------------


def _joint_render(ds, scene, im, offset):
    K = scene.K(im)
    best = torch.full((480, 640), float("inf"), dtype=torch.float64)
    for g in scene.gt[im]:
        m = ds.model(g.obj_id)
        d = render_mesh(m.vertices, m.faces, K, g.R, g.t, 480, 640, pixel_offset=offset, dtype=torch.float64).depth[0]
        best = torch.where(d > 0, torch.minimum(best, d), best)
    return torch.where(torch.isfinite(best), best, torch.zeros_like(best)).numpy()


@pytest.mark.shared
def test_gt_render_matches_toolkit_masks_and_depth(lmo_dataset):
    scene = lmo_dataset.scene(2)
    im = [i for i in scene.im_ids if i != 3][0]
    visib = np.zeros((480, 640), bool)
    for g in scene.gt[im]:
        visib |= scene.mask_visib(im, g.gt_id)
    ious = {}
    for off in (0.0, 0.5):
        d = _joint_render(lmo_dataset, scene, im, off)
        ious[off] = ((d > 0) & visib).sum() / ((d > 0) | visib).sum()
        if off == 0.5:
            depth = scene.depth_mm(im)
            on = visib & (depth > 0) & (d > 0)
            diff = np.abs(depth[on] - d[on])
            # sensor model: sigma = 1.425e-3 z^2 m (about 1.3 mm at 1 m), rounded to mm
            assert np.median(diff) < 2.0, np.median(diff)
    assert ious[0.5] > 0.999, ious
    assert ious[0.5] > ious[0.0] + 0.002, ious


def test_crop_to_bbox_equals_the_cropped_full_render():
    """render_mesh(bbox=..., crop_to_bbox=True): (B, h, w) windows equal to the full renders cut at
    each pose's window (clipped to the image), zero past a smaller window; single and batched poses,
    depth, colour and face ids."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    v = torch.as_tensor(np.asarray(mesh.vertices))
    f = torch.as_tensor(np.asarray(mesh.faces))
    colors = torch.as_tensor(np.abs(np.asarray(mesh.vertices)) / 40.0).clamp(0, 1)
    K = np.array([[500.0, 0.0, 80.0], [0.0, 500.0, 60.0], [0.0, 0.0, 1.0]])
    R = torch.eye(3, dtype=torch.float64).repeat(3, 1, 1)
    t = torch.tensor([[0.0, 0.0, 600.0], [30.0, -10.0, 500.0], [-60.0, 40.0, 700.0]], dtype=torch.float64)
    bbox = torch.tensor([[40, 20, 120, 100], [60, 10, 170, 90], [-20, 50, 50, 130]])  # the last one clipped
    for sl in (slice(0, 1), slice(0, 3)):
        kw = dict(vertex_colors=colors, bbox=bbox[sl], return_face_id=True)
        full = render_mesh(v, f, K, R[sl], t[sl], 120, 160, **kw)
        crop = render_mesh(v, f, K, R[sl], t[sl], 120, 160, crop_to_bbox=True, **kw)
        win = bbox[sl].clone()
        win[:, 0::2] = win[:, 0::2].clamp(0, 160)
        win[:, 1::2] = win[:, 1::2].clamp(0, 120)
        h, w = int((win[:, 3] - win[:, 1]).max()), int((win[:, 2] - win[:, 0]).max())
        assert crop.depth.shape == (len(win), h, w)
        for b, (x0, y0, x1, y1) in enumerate(win.tolist()):
            for name in ("depth", "rgb", "face_id"):
                a, c = getattr(full, name)[b], getattr(crop, name)[b]
                assert torch.equal(c[: y1 - y0, : x1 - x0], a[y0:y1, x0:x1]), (b, name)
                empty = -1 if name == "face_id" else 0
                assert (c[y1 - y0 :] == empty).all() and (c[:, x1 - x0 :] == empty).all()
            assert (full.depth[b, y0:y1, x0:x1] > 0).any()
    with pytest.raises(BopInputError, match="crop_to_bbox needs a bbox"):
        render_mesh(v, f, K, R, t, 120, 160, crop_to_bbox=True)


def test_take_equals_index_select():
    from bop_oneviewall.render.primitives import take

    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 50, dtype=torch.float64, generator=g)
    i = torch.randint(0, 50, (80,), generator=g)
    j = torch.randint(0, 3, (5,), generator=g)
    for src, dim, idx in ((x, 1, i), (x, 0, j), (x[:, ::2], 1, i % 25), (x.to(torch.int64), 1, i), (x > 0, 1, i)):
        got, want = take(src, dim, idx), src.index_select(dim, idx)
        assert got.dtype == want.dtype and got.shape == want.shape and torch.equal(got, want)
    y = x.clone().requires_grad_(True)  # tracked by autograd: torch's own gather
    assert take(y, 1, i).grad_fn is not None
