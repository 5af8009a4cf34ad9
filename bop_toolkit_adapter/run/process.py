"""Estimating one image: the selected detections of one image -> its cache record (poses, pose
scores, per-detection skips with their reasons, the image's time). The same function runs in every
engine (bop_toolkit_adapter.engine: in-process, local workers, Ray)."""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import torch

from bop_oneviewall.observation import QueryDetection, QueryFrame

from ..errors import BopInputError
from ..formats.checks import intrinsics_problem
from ..formats.dataset import BopDataset
from ..integrity.fingerprint import image_hashes
from ..integrity.image_record import ImageRecord
from ..integrity.skips import Skip, SkipReason
from .scoring import combined_score, score_upper_bound


def _np(x):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _seed_for(seed: int, scene_id: int, im_id: int, obj_id: int, rank: int) -> int:
    return (int(seed) * 1_000_003 + scene_id * 7_919_777 + im_id * 10_007 + obj_id * 101 + rank) % (2**31)


def _load_image(dataset: BopDataset, scene_id: int, im_id: int) -> tuple:
    """(frame, inputs, skip): ``frame`` = the image as the core's QueryFrame (rgb (H, W, 3) uint8,
    depth_mm (H, W) mm, K (3, 3) px; shapes checked), or None with ``skip`` the image-level Skip
    saying why; ``inputs`` = the sha256 of its files (None when they could not be read)."""
    inputs = None
    try:
        scene = dataset.scene(scene_id)
        inputs = image_hashes(scene, im_id)  # sha256 of the image files: a resume redoes changed images
        rgb = scene.rgb(im_id)
        depth = scene.depth_mm(im_id)
        K = scene.K(im_id)
    except BopInputError as exc:
        return None, inputs, Skip(SkipReason.IMAGE_UNUSABLE, f"image unusable: {exc}")
    if rgb.shape[:2] != depth.shape[:2]:
        why = f"rgb {rgb.shape[:2]} and depth {depth.shape[:2]} differ in size (scene {scene_id} image {im_id})"
        return None, inputs, Skip(SkipReason.IMAGE_SIZE_MISMATCH, why)
    problem = intrinsics_problem(K, depth.shape[1], depth.shape[0])
    if problem is not None:
        where = f"{scene.dir / 'scene_camera.json'}: scene {scene_id} image {im_id}: field '{im_id}.cam_K'"
        return None, inputs, Skip(SkipReason.BAD_INTRINSICS, f"bad intrinsics: {where}: {problem}")
    try:
        frame = QueryFrame(rgb, depth, K)
    except BopInputError as exc:
        return None, inputs, Skip(SkipReason.IMAGE_UNUSABLE, f"image unusable: scene {scene_id} image {im_id}: {exc}")
    return frame, inputs, None


def _usable(det, references, depth: np.ndarray):
    """(reference, detection) of one detection: the core's QueryDetection (mask (H, W) bool, bbox
    (x, y, w, h) px or None, the detector's score), or the Skip (class and one-line reason) that says
    why it cannot be estimated; a reason about the detection names its file, line and entry."""
    obj_id = int(det.obj_id)
    src = getattr(det, "source", None)
    at = f"{src}: " if src else ""  # the detections file, line and entry index
    try:
        ref = references.get(obj_id)
    except BopInputError as exc:
        return Skip(SkipReason.REFERENCE_UNUSABLE, f"reference unusable: {exc}")
    if ref is None:
        missing = getattr(references, "missing", {})
        why = f"no reference for object {obj_id}" + (f" ({missing[obj_id]})" if obj_id in missing else "")
        return Skip(SkipReason.NO_REFERENCE, why)
    try:
        mask = det.mask
    except BopInputError as exc:
        return Skip(SkipReason.BAD_MASK, f"bad mask: {exc}")
    if mask is None:
        return Skip(SkipReason.NO_MASK, f"{at}detection has no mask")
    mask = np.asarray(mask).astype(bool)
    if mask.shape != depth.shape:
        why = f"{at}mask is {mask.shape[1]}x{mask.shape[0]}, image is {depth.shape[1]}x{depth.shape[0]}"
        return Skip(SkipReason.MASK_SIZE_MISMATCH, why)
    if not mask.any():
        return Skip(SkipReason.EMPTY_MASK, f"{at}empty mask")
    if not (mask & (depth > 0)).any():
        return Skip(SkipReason.NO_VALID_DEPTH, f"{at}no valid depth in the mask")
    try:
        detection = QueryDetection(mask, _bbox(det), det.score)
    except BopInputError as exc:  # a box or score the detection readers let through (none do)
        return Skip(SkipReason.ESTIMATION_REFUSED, f"{at}estimation refused the input: {exc}")
    return ref, detection


def process_image(
    dataset: BopDataset,
    scene_id: int,
    im_id: int,
    dets: list,
    references,
    estimator,
    seed: int = 0,
    inst_counts: dict | None = None,
) -> ImageRecord:
    """Estimate the selected detections ``dets`` of one image. Returns its record (ImageRecord:
    time, estimates, skips with their class and reason, pruned, the image files' hashes). Each
    estimate holds the detector's score (``det_score``), the method's (``pose_score``) and the CSV
    score (``score``, scoring.combined_score); ``rank`` = the detection's rank among its object's.

    ``inst_counts`` ({obj_id: inst_count}, the target task): the toolkit keeps only the
    ``inst_count`` best-scored rows of each object, so once that many rows of an object are kept, a
    detection whose best possible score (scoring.score_upper_bound) is not above the smallest kept
    one is not estimated (``pruned``: obj_id, rank, score, bound, kept_min); the rows the toolkit
    keeps are the same as without it. None: every detection is estimated (the detection task)."""
    estimates, skips, pruned = [], [], []
    frame, inputs, skip = _load_image(dataset, scene_id, im_id)
    if frame is None:
        return ImageRecord(scene_id, im_id, 0.0, (), (skip.record(),), (), inputs)
    rgb, depth, K = frame.rgb, frame.depth_mm, frame.K
    est_time = 0.0
    ranks = Counter()
    prepared = []  # (det, obj_id, rank, (reference, QueryDetection) or the reason it cannot be estimated)
    usable_by_obj: dict[int, list] = {}  # obj_id -> [(det, rank, reference, QueryDetection)], detector order
    for det in dets:
        obj_id = int(det.obj_id)
        rank = ranks[obj_id]
        ranks[obj_id] += 1
        usable = _usable(det, references, depth)
        prepared.append((det, obj_id, rank, usable))
        if not isinstance(usable, Skip):
            usable_by_obj.setdefault(obj_id, []).append((det, rank, *usable))
    results = {}  # (obj_id, rank) -> (PoseEstimate | Exception, wall s), or a pruning record (dict)
    for obj_id, group in usable_by_obj.items():
        keep = None if inst_counts is None else inst_counts.get(obj_id)
        results.update(_estimate_object(estimator, group, rgb, depth, K, seed, scene_id, im_id, obj_id, keep))
    for det, obj_id, rank, usable in prepared:  # the record in the detector's order, as before
        where = {"obj_id": obj_id, "rank": rank, "score": float(det.score)}
        if isinstance(usable, Skip):
            skips.append(Skip(usable.reason, usable.message, **where).record())
            continue
        if isinstance(results[(obj_id, rank)], dict):
            pruned.append(results[(obj_id, rank)])
            continue
        est, dt = results[(obj_id, rank)]
        if isinstance(est, Exception):
            reason, why = _estimation_skip_class(est)
            skips.append(Skip(reason, why, **where).record())  # costs this detection only
            continue
        est_time += dt
        R, t = _np(est.R).reshape(3, 3), _np(est.t).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            skips.append(Skip(SkipReason.NON_FINITE_POSE, "estimation returned a non-finite pose", **where).record())
            continue
        gate = getattr(est, "gate", None)
        estimates.append(
            {
                "obj_id": obj_id,
                "rank": rank,
                "score": combined_score(det.score, est.score, gate),
                "det_score": float(det.score),
                "pose_score": float(est.score),
                "R": R.reshape(-1).tolist(),
                "t": t.tolist(),
                "wall_s": dt,
                "timings": {k: float(v) for k, v in (getattr(est, "timings", None) or {}).items()},
                "n_hypotheses": int(getattr(est, "n_hypotheses", 0) or 0),
                # the evidence selection only (score/evidence.py): the gate and its terms
                **({} if gate is None else {"gate": float(gate), "evidence": dict(est.evidence or {})}),
            }
        )
    # the detector's time for the image (one value per image in CNOS files; -1 = unknown -> 0)
    det_time = max([float(getattr(d, "time", 0.0) or 0.0) for d in dets] + [0.0])
    return ImageRecord(scene_id, im_id, est_time + det_time, estimates, skips, pruned, inputs)


#: what an estimator may raise on one detection: reported as that detection's skip, the run goes on
ESTIMATION_ERRORS = (BopInputError, RuntimeError, ValueError, FloatingPointError, IndexError)


def _row_score(det, est) -> float | None:
    """The CSV score of a detection's estimate, or None when it gives no row (failed, non-finite)."""
    if isinstance(est, Exception):
        return None
    if not (np.all(np.isfinite(_np(est.R))) and np.all(np.isfinite(_np(est.t)))):
        return None
    return combined_score(det.score, est.score, getattr(est, "gate", None))


def _kept_min(scores: list[float], keep: int) -> float | None:
    """The smallest of the ``keep`` best row scores so far (None: fewer rows than ``keep``)."""
    if keep is None or len(scores) < max(int(keep), 1):
        return None
    return sorted(scores, reverse=True)[max(int(keep), 1) - 1]


def _estimate_object(
    estimator, group: list, rgb, depth, K, seed: int, scene_id: int, im_id: int, obj_id: int, keep: int | None = None
):
    """The detections of one object in one image, [(det, rank, reference, QueryDetection)] in rank order
    (descending detector score, ties in file order). Passes of ``estimator.detections_per_pass``
    detections (OneViewAll: 8 on CUDA, 1 on the CPU; an estimator without it: all at once): one batched
    ``estimator.estimate_many`` call for a pass of several (their hypotheses share the refiner and
    scorer passes), else one ``estimate``. A batched call that fails is redone one detection at a
    time, so a bad detection costs only itself.

    ``keep`` (the object's inst_count, target task): the first ``keep`` detections make one pass;
    before each later pass, the detections whose scoring.score_upper_bound is not above the
    smallest of the ``keep`` best row scores so far are pruned: the toolkit keeps the ``keep``
    best-scored rows of the object, ties in file order (rows are written in rank order), so such a
    detection could never be kept. None: every detection is estimated.

    Returns {(obj_id, rank): (PoseEstimate or the exception, wall s)}, and for a pruned detection
    {(obj_id, rank): {obj_id, rank, score, bound, kept_min}}. The torch RNG is seeded per detection
    (by its rank; a batch by its first), so results do not depend on the worker or on the pruning."""
    out = {}
    scores: list[float] = []  # CSV scores of the rows so far
    step = max(1, int(getattr(estimator, "detections_per_pass", None) or len(group)))
    pending = list(group)
    while pending:
        kept_min = _kept_min(scores, keep)
        if kept_min is not None:
            still = []
            for g in pending:
                bound = score_upper_bound(g[0].score)
                if bound <= kept_min:  # cannot outrank the kept rows (a tie keeps the earlier row)
                    out[(obj_id, g[1])] = {
                        "obj_id": obj_id,
                        "rank": g[1],
                        "score": float(g[0].score),
                        "bound": bound,
                        "kept_min": kept_min,
                    }
                else:
                    still.append(g)
            pending = still
            if not pending:
                break
        n = step if keep is None or kept_min is not None else min(step, max(int(keep), 1) - len(scores))
        part, pending = pending[: max(n, 1)], pending[max(n, 1) :]
        res = _estimate_pass(estimator, part, rgb, depth, K, seed, scene_id, im_id, obj_id)
        for det, rank, _ref, _detection in part:
            out[(obj_id, rank)] = res[(obj_id, rank)]
            s = _row_score(det, res[(obj_id, rank)][0])
            if s is not None:
                scores.append(s)
    return out


def _estimate_pass(estimator, group: list, rgb, depth, K, seed: int, scene_id: int, im_id: int, obj_id: int):
    """One pass over detections of one object: {(obj_id, rank): (PoseEstimate or the exception, wall s)}."""
    out = {}
    many = getattr(estimator, "estimate_many", None)
    if many is not None and len(group) > 1:
        ref = group[0][2]
        torch.manual_seed(_seed_for(seed, scene_id, im_id, obj_id, group[0][1]))
        t0 = time.perf_counter()
        try:
            ests = many(ref, rgb, depth, K, [g[3].mask for g in group], [g[3].bbox for g in group])
        except ESTIMATION_ERRORS:
            ests = None  # redone one by one below, each failure reported for its detection
        if ests is not None:
            dt = (time.perf_counter() - t0) / len(group)
            return {(obj_id, g[1]): (e, dt) for g, e in zip(group, ests)}
    for _det, rank, ref, detection in group:
        torch.manual_seed(_seed_for(seed, scene_id, im_id, obj_id, rank))
        t0 = time.perf_counter()
        try:
            est = estimator.estimate(ref, rgb, depth, K, detection.mask, bbox=detection.bbox)
        except ESTIMATION_ERRORS as exc:
            est = exc
        out[(obj_id, rank)] = (est, time.perf_counter() - t0)
    return out


def _bbox(det):
    return tuple(det.bbox) if det.bbox is not None else None


def _estimation_skip(exc: Exception) -> str:
    """The skip reason of a detection the estimator refused (BopInputError) or failed on."""
    return _estimation_skip_class(exc)[1]


def _estimation_skip_class(exc: Exception) -> tuple[SkipReason, str]:
    """(class, one-line reason) of a detection the estimator refused (BopInputError) or failed on."""
    if isinstance(exc, BopInputError):
        return SkipReason.ESTIMATION_REFUSED, f"estimation refused the input: {exc}"
    return SkipReason.ESTIMATION_FAILED, f"estimation failed: {type(exc).__name__}: {str(exc)[:300]}"
