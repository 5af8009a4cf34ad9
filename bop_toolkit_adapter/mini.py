"""Deterministic mini BOP dataset ("mini"): the project's test data on a fresh machine.

``bop-oneviewall make-mini --out DIR --seed 0`` (or ``make_mini(DIR, seed=0)``) writes::

    DIR/mini/                         a complete BOP dataset root, dataset name "mini"
        camera.json  dataset_params.json  test_targets_bop19.json
        models/ models_eval/          obj_00000{1..4}.ply (mm, vertex colours, normals) + models_info.json
        test/000001/                  8 test images of one static scene (evaluated)
        train/000001/                 4 images where every object is well visible (reference frames
                                      for the run's automatic reference choice; never evaluated)
            scene_camera.json scene_gt.json scene_gt_info.json rgb/ depth/ mask/ mask_visib/
    DIR/detections/sim-cnos_mini-test.json   simulated CNOS detections (uncompressed RLE)

Objects (model frame centred on the bounding-box centre, mm):
    1 truncated cone (r 40 -> 25, h 100), continuous symmetry about z (axis [0,0,1], offset 0);
      colours depend on the height only, so the symmetry also holds for the colour.
    2 box 120 x 70 x 35 with a 60 x 30 x 15 ridge on top: discrete symmetry Rz(180 deg) only;
      colours invariant under (x, y) -> (-x, -y), not under the box's other flips.
    3 L-shaped union of two boxes (140 x 40 x 40 and 40 x 80 x 40): no symmetry.
    4 capsule (r 25, length 130) with a 50 x 30 x 30 box on one side, off-centre: no symmetry.

Scenes: the objects rest on a support plane (world z = 0, analytic: intersected per pixel) at
random yaw and position; test cameras 500-800 mm away (elevation 30-60 deg); train cameras
550-700 mm away (elevation 35-55 deg, like the test views) on objects set apart, chosen so that
no object hides another (projected convex hulls apart). Images 320 x 240. Rendering uses
:func:`bop_oneviewall.render.render_mesh` with ``pixel_offset=0.5`` (the BOP toolkit's convention:
pixel (x, y) samples the image point (x + 0.5, y + 0.5)); masks and depth follow it.
Depth = noise-free z-buffer + a Kinect-like sensor model: axial noise sigma_z = 1.425e-3 z^2 (m),
rounded to 1 mm, pixels at depth discontinuities (a jump > 20 mm to a 4-neighbour that involves an
object) dropped with probability 0.5, 1 % of the pixels dropped at random, nothing beyond 4 m.
RGB = vertex colours x Lambertian shading (flat, face normals) + Gaussian noise (sigma 2.5 / 255).
mask_visib = the instance's pixels that are front-most among the objects (the plane never hides an
object); visib_fract = px_count_visib / px_count_all; bboxes as the toolkit's calc_gt_info
([x, y, x_max - x_min, y_max - y_min]); no object is cut by the image border, so bbox_obj is the
full projection. Targets: instances with visib_fract >= 0.1.

Everything is a function of ``seed``: the same seed gives byte-identical files (the generation
runs on the CPU). The folder is written under a temporary name and renamed when complete, so a
partly written dataset never looks complete.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import BopInputError

__all__ = ["MiniObject", "MiniSplit", "make_objects", "make_mini", "add_parser", "main",
           "IM_WIDTH", "IM_HEIGHT", "MINI_K", "DATASET_NAME", "DETECTIONS_NAME", "GENERATOR_VERSION"]

DATASET_NAME = "mini"
# bumped whenever the generated files change for a given seed (dataset_params.json "generator_version");
# a recorded accuracy baseline on the mini-split holds for one version
GENERATOR_VERSION = 1
DETECTIONS_NAME = "sim-cnos_mini-test.json"
IM_WIDTH, IM_HEIGHT = 320, 240
# LM-O's Kinect intrinsics at half resolution (a realistic 320 x 240 camera)
MINI_K = np.array([[286.2057, 0.0, 162.63055], [0.0, 286.785215, 121.020495], [0.0, 0.0, 1.0]])
N_TEST_IMAGES = 8
N_TRAIN_IMAGES = 4
PLANE_HALF_SIZE_MM = 1500.0
MAX_DEPTH_MM = 4000.0
DISCONTINUITY_MM = 20.0
VISIB_TARGET_MIN = 0.1


# ---------------------------------------------------------------------------------------------
# Objects
# ---------------------------------------------------------------------------------------------


@dataclass
class MiniObject:
    """A generated object model, model frame in mm.

    vertices (V,3) float64 mm, faces (F,3) int64, colors (V,3) uint8, normals (V,3) unit;
    symmetries in BOP models_info format; ``rest_down`` = model-frame directions that may point
    down (towards the plane) when the object rests on it.
    """

    obj_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    symmetries_discrete: list = field(default_factory=list)  # each 4x4 row-major, flattened (16,)
    symmetries_continuous: list = field(default_factory=list)  # [{"axis": [3], "offset": [3] mm}]
    rest_down: tuple = ((0.0, 0.0, -1.0),)

    @property
    def diameter(self) -> float:
        """Largest distance between two vertices, mm."""
        from scipy.spatial import ConvexHull
        from scipy.spatial.distance import pdist

        hull = self.vertices[ConvexHull(self.vertices).vertices]
        return float(pdist(hull).max())


def _concat(parts):
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(np.asarray(v, np.float64))
        faces.append(np.asarray(f, np.int64) + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _box(extents, center=(0.0, 0.0, 0.0)):
    import trimesh

    m = trimesh.creation.box(extents=extents)
    return np.asarray(m.vertices) + np.asarray(center, float), np.asarray(m.faces)


def _frustum(r_bottom, r_top, height, sections=48, rings=12):
    """Closed truncated cone along z, z in [-h/2, h/2], outward-facing triangles."""
    ang = 2 * np.pi * np.arange(sections) / sections
    zs = np.linspace(-height / 2, height / 2, rings + 1)
    rs = np.linspace(r_bottom, r_top, rings + 1)
    side = np.stack([np.repeat(rs, sections) * np.tile(np.cos(ang), rings + 1),
                     np.repeat(rs, sections) * np.tile(np.sin(ang), rings + 1),
                     np.repeat(zs, sections)], 1)
    # caps: concentric rings towards the centre so the colour has vertices to vary on
    cap_rings = 4
    caps, cap_idx = [], []
    base = len(side)
    for z, r, sign in ((zs[0], rs[0], -1), (zs[-1], rs[-1], 1)):
        idx = []
        for k in range(1, cap_rings):
            rr = r * (1 - k / cap_rings)
            caps.append(np.stack([rr * np.cos(ang), rr * np.sin(ang), np.full(sections, z)], 1))
            idx.append(base + np.arange(sections))
            base += sections
        caps.append(np.array([[0.0, 0.0, z]]))
        idx.append(np.array([base]))
        base += 1
        cap_idx.append((idx, sign))
    verts = np.concatenate([side] + caps)
    j = np.arange(sections)
    jn = (j + 1) % sections
    faces = []
    for i in range(rings):  # side quads
        a, b = i * sections + j, i * sections + jn
        c, d = (i + 1) * sections + jn, (i + 1) * sections + j
        faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    for (idx, sign), outer in zip(cap_idx, (np.arange(sections), rings * sections + np.arange(sections))):
        ring_list = [outer] + idx[:-1]
        for r0, r1 in zip(ring_list[:-1], ring_list[1:]):
            tri1 = np.stack([r0[j], r1[j], r0[jn]], 1)
            tri2 = np.stack([r0[jn], r1[j], r1[jn]], 1)
            faces += [tri1, tri2]
        centre = idx[-1][0]
        last = ring_list[-1]
        faces.append(np.stack([last[j], np.full(sections, centre), last[jn]], 1))
    faces = np.concatenate(faces)
    # orient outwards: flip faces whose normal points towards the axis / inside
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(1)
    outward = c.copy()
    is_cap = np.abs(np.abs(c[:, 2]) - height / 2) < 1e-9
    outward[~is_cap, 2] = 0.0
    outward[is_cap] = [0.0, 0.0, 1.0] * np.sign(c[is_cap, 2:3])
    flip = (n * outward).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces


def _capsule(radius, length):
    import trimesh

    m = trimesh.creation.capsule(height=length - 2 * radius, radius=radius, count=[24, 24])
    v = np.asarray(m.vertices, float)
    v -= (v.max(0) + v.min(0)) / 2
    return v, np.asarray(m.faces)


def _finish(obj_id, name, v, f, color_fn, max_edge=8.0, **kw) -> MiniObject:
    import trimesh

    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge)
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    v = v - (v.max(0) + v.min(0)) / 2  # centre the model on its bounding box (BOP convention)
    lo, hi = v.min(0), v.max(0)
    u = (v - lo) / (hi - lo)  # normalised coordinates in [0, 1]
    col = np.clip(color_fn(v, u), 0.0, 1.0)
    colors = np.round(col * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(v, f, process=False)
    normals = np.asarray(mesh.vertex_normals, np.float64)
    return MiniObject(obj_id, name, v, f, colors, normals, **kw)


def _rz(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def make_objects() -> list[MiniObject]:
    """The four mini-split objects (independent of the seed)."""
    objs = []

    # 1: truncated cone, continuous symmetry about z; colour depends on z (and the radius on the caps)
    def cone_color(v, u):
        tz = u[:, 2]
        r = np.hypot(v[:, 0], v[:, 1]) / 40.0
        cap = np.abs(np.abs(v[:, 2]) - 50.0) < 1e-6
        base = np.stack([0.85 - 0.6 * tz, 0.25 + 0.5 * (0.5 + 0.5 * np.cos(6 * np.pi * tz)), 0.2 + 0.7 * tz], 1)
        capc = np.stack([0.95 - 0.5 * r, 0.9 - 0.3 * r, 0.3 + 0.2 * r], 1)
        return np.where(cap[:, None], capc, base)

    v, f = _frustum(40.0, 25.0, 100.0)
    objs.append(_finish(1, "cone", v, f, cone_color, max_edge=10.0,
                        symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                        rest_down=((0.0, 0.0, -1.0), (0.0, 0.0, 1.0))))

    # 2: box with a ridge, symmetric under Rz(180) only; colour invariant under (x,y) -> (-x,-y)
    def box_color(v, u):
        xy = v[:, 0] * v[:, 1] / (60.0 * 35.0)
        return np.stack([0.5 + 0.4 * np.tanh(3 * xy), 0.2 + 0.6 * u[:, 2],
                         0.45 + 0.35 * np.cos(4 * np.pi * v[:, 0] / 120.0)], 1)

    v, f = _concat([_box([120, 70, 35], [0, 0, -7.5]), _box([60, 30, 15], [0, 0, 17.5])])
    rz = np.eye(4)
    rz[:3, :3] = np.round(_rz(180.0)) + 0.0  # + 0.0: no negative zeros in the file
    objs.append(_finish(2, "ridge-box", v, f, box_color,
                        symmetries_discrete=[rz.reshape(-1).tolist()],
                        rest_down=((0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))))

    # 3: L-shape, asymmetric; colour = position
    def l_color(v, u):
        return np.stack([0.15 + 0.75 * u[:, 0], 0.15 + 0.75 * u[:, 1], 0.2 + 0.6 * u[:, 2]], 1)

    v, f = _concat([_box([140, 40, 40], [70, 20, 0]), _box([40, 80, 40], [20, 80, 0])])
    objs.append(_finish(3, "l-shape", v, f, l_color, rest_down=((0.0, 0.0, -1.0), (0.0, 0.0, 1.0))))

    # 4: capsule with a box on its side, off-centre in z; colour = angle around the axis + height
    def caps_color(v, u):
        ang = np.arctan2(v[:, 1], v[:, 0] + 12.5)
        return np.stack([0.5 + 0.4 * np.cos(ang), 0.5 + 0.4 * np.sin(ang), 0.15 + 0.7 * u[:, 2]], 1)

    v, f = _concat([_capsule(25.0, 130.0), _box([50, 30, 30], [45, 0, 25])])
    objs.append(_finish(4, "capsule-box", v, f, caps_color, rest_down=((-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))))
    return objs


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------


def _align(a, b):
    """Rotation taking unit vector a to unit vector b (3x3)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: 180 deg about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _look_at(center_mm, target_mm, roll_deg=0.0):
    """World-to-camera (R (3,3), t (3,) mm) of an OpenCV camera (x right, y down, z forward) at
    ``center_mm`` looking at ``target_mm`` with world +z up, rolled about its axis."""
    z = np.asarray(target_mm, float) - np.asarray(center_mm, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    R = _rz(roll_deg) @ R  # roll about the optical axis
    return R, -R @ np.asarray(center_mm, float)


def _project(P, K):
    uv = P @ K.T
    return uv[:, :2] / uv[:, 2:3]


@dataclass
class _Placement:
    obj: MiniObject
    R_m2w: np.ndarray
    t_m2w: np.ndarray  # mm


def _rest_pose(obj, rng, xy, down_choice=None):
    downs = obj.rest_down
    d = downs[int(rng.integers(len(downs)))] if down_choice is None else downs[down_choice]
    R = _rz(float(rng.uniform(0, 360))) @ _align(d, [0.0, 0.0, -1.0])
    pts = obj.vertices @ R.T
    t = np.array([xy[0], xy[1], -pts[:, 2].min()])
    return R, t


def _footprint(obj, R, t, cell_mm, half_mm):
    """Occupancy grid of the object's convex XY footprint (2-D bool), world frame."""
    import cv2
    from scipy.spatial import ConvexHull

    xy = (obj.vertices @ R.T + t)[:, :2]
    hull = xy[ConvexHull(xy).vertices]
    n = int(round(2 * half_mm / cell_mm))
    grid = np.zeros((n, n), np.uint8)
    pix = np.round((hull + half_mm) / cell_mm).astype(np.int32)
    cv2.fillConvexPoly(grid, pix, 1)
    return grid.astype(bool)


def _place_objects(objects, rng, radius_mm, gap_mm, fixed_xy=None, down_first=False):
    """Random non-intersecting resting poses on the plane (rejection sampling, seeded)."""
    import cv2

    cell, half = 2.0, 600.0
    occupied = np.zeros((int(2 * half / cell),) * 2, bool)
    kernel = np.ones((2 * int(math.ceil(gap_mm / cell)) + 1,) * 2, np.uint8)
    out = []
    for i, obj in enumerate(objects):
        for attempt in range(2000):
            if fixed_xy is not None:
                xy = np.asarray(fixed_xy[i], float)
            else:  # the disc grows when the objects already placed leave no room
                r = radius_mm * (1 + attempt / 200) * math.sqrt(float(rng.uniform()))
                a = float(rng.uniform(0, 2 * math.pi))
                xy = np.array([r * math.cos(a), r * math.sin(a)])
            R, t = _rest_pose(obj, rng, xy, 0 if down_first else None)
            fp = _footprint(obj, R, t, cell, half)
            grown = cv2.dilate(fp.astype(np.uint8), kernel).astype(bool)
            if not (grown & occupied).any():
                occupied |= fp
                out.append(_Placement(obj, R, t))
                break
        else:
            raise RuntimeError("make-mini: could not place the objects without overlap")
    return out


def _sample_cameras(placements, rng, n, elev_deg, dist_mm, margin_px, K, W, H, separate=False):
    """n world-to-camera poses around the objects, every object fully inside the image; with
    ``separate`` the objects' projected convex hulls are also 3 px apart (so no object hides another)."""
    import cv2
    from scipy.spatial import ConvexHull

    pts_w = [p.obj.vertices @ p.R_m2w.T + p.t_m2w for p in placements]
    centre = np.mean([p.t_m2w for p in placements], 0)
    az0 = float(rng.uniform(0, 360))
    cams = []
    for i in range(n):
        for _ in range(1000):
            az = math.radians(az0 + i * 360.0 / n + float(rng.uniform(-15, 15)))
            el = math.radians(float(rng.uniform(*elev_deg)))
            d = float(rng.uniform(*dist_mm))
            target = centre + np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 25.0])
            C = target + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
            R, t = _look_at(C, target, float(rng.uniform(-8, 8)))
            ok = True
            taken = np.zeros((H, W), np.uint8)
            for P in pts_w:
                Pc = P @ R.T + t
                if (Pc[:, 2] < 100).any():
                    ok = False
                    break
                uv = _project(Pc, K)
                if (uv.min(0) < margin_px).any() or uv[:, 0].max() > W - margin_px or uv[:, 1].max() > H - margin_px:
                    ok = False
                    break
                if separate:
                    hull = np.round(uv[ConvexHull(uv).vertices]).astype(np.int32)
                    m = np.zeros((H, W), np.uint8)
                    cv2.fillConvexPoly(m, hull, 1)
                    m = cv2.dilate(m, np.ones((7, 7), np.uint8))
                    if (m & taken).any():
                        ok = False
                        break
                    taken |= m
            if ok:
                cams.append((R, t))
                break
        else:
            raise RuntimeError("make-mini: could not find a camera that sees all objects")
    return cams


# ---------------------------------------------------------------------------------------------
# Rendering and the sensor model
# ---------------------------------------------------------------------------------------------


def _plane_render(R_w2c, t_w2c, K, H, W, offset=0.5):
    """Analytic support plane (world z = 0, |x|, |y| <= PLANE_HALF_SIZE_MM): (H,W) z mm (0 = none)
    and (H,W,3) albedo in [0, 1] (a low-contrast 40 mm checker with a soft stripe)."""
    n_c = R_w2c[:, 2]
    d = float(n_c @ t_w2c)
    xs, ys = np.meshgrid(np.arange(W) + offset, np.arange(H) + offset)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # (H,W,3), z = 1
    denom = rays @ n_c
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.abs(denom) > 1e-12, d / denom, 0.0)
    z = np.where(z > 0, z, 0.0)
    Pw = (rays * z[..., None] - t_w2c) @ R_w2c  # R^T (P_c - t)
    inside = (np.abs(Pw[..., 0]) <= PLANE_HALF_SIZE_MM) & (np.abs(Pw[..., 1]) <= PLANE_HALF_SIZE_MM) & (z > 0)
    z = np.where(inside, z, 0.0)
    check = ((np.floor(Pw[..., 0] / 40.0) + np.floor(Pw[..., 1] / 40.0)) % 2).astype(np.float64)
    stripe = 0.5 + 0.5 * np.sin(Pw[..., 0] / 23.0 + 0.4 * np.sin(Pw[..., 1] / 57.0))
    g = 0.5 + 0.06 * check + 0.04 * stripe
    albedo = np.stack([g * 1.05, g, g * 0.88], -1)
    return z, np.clip(albedo, 0, 1) * inside[..., None]


@dataclass
class _ImageGT:
    rgb: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) uint16 mm
    masks: list  # per instance (H,W) bool
    masks_visib: list
    info: list  # scene_gt_info entries
    gts: list  # scene_gt entries
    cam: dict  # scene_camera entry


def _render_scene(placements, cams, K, W, H, rng_seed, light_w=(0.35, -0.45, 0.82)):
    """Render all images of one scene; one render_mesh call per object for all cameras."""
    import torch

    from bop_oneviewall.render import render_mesh

    B = len(cams)
    Rw = np.stack([c[0] for c in cams])
    tw = np.stack([c[1] for c in cams])
    depths, albedos, normals, masks = [], [], [], []
    poses = []
    for p in placements:
        R = Rw @ p.R_m2w  # (B,3,3) model-to-camera
        t = np.einsum("bij,j->bi", Rw, p.t_m2w) + tw
        poses.append((R, t))
        out = render_mesh(torch.as_tensor(p.obj.vertices), torch.as_tensor(p.obj.faces), torch.as_tensor(K),
                          torch.as_tensor(R), torch.as_tensor(t), H, W, vertex_colors=torch.as_tensor(p.obj.colors),
                          pixel_offset=0.5, device="cpu", dtype=torch.float64, return_face_id=True)
        depth = out.depth.numpy()
        fid = out.face_id.numpy()
        # flat shading: the visible face's normal in the camera frame
        tri = p.obj.vertices[p.obj.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True) + 1e-12
        n_cam = np.einsum("bij,fj->bfi", R, fn)  # (B,F,3)
        nb = np.zeros((B, H, W, 3))
        valid = fid >= 0
        bidx = np.nonzero(valid)[0]
        nb[valid] = n_cam[bidx, fid[valid]]
        depths.append(depth)
        albedos.append(out.rgb.numpy())
        normals.append(nb)
        masks.append(depth > 0)
    images = []
    light_w = np.asarray(light_w, float) / np.linalg.norm(light_w)
    n_obj = len(placements)
    for b in range(B):
        Rb, tb = cams[b]
        zp, albp = _plane_render(Rb, tb, K, H, W)
        zo = np.stack([d[b] for d in depths])  # (n_obj,H,W)
        zo_inf = np.where(zo > 0, zo, np.inf)
        front = np.argmin(zo_inf, 0)
        any_obj = np.isfinite(zo_inf).any(0)
        label = np.where(any_obj, front, np.where(zp > 0, n_obj, -1))  # object index, n_obj = plane, -1 = none
        z = np.where(any_obj, np.take_along_axis(zo, front[None], 0)[0], zp)
        # albedo and normal of the front surface
        alb = np.where((label == n_obj)[..., None], albp, 0.0)
        nrm = np.zeros((H, W, 3))
        nrm[label == n_obj] = Rb[:, 2]
        for i in range(n_obj):
            sel = label == i
            alb[sel] = albedos[i][b][sel]
            nrm[sel] = normals[i][b][sel]
        # face the camera (two-sided), Lambert with a world light + ambient
        xs, ys = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        view = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
        flip = (nrm * view).sum(-1) > 0
        nrm[flip] *= -1
        lc = Rb @ light_w
        shade = 0.4 + 0.6 * np.clip(nrm @ lc, 0.0, 1.0)
        rng = np.random.default_rng(rng_seed + [b])
        rgb = alb * shade[..., None] * 255.0
        rgb[label < 0] = 28.0
        rgb = rgb + rng.normal(0.0, 2.5, rgb.shape)
        rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        # depth sensor model
        sigma = 1.425e-6 * z ** 2  # mm (1.425e-3 z^2 with z in m)
        zn = np.round(z + rng.normal(0.0, 1.0, z.shape) * sigma)
        zn[z <= 0] = 0
        zf = np.where(z > 0, z, 1e4)
        is_obj = label >= 0
        is_obj &= label < n_obj
        edge = np.zeros((H, W), bool)
        for axis in (0, 1):
            jump = np.abs(np.diff(zf, axis=axis)) > DISCONTINUITY_MM
            involves = np.logical_or(np.take(is_obj, range(0, zf.shape[axis] - 1), axis),
                                     np.take(is_obj, range(1, zf.shape[axis]), axis))
            e = jump & involves
            if axis == 0:
                edge[:-1] |= e
                edge[1:] |= e
            else:
                edge[:, :-1] |= e
                edge[:, 1:] |= e
        drop = (edge & (rng.uniform(size=(H, W)) < 0.5)) | (rng.uniform(size=(H, W)) < 0.01)
        zn[drop] = 0
        zn[zn > MAX_DEPTH_MM] = 0
        depth_u16 = np.clip(zn, 0, 65535).astype(np.uint16)
        masks_b, visib_b, info, gts = [], [], [], []
        for i, p in enumerate(placements):
            m = masks[i][b]
            mv = m & (label == i)
            masks_b.append(m)
            visib_b.append(mv)
            n_all = int(m.sum())
            n_vis = int(mv.sum())
            info.append({
                "bbox_obj": _calc_bbox(m),
                "bbox_visib": _calc_bbox(mv),
                "px_count_all": n_all,
                "px_count_valid": int((m & (depth_u16 > 0)).sum()),
                "px_count_visib": n_vis,
                "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
            })
            R, t = poses[i][0][b], poses[i][1][b]
            gts.append({"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": p.obj.obj_id})
        cam = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0,
               "cam_R_w2c": Rb.reshape(-1).tolist(), "cam_t_w2c": tb.tolist()}
        images.append(_ImageGT(rgb, depth_u16, masks_b, visib_b, info, gts, cam))
    return images


def _calc_bbox(mask):
    """[x, y, x_max - x_min, y_max - y_min] (the toolkit's calc_2d_bbox), [-1]*4 when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


# ---------------------------------------------------------------------------------------------
# Simulated detections
# ---------------------------------------------------------------------------------------------


def _simulate_detections(images, scene_id, obj_ids, rng):
    """CNOS-like detections from the visible masks (see make_mini's docstring)."""
    import cv2

    from .detections import Detection

    dets = []
    k3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    for im_id, img in enumerate(images):
        t_img = round(float(rng.uniform(0.15, 0.45)), 6)
        H, W = img.depth.shape
        for gt, info, mv in zip(img.gts, img.info, img.masks_visib):
            v = info["visib_fract"]
            u_miss, k, blob, u_score = rng.uniform(), int(rng.integers(-1, 2)), rng.uniform(), rng.uniform()
            if v < 0.05 or (v < 0.3 and u_miss < 0.15):
                continue
            m = mv.astype(np.uint8)
            if k > 0:
                m = cv2.dilate(m, k3, iterations=k)
            elif k < 0:
                m = cv2.erode(m, k3, iterations=-k)
            if blob < 0.15:  # a small blob error at the boundary
                ys, xs = np.nonzero(m)
                if len(xs):
                    j = int(rng.integers(len(xs)))
                    r = int(rng.integers(2, 5))
                    cv2.circle(m, (int(xs[j]), int(ys[j])), r, int(rng.integers(0, 2)), -1)
            m = m.astype(bool)
            if m.sum() < 10:
                continue
            lo, hi = (0.5, 1.0) if v > 0.5 else ((0.35, 0.8) if v > 0.3 else (0.2, 0.6))
            score = round(lo + (hi - lo) * float(u_score), 6)
            dets.append(Detection.from_mask(scene_id, im_id, gt["obj_id"], score, m, t_img))
        if im_id % 2 == 0:  # one false positive in every other image
            score = round(float(rng.uniform(0.1, 0.45)), 6)
            if im_id % 4 == 0:  # a real instance's mask with a wrong category
                i = int(rng.integers(len(img.gts)))
                wrong = [o for o in obj_ids if o != img.gts[i]["obj_id"]]
                obj = int(wrong[int(rng.integers(len(wrong)))])
                m = img.masks_visib[i]
            else:  # an elliptic blob somewhere on the plane
                obj = int(obj_ids[int(rng.integers(len(obj_ids)))])
                m = np.zeros((H, W), np.uint8)
                c = (int(rng.integers(40, W - 40)), int(rng.integers(40, H - 40)))
                axes = (int(rng.integers(8, 25)), int(rng.integers(8, 25)))
                cv2.ellipse(m, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
                m = m.astype(bool)
            if m.sum() >= 10:
                dets.append(Detection.from_mask(scene_id, im_id, obj, score, m, t_img))
    return dets


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _write_json(path: Path, data):
    """JSON in the BOP files' layout: one line per top-level entry (a dict key or a list item)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, dict) and data:
        text = "{\n" + ",\n".join(f"  {json.dumps(str(k))}: {json.dumps(v)}" for k, v in data.items()) + "\n}\n"
    elif isinstance(data, list) and data:
        text = "[\n" + ",\n".join(f"  {json.dumps(v)}" for v in data) + "\n]\n"
    else:
        text = json.dumps(data) + "\n"
    with open(path, "w") as f:
        f.write(text)


def write_ply(path: Path, obj: MiniObject) -> None:
    """Binary little-endian PLY (x y z nx ny nz float32, red green blue uchar; faces uchar/int),
    the layout of the BOP models. Units: mm."""
    V, F = len(obj.vertices), len(obj.faces)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment bop_oneviewall make-mini object {obj.obj_id} ({obj.name}), units mm\n"
        f"element vertex {V}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {F}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    va = np.empty(V, vdt)
    va["p"], va["n"], va["c"] = obj.vertices, obj.normals, obj.colors
    fdt = np.dtype([("k", "u1"), ("i", "<i4", 3)])
    fa = np.empty(F, fdt)
    fa["k"], fa["i"] = 3, obj.faces
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(va.tobytes())
        f.write(fa.tobytes())


def _models_info(objects):
    info = {}
    for o in objects:
        lo, hi = o.vertices.min(0), o.vertices.max(0)
        d = {"diameter": o.diameter, "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
             "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}
        if o.symmetries_discrete:
            d["symmetries_discrete"] = [list(map(float, s)) for s in o.symmetries_discrete]
        if o.symmetries_continuous:
            d["symmetries_continuous"] = [{"axis": list(map(float, s["axis"])), "offset": list(map(float, s["offset"]))}
                                          for s in o.symmetries_continuous]
        info[str(o.obj_id)] = d
    return info


def _write_png(path: Path, img):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> BGR for OpenCV
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        raise OSError(f"cannot write {path}")


def _write_scene(scene_dir: Path, images):
    cams, gts, infos = {}, {}, {}
    for im_id, img in enumerate(images):
        _write_png(scene_dir / "rgb" / f"{im_id:06d}.png", img.rgb)
        _write_png(scene_dir / "depth" / f"{im_id:06d}.png", img.depth)
        for gt_id, (m, mv) in enumerate(zip(img.masks, img.masks_visib)):
            _write_png(scene_dir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", m.astype(np.uint8) * 255)
            _write_png(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", mv.astype(np.uint8) * 255)
        cams[str(im_id)] = img.cam
        gts[str(im_id)] = img.gts
        infos[str(im_id)] = img.info
    _write_json(scene_dir / "scene_camera.json", cams)
    _write_json(scene_dir / "scene_gt.json", gts)
    _write_json(scene_dir / "scene_gt_info.json", infos)


@dataclass(frozen=True)
class MiniSplit:
    """Where make_mini wrote things: ``bop_path`` (the folder that holds ``mini/``, pass it as
    --bop-path), ``root`` (= bop_path / "mini") and ``detections`` (the simulated CNOS file)."""

    bop_path: Path
    root: Path
    detections: Path
    n_test_images: int
    n_targets: int
    n_detections: int


def make_mini(out_dir, seed: int = 0, *, n_test: int = N_TEST_IMAGES, n_train: int = N_TRAIN_IMAGES) -> MiniSplit:
    """Generate the mini BOP dataset under ``out_dir`` (see the module docstring). Deterministic:
    the same ``seed`` gives byte-identical files. Replaces an existing ``out_dir/mini`` and
    ``out_dir/detections/sim-cnos_mini-test.json`` only once the new ones are complete."""
    import torch

    out_dir = Path(out_dir)
    if n_test < 1 or n_train < 1:
        raise BopInputError("make-mini: n_test and n_train must be >= 1")
    if out_dir.exists() and not out_dir.is_dir():
        raise BopInputError("make-mini: --out must be a folder (it is a file)", out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BopInputError(f"make-mini: cannot create the output folder ({exc.strerror})", out_dir) from None
    if not os.access(out_dir, os.W_OK):
        raise BopInputError("make-mini: output folder is not writable", out_dir)
    K, W, H = MINI_K, IM_WIDTH, IM_HEIGHT
    objects = make_objects()
    obj_ids = [o.obj_id for o in objects]
    scene_id = 1

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic and polite on shared machines
    try:
        rng = np.random.default_rng([int(seed), 0])
        test_pl = _place_objects(objects, rng, radius_mm=80.0, gap_mm=4.0)
        test_cams = _sample_cameras(test_pl, rng, n_test, (30.0, 60.0), (500.0, 800.0), 4, K, W, H)
        test_imgs = _render_scene(test_pl, test_cams, K, W, H, [int(seed), 1])
        rng_t = np.random.default_rng([int(seed), 2])
        ring = [(150.0 * math.cos(a), 150.0 * math.sin(a)) for a in np.arange(len(objects)) * 2 * math.pi / len(objects)]
        train_pl = _place_objects(objects, rng_t, 0.0, 4.0, fixed_xy=ring, down_first=True)
        train_cams = _sample_cameras(train_pl, rng_t, n_train, (35.0, 55.0), (550.0, 700.0), 4, K, W, H, separate=True)
        train_imgs = _render_scene(train_pl, train_cams, K, W, H, [int(seed), 3])
        dets = _simulate_detections(test_imgs, scene_id, obj_ids, np.random.default_rng([int(seed), 4]))
    finally:
        torch.set_num_threads(threads)

    tmp = out_dir / f".make-mini-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    root = tmp / DATASET_NAME
    try:
        _write_json(root / "camera.json", {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": 1.0,
                                           "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": H, "width": W})
        _write_json(root / "dataset_params.json", {
            "obj_ids": obj_ids, "im_size": [W, H], "vsd_delta_mm": 15.0,
            "symmetric_obj_ids": [o.obj_id for o in objects if o.symmetries_discrete or o.symmetries_continuous],
            "seed": int(seed), "generator_version": GENERATOR_VERSION})
        minfo = _models_info(objects)
        for folder in ("models", "models_eval"):
            for o in objects:
                write_ply(root / folder / f"obj_{o.obj_id:06d}.ply", o)
            _write_json(root / folder / "models_info.json", minfo)
        _write_scene(root / "test" / f"{scene_id:06d}", test_imgs)
        _write_scene(root / "train" / f"{scene_id:06d}", train_imgs)
        targets = []
        for im_id, img in enumerate(test_imgs):
            count: dict[int, int] = {}
            for gt, info in zip(img.gts, img.info):
                if info["visib_fract"] >= VISIB_TARGET_MIN:
                    count[gt["obj_id"]] = count.get(gt["obj_id"], 0) + 1
            targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id}
                        for o, c in sorted(count.items())]
        _write_json(root / "test_targets_bop19.json", targets)
        from .detections import write_detections

        det_tmp = tmp / "detections" / DETECTIONS_NAME
        write_detections(det_tmp, dets)
        # publish: the dataset folder by rename (an old one is moved aside first), then the detections
        final_root = out_dir / DATASET_NAME
        old = out_dir / f".make-mini-old-{os.getpid()}"
        if final_root.exists():
            os.replace(final_root, old)
        os.replace(root, final_root)
        (out_dir / "detections").mkdir(exist_ok=True)
        final_det = out_dir / "detections" / DETECTIONS_NAME
        os.replace(det_tmp, final_det)
        if old.exists():
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return MiniSplit(out_dir, final_root, final_det, len(test_imgs), len(targets), len(dets))


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "make-mini",
        help="write the deterministic mini BOP dataset (test data on a fresh machine)",
        description="Write DIR/mini/ (a complete BOP dataset 'mini': 4 coloured objects, one with a continuous "
                    "and one with a discrete symmetry, a test and a train scene with noisy depth, masks, GT info, "
                    "targets) and DIR/detections/sim-cnos_mini-test.json (simulated CNOS detections). "
                    "The same seed gives byte-identical files.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (it will hold mini/ and detections/)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--n-test", type=int, default=N_TEST_IMAGES, help=f"test images (default {N_TEST_IMAGES})")
    p.add_argument("--n-train", type=int, default=N_TRAIN_IMAGES, help=f"train (reference) images (default {N_TRAIN_IMAGES})")
    return p


def main(args) -> int:
    t0 = time.perf_counter()
    res = make_mini(args.out, args.seed, n_test=args.n_test, n_train=args.n_train)
    print(f"wrote {res.root} ({res.n_test_images} test images, {res.n_targets} targets) and {res.detections} "
          f"({res.n_detections} detections) in {time.perf_counter() - t0:.1f} s; use --bop-path {res.bop_path} "
          f"--dataset {DATASET_NAME}", file=sys.stderr)
    return 0
