"""Simulated detections of the mini-split test images, from the rendered visible masks.

- ``sim-cnos`` (the default file): mild CNOS-like detections (the ../shared LM-O simulation's model at
  the mini-split's scale): masks within 1 px, rare small blob errors, occluded instances missed with
  probability 0.15, one low-score false positive in every other image.
- ``hard-cnos`` (``make_mini(..., hard_detections=True)``): :mod:`bop_toolkit_adapter.sim.detection_sim`.
"""

from __future__ import annotations

import cv2
import numpy as np

from ...formats.detections import Detection
from ..detection_sim import GtMask, HardCnosParams, SimDetection, simulate_image


def _simulate_detections(images, scene_id, obj_ids, rng):
    """CNOS-like detections from the visible masks (see make_mini's docstring)."""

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


def hard_detections(
    images, scene_id: int, obj_ids, seed: int, params: HardCnosParams | None = None
) -> list[SimDetection]:
    """hard-cnos detections of the rendered test images (``images``: the render's image records)."""
    out: list[SimDetection] = []
    for im_id, img in enumerate(images):
        gts = [
            GtMask(int(gt["obj_id"]), j, float(info["visib_fract"]), mv)
            for j, (gt, info, mv) in enumerate(zip(img.gts, img.info, img.masks_visib))
        ]
        out += simulate_image(scene_id, im_id, gts, obj_ids, seed, params)
    return out
