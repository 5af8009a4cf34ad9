"""Synthetic box-union objects rendered with bop_oneviewall.render (OpenCV pixel convention) for
the method's tests: a reference view and query views with known poses, no files needed."""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from bop_oneviewall.geometry import look_at

K_SYN = np.array([[600.0, 0, 79.5], [0, 600.0, 79.5], [0, 0, 1]])
SIZE = 160


def boxes_mesh(boxes):
    """Union (as one mesh; the z-buffer resolves overlaps) of axis-aligned boxes given as
    (x0, x1, y0, y1, z0, z1) mm, with vertex colours varying over the object."""
    meshes = []
    for x0, x1, y0, y1, z0, z1 in boxes:
        m = trimesh.creation.box(extents=(x1 - x0, y1 - y0, z1 - z0))
        m.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
        m = m.subdivide().subdivide().subdivide()
        meshes.append(m)
    m = trimesh.util.concatenate(meshes)
    v = np.asarray(m.vertices)
    c = 0.5 + 0.5 * np.stack([np.sin(v[:, 0] / 9.0), np.cos(v[:, 1] / 13.0), np.sin((v[:, 2] + v[:, 0]) / 17.0)], 1)
    return v.astype(np.float32), np.asarray(m.faces), c.astype(np.float32)


#: symmetric only about the plane x = 0 (a base with a tower at the back and a step at the front)
SYMMETRIC_X = [(-45, 45, -30, 30, -20, 20), (-12, 12, 5, 30, 20, 65), (-30, 30, -30, -12, 20, 32)]
#: no mirror symmetry about x = 0, y = 0 or z = 0: a tripod of three unequal arms from the
#: origin corner (its frame's planes cut through nothing but the corner)
ASYMMETRIC = [(0, 90, 0, 20, 0, 20), (0, 20, 0, 60, 0, 20), (0, 20, 0, 20, 0, 45)]
#: the same tripod centred on its bounding box: asymmetric too, but each arm spans its axis
TRIPOD_CENTRED = [(-45, 45, -30, -10, -22.5, -2.5), (-45, -25, -30, 30, -22.5, -2.5), (-45, -25, -30, -10, -22.5, 22.5)]


def view_pose(direction, distance=450.0, inplane_deg=0.0):
    """Object-to-camera pose (R (3,3), t (3,) mm) of a camera at ``direction`` (object frame)
    looking at the origin from ``distance`` mm, rotated in-plane by ``inplane_deg``."""
    d = torch.tensor(direction, dtype=torch.float64)
    d = d / d.norm()
    C = look_at(d[None] * distance)[0]
    a = math.radians(inplane_deg)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
    C = C @ Rz
    R = C.T
    t = -(R @ (d * distance))
    return R.numpy(), t.numpy()


def render_view(boxes, R, t, K=K_SYN, size=SIZE):
    """(rgb (H,W,3) uint8, depth_mm (H,W) float32, mask (H,W) bool) of the object at pose (R, t)."""
    from bop_oneviewall.render import render_mesh

    v, f, c = boxes_mesh(boxes)
    out = render_mesh(v, f, K, np.asarray(R)[None], np.asarray(t)[None], size, size, vertex_colors=c, pixel_offset=0.0)
    depth = out.depth[0].float().numpy()
    mask = out.mask[0].numpy()
    rgb = (out.rgb[0].clamp(0, 1).numpy() * 255).round().astype(np.uint8)
    return rgb, depth.astype(np.float32), mask


#: the query camera of the method's tests (QUERY_SIZE x QUERY_SIZE px)
K_QUERY = np.array([[600.0, 0, 99.5], [0, 600.0, 99.5], [0, 0, 1]])
QUERY_SIZE = 200


def symmetric_reference():
    """The Reference of SYMMETRIC_X seen from direction (0.5, -1, 0.8) at 450 mm with K_SYN (the
    reference view the pipeline, refiner, scorer and config tests share; conftest caches it)."""
    from bop_oneviewall.reference import Reference

    Rr, tr = view_pose([0.5, -1.0, 0.8])
    return Reference.from_rgbd(*render_view(SYMMETRIC_X, Rr, tr), K_SYN, Rr, tr)


def symmetric_query(direction, distance, inplane_deg, shift_mm=(0.0, 0.0, 0.0)):
    """((rgb, depth_mm, mask), R, t mm) of SYMMETRIC_X rendered with K_QUERY at the view pose of
    ``direction`` / ``distance`` / ``inplane_deg``, translated by ``shift_mm``."""
    R, t = view_pose(direction, distance=distance, inplane_deg=inplane_deg)
    t = t + np.asarray(shift_mm, dtype=np.float64)
    return render_view(SYMMETRIC_X, R, t, K=K_QUERY, size=QUERY_SIZE), R, t
