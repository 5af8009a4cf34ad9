"""Writing the BOP files of the mini-split: JSON in the BOP layout, binary PLY models, models_info,
PNG images and masks, one scene folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .meshes import MiniObject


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
        d = {
            "diameter": o.diameter,
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]),
            "size_y": float(hi[1] - lo[1]),
            "size_z": float(hi[2] - lo[2]),
        }
        if o.symmetries_discrete:
            d["symmetries_discrete"] = [list(map(float, s)) for s in o.symmetries_discrete]
        if o.symmetries_continuous:
            d["symmetries_continuous"] = [
                {"axis": list(map(float, s["axis"])), "offset": list(map(float, s["offset"]))}
                for s in o.symmetries_continuous
            ]
        info[str(o.obj_id)] = d
    return info


def _write_png(path: Path, img):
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
