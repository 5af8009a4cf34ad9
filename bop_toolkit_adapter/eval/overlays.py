"""Visual check of a run: the model's 3-D bounding box projected with the estimated pose (green)
and with the ground-truth pose (blue) on the test RGB, for a few images; PNG next to the results.

Each estimate is paired with the GT instance of the same object whose translation is nearest to
the estimate's (GT instances of target objects without an estimate are drawn in blue alone).
Boxes come from models_info.json (min_x/y/z + size_x/y/z) when present, else from the model's
vertices. Units: mm, pixels; projection u = fx X/Z + cx (OpenCV, as the BOP GT).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from ..formats.dataset import BopDataset

GREEN = (0, 200, 0)  # RGB
BLUE = (40, 90, 255)
EDGES = [(0, 1), (1, 3), (3, 2), (2, 0), (4, 5), (5, 7), (7, 6), (6, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners_mm(dataset: BopDataset, obj_id: int) -> np.ndarray:
    """(8, 3) corners of the object's axis-aligned box in the model frame, mm; corner i has
    x = max if i & 4, y = max if i & 2, z = max if i & 1."""
    import json

    lo = hi = None
    path = dataset.models_dir(True) / "models_info.json"
    if path.is_file():
        d = json.loads(path.read_text()).get(str(int(obj_id)), {})
        if all(k in d for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z")):
            lo = np.array([d["min_x"], d["min_y"], d["min_z"]], np.float64)
            hi = lo + np.array([d["size_x"], d["size_y"], d["size_z"]], np.float64)
    if lo is None:
        v = dataset.model(obj_id).vertices
        lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    idx = np.arange(8)
    return np.stack(
        [np.where(idx & 4, hi[0], lo[0]), np.where(idx & 2, hi[1], lo[1]), np.where(idx & 1, hi[2], lo[2])], axis=1
    )


def project_mm(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P,3) model points (mm) -> (P,2) pixels under pose (R, t); points behind the camera -> NaN."""
    pc = points @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    z = pc[:, 2:3]
    uv = (pc @ np.asarray(K).T)[:, :2] / np.where(z > 1e-6, z, np.nan)
    return uv


def draw_box(img: np.ndarray, uv: np.ndarray, color, thickness: int = 2, label: str | None = None):
    import cv2

    if not np.all(np.isfinite(uv)):
        return img
    p = np.round(uv).astype(np.int64)
    for a, b in EDGES:
        cv2.line(img, tuple(map(int, p[a])), tuple(map(int, p[b])), color, thickness, cv2.LINE_AA)
    if label:
        x, y = p[:, 0].min(), p[:, 1].min()
        cv2.putText(img, label, (int(x), int(max(10, y - 3))), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return img


def overlay_image(dataset: BopDataset, scene_id: int, im_id: int, estimates) -> np.ndarray:
    """(H,W,3) uint8 RGB with GT boxes (blue) and estimated boxes (green) of ``estimates``
    (submission.Estimate of this image)."""
    scene = dataset.scene(scene_id)
    img = scene.rgb(im_id).copy()
    K = scene.K(im_id)
    gts = scene.gt.get(int(im_id), [])
    est_objs = {int(e.obj_id) for e in estimates}
    used = set()
    for e in sorted(estimates, key=lambda e: -e.score):
        cands = [g for g in gts if g.obj_id == e.obj_id and g.gt_id not in used]
        if cands:
            g = min(cands, key=lambda g: float(np.linalg.norm(np.asarray(g.t) - e.t)))
            used.add(g.gt_id)
            draw_box(img, project_mm(box_corners_mm(dataset, g.obj_id), g.R, g.t, K), BLUE, 2)
    for g in gts:
        if g.gt_id not in used and g.obj_id in est_objs:
            draw_box(img, project_mm(box_corners_mm(dataset, g.obj_id), g.R, g.t, K), BLUE, 1)
    for e in estimates:
        draw_box(img, project_mm(box_corners_mm(dataset, e.obj_id), e.R, e.t, K), GREEN, 2, label=str(e.obj_id))
    return img


def write_overlays(dataset: BopDataset, csv_path, out_dir, n_images: int = 4, images=None) -> list[Path]:
    """Overlays of the first ``n_images`` images of the CSV (or the (scene, im) pairs ``images``)
    as ``<out_dir>/overlay_{scene:06d}_{im:06d}.png``; returns the paths."""
    import imageio.v3 as iio

    from ..formats.submission import read_csv

    by_image = defaultdict(list)
    for e in read_csv(csv_path):
        by_image[(e.scene_id, e.im_id)].append(e)
    keys = sorted(by_image) if images is None else [tuple(k) for k in images if tuple(k) in by_image]
    if images is None and n_images is not None and len(keys) > n_images:  # spread over the run
        keys = [keys[i] for i in np.linspace(0, len(keys) - 1, n_images).round().astype(int)]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for key in keys:
        img = overlay_image(dataset, key[0], key[1], by_image[key])
        p = out_dir / f"overlay_{key[0]:06d}_{key[1]:06d}.png"
        iio.imwrite(p, img)
        paths.append(p)
    return paths
