"""Rendered references: the CAD model rendered at a fixed, documented viewpoint
(:data:`RENDER_ELEVATION_DEG`, :data:`RENDER_AZIMUTH_DEG`) at the distance where it has about the
size of the queries (:func:`rendered_distance_mm`), with the project renderer."""

from __future__ import annotations

import json
import math
from typing import Iterable

import numpy as np
import torch

from bop_oneviewall.geometry import look_at
from bop_oneviewall.render import render_mesh

from ..formats.dataset import BopDataset
from .frames import ReferenceFrame, _check_frame

#: default viewpoint of a rendered reference: camera 40 deg above the object's x-y plane (the
#: object frame's +z is "up" for BOP/LINEMOD models), azimuth 0 (camera on the +x side),
#: image-up = object +z. 40 deg elevation lies inside the upright-pruned view set (z >= 0.35).
RENDER_ELEVATION_DEG = 40.0
RENDER_AZIMUTH_DEG = 0.0


def look_at_pose(
    center_obj_mm: np.ndarray, elevation_deg: float, azimuth_deg: float, distance_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Model-to-camera pose (R (3,3), t (3,) mm) of a camera at ``distance_mm`` from
    ``center_obj_mm`` (object frame), direction (cos el cos az, cos el sin az, sin el), looking at the
    centre, with the object +z axis pointing up in the image (camera -y)."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    center = np.asarray(center_obj_mm, np.float64)
    cam = center + distance_mm * direction
    # camera-to-object rotation (columns = camera x, y, z axes), up = object +z (looking straight
    # down: object +y), bop_oneviewall.geometry.look_at in float64
    C = look_at(torch.from_numpy(cam[None]), torch.from_numpy(center[None]))[0].numpy()
    R = C.T  # rows = camera axes in the object frame
    t = -R @ cam
    return R, t


def rendered_frame(
    model,
    obj_id: int,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    distance_mm: float,
    elevation_deg: float = RENDER_ELEVATION_DEG,
    azimuth_deg: float = RENDER_AZIMUTH_DEG,
    device=None,
) -> ReferenceFrame:
    """Render ``model`` (dataset.ObjectModel, mm) with the project renderer at the default
    viewpoint: looking at the centre of the model's bounding box from ``distance_mm``, elevation and
    azimuth as in :func:`look_at_pose`, image width x height with intrinsics ``K`` (the query
    camera's, so a reference at the query's typical distance has the query's size, which
    :func:`rendered_distance_mm` estimates). Pixel convention 0.0 (u = x, OpenCV), as the method's
    back-projection. Colour: vertex colours, else texture, else mid-grey."""
    v = np.asarray(model.vertices, np.float32)
    center = 0.5 * (v.min(0) + v.max(0))
    R, t = look_at_pose(center, elevation_deg, azimuth_deg, distance_mm)
    kw = {}
    if model.colors is not None:
        kw["vertex_colors"] = np.asarray(model.colors, np.float32)
    elif model.uv is not None and model.texture is not None:
        kw["uv"], kw["texture"] = model.uv, model.texture
    else:
        kw["vertex_colors"] = np.full((len(v), 3), 0.5, np.float32)
    out = render_mesh(
        v,
        np.asarray(model.faces),
        np.asarray(K, np.float32),
        R[None].astype(np.float32),
        t[None].astype(np.float32),
        int(height),
        int(width),
        pixel_offset=0.0,
        **kw,
        **({"device": device} if device is not None else {}),
    )
    depth = _np(out.depth)[0].astype(np.float32)
    mask = _np(out.mask)[0].astype(bool)
    rgb_f = _np(out.rgb)[0] if out.rgb is not None else np.full(depth.shape + (3,), 0.5, np.float32)
    rgb = np.clip(np.round(rgb_f * 255.0), 0, 255).astype(np.uint8)
    frame = ReferenceFrame(
        int(obj_id),
        rgb,
        depth,
        mask,
        np.asarray(K, np.float64),
        R,
        t,
        source=f"rendered:obj{int(obj_id)} el={elevation_deg} az={azimuth_deg} d={distance_mm:.0f}mm",
        info={"elevation_deg": elevation_deg, "azimuth_deg": azimuth_deg, "distance_mm": float(distance_mm)},
    )
    return _check_frame(frame, f"rendered reference of object {obj_id}")


def rendered_distance_mm(
    diameter_mm: float, fx: float, bbox_sizes_px: Iterable[float] = (), default_mm: float | None = None
) -> float:
    """Distance at which the rendered reference has about the size of the queries: with the median
    query bounding-box diagonal s (px) of the object's detections, d = fx * diameter / s (the
    diameter spans about the box diagonal), clamped to [2, 30] diameters. Without boxes:
    ``default_mm`` if given, else 7 diameters."""
    sizes = np.asarray([s for s in bbox_sizes_px if s > 0], np.float64)
    if sizes.size == 0:
        return float(default_mm) if default_mm else 7.0 * float(diameter_mm)
    d = fx * float(diameter_mm) / float(np.median(sizes))
    return float(np.clip(d, 2.0 * diameter_mm, 30.0 * diameter_mm))


def _np(x):
    if x is None:
        return None
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _dataset_K(ds: BopDataset) -> np.ndarray:
    """The dataset camera's K (camera.json; fallback: the first image's K of the split)."""
    path = ds.root / "camera.json"
    if path.is_file():
        d = json.loads(path.read_text())
        if all(k in d for k in ("fx", "fy", "cx", "cy")):
            return np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], np.float64)
    scene = ds.scene(ds.scene_ids[0])
    return scene.K(scene.im_ids[0])
