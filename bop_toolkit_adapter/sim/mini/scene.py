"""Scene placement: resting poses of the objects on the support plane (world z = 0, non-intersecting
footprints, rejection sampling) and camera poses that see every object (optionally with the objects'
projections apart). Everything draws from the caller's seeded generator."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import ConvexHull

from .meshes import MiniObject, _rz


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
    xy = (obj.vertices @ R.T + t)[:, :2]
    hull = xy[ConvexHull(xy).vertices]
    n = int(round(2 * half_mm / cell_mm))
    grid = np.zeros((n, n), np.uint8)
    pix = np.round((hull + half_mm) / cell_mm).astype(np.int32)
    cv2.fillConvexPoly(grid, pix, 1)
    return grid.astype(bool)


def _place_objects(objects, rng, radius_mm, gap_mm, fixed_xy=None, down_first=False):
    """Random non-intersecting resting poses on the plane (rejection sampling, seeded)."""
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
