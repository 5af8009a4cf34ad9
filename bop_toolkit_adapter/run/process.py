"""Estimating one image: the selected detections of one image -> its cache record (poses, pose
scores, per-detection skips with their reasons, the image's time). The same function runs in every
engine (bop_toolkit_adapter.engine: in-process, local workers, Ray)."""
from __future__ import annotations

import time
from collections import Counter

import numpy as np
import torch

from ..dataset import BopDataset
from ..errors import BopInputError
from ..fingerprint import image_hashes


def _np(x):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _seed_for(seed: int, scene_id: int, im_id: int, obj_id: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + scene_id * 7_919_777 + im_id * 10_007 + obj_id * 101 + rank) % (2 ** 31)


def process_image(dataset: BopDataset, scene_id: int, im_id: int, dets: list, references, estimator,
                  seed: int = 0) -> dict:
    """Estimate the selected detections ``dets`` of one image. Returns the cache record:
    {scene_id, im_id, time, estimates: [...], skips: [{obj_id, reason}]}."""
    rec = {"scene_id": scene_id, "im_id": im_id, "time": 0.0, "estimates": [], "skips": []}
    try:
        scene = dataset.scene(scene_id)
        rec["inputs"] = image_hashes(scene, im_id)  # sha256 of the image files: a resume redoes changed images
        rgb = scene.rgb(im_id)
        depth = scene.depth_mm(im_id)
        K = scene.K(im_id)
    except BopInputError as exc:
        rec["skips"].append({"obj_id": None, "reason": f"image unusable: {exc}"})
        return rec
    if rgb.shape[:2] != depth.shape[:2]:
        rec["skips"].append({"obj_id": None, "reason": f"rgb {rgb.shape[:2]} and depth {depth.shape[:2]} differ in size"})
        return rec
    valid_depth = depth > 0
    est_time = 0.0
    ranks = Counter()
    for det in dets:
        obj_id = int(det.obj_id)
        rank = ranks[obj_id]
        ranks[obj_id] += 1
        skip = lambda reason: rec["skips"].append({"obj_id": obj_id, "rank": rank, "score": float(det.score),
                                                   "reason": reason})
        try:
            ref = references.get(obj_id)
        except BopInputError as exc:
            skip(f"reference unusable: {exc}")
            continue
        if ref is None:
            skip(f"no reference for object {obj_id}" + (f" ({references.missing[obj_id]})"
                                                        if obj_id in getattr(references, "missing", {}) else ""))
            continue
        try:
            mask = det.mask
        except BopInputError as exc:
            skip(f"bad mask: {exc}")
            continue
        if mask is None:
            skip("detection has no mask")
            continue
        mask = np.asarray(mask).astype(bool)
        if mask.shape != depth.shape:
            skip(f"mask is {mask.shape[1]}x{mask.shape[0]}, image is {depth.shape[1]}x{depth.shape[0]}")
            continue
        n_mask = int(mask.sum())
        if n_mask == 0:
            skip("empty mask")
            continue
        if not (mask & valid_depth).any():
            skip("no valid depth in the mask")
            continue
        torch.manual_seed(_seed_for(seed, scene_id, im_id, obj_id, rank))
        t0 = time.perf_counter()
        try:
            est = estimator.estimate(ref, rgb, depth, K, mask, bbox=tuple(det.bbox) if det.bbox is not None else None)
        except (BopInputError, RuntimeError, ValueError, FloatingPointError, IndexError) as exc:
            skip(_estimation_skip(exc))  # costs this detection only
            continue
        dt = time.perf_counter() - t0
        est_time += dt
        R, t = _np(est.R).reshape(3, 3), _np(est.t).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            skip("estimation returned a non-finite pose")
            continue
        rec["estimates"].append({
            "obj_id": obj_id, "rank": rank, "score": float(det.score), "pose_score": float(est.score),
            "R": R.reshape(-1).tolist(), "t": t.tolist(), "wall_s": dt,
            "timings": {k: float(v) for k, v in (getattr(est, "timings", None) or {}).items()},
            "n_hypotheses": int(getattr(est, "n_hypotheses", 0) or 0),
        })
    # the detector's time for the image (one value per image in CNOS files; -1 = unknown -> 0)
    det_time = max([float(getattr(d, "time", 0.0) or 0.0) for d in dets] + [0.0])
    rec["time"] = est_time + det_time
    return rec


def _estimation_skip(exc: Exception) -> str:
    """The skip reason of a detection the estimator refused (BopInputError) or failed on."""
    if isinstance(exc, BopInputError):
        return f"estimation refused the input: {exc}"
    return f"estimation failed: {type(exc).__name__}: {str(exc)[:300]}"
