"""BOP 2024 6D-detection matching and average precision, as the official toolkit defines them.

Sources (thodan/bop_toolkit, commit cea62d6): ``bop_toolkit_lib/pose_matching.py`` (``match_poses``),
``bop_toolkit_lib/score.py`` (``calc_pose_detection_scores``, ``calc_ap``),
``bop_toolkit_lib/inout.py`` (``load_bop_results`` with ``max_num_estimates_per_image``).

- Per image at most ``max_per_image`` estimates are kept: the best-scored ones (descending score,
  ties in file order, a stable sort), whatever their object.
- Matching, per (image, object): the estimates in descending score order each take the still
  unmatched GT instance of that object with the smallest error strictly below the threshold
  (ties: the lowest gt_id). In the detection task every GT instance can be matched, also those
  less than ``visib_gt_min`` visible.
- Per object and threshold: GTs with visib_fract >= ``visib_gt_min`` are the positives; an
  estimate matched to a less visible GT is ignored (neither true nor false positive); every
  other estimate is a true positive (matched) or a false positive (unmatched). Sorted by
  descending score (stable), cumulative precision / recall; AP is the COCO 101-point
  interpolated area: the mean over recall levels r in {0, 0.01, ..., 1} of the largest precision
  at a recall >= r (0 where there is none).

Paper: the 6D detection task and its mAP over MSSD / MSPD thresholds, V. N. Nguyen, S. Tyree et al.,
"BOP Challenge 2024 on Model-Based and Model-Free 6D Object Pose Estimation", 2025.
"""

from __future__ import annotations

import numpy as np

RECALL_LEVELS = np.linspace(0.0, 1.00, 101, endpoint=True)


def cap_per_image(image_keys: list[tuple[int, int]], scores: list[float], max_per_image: int) -> list[int]:
    """Indices of the kept estimates, in the toolkit's order: images in order of first appearance,
    within an image descending score (ties in file order), at most ``max_per_image`` per image.

    >>> cap_per_image([(2, 1), (2, 0), (2, 1), (2, 1)], [0.1, 0.5, 0.9, 0.1], 2)
    [2, 0, 1]
    """
    by_image: dict[tuple[int, int], list[int]] = {}
    for i, key in enumerate(image_keys):
        by_image.setdefault(key, []).append(i)
    kept: list[int] = []
    for idx in by_image.values():
        order = sorted(idx, key=lambda i: scores[i], reverse=True)
        kept.extend(order[: max(int(max_per_image), 0)])
    return kept


def greedy_match_estimates(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Greedy matching of groups of estimates at several thresholds at once.

    :param errors: (G, E, M) errors of estimate e (best-scored first) against GT m of group g, in
        the units of the thresholds; +inf (or NaN) for padding.
    :param thresholds: (T,) thresholds; correct = error < threshold (strictly).
    :return: (G, T, E) int64: the GT column each estimate is matched to, -1 when none.

    >>> e = np.array([[[1.0, 3.0], [0.5, 3.5]]])  # two estimates (best first), two GTs
    >>> greedy_match_estimates(e, np.array([2.0, 4.0]))[0].tolist()
    [[0, -1], [0, 1]]
    """
    err = np.where(np.isnan(errors), np.inf, np.asarray(errors, dtype=np.float64))
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    G, E, M = err.shape
    out = np.full((G, th.size, E), -1, dtype=np.int64)
    if G == 0 or M == 0:
        return out
    taken = np.zeros((G, th.size, M), dtype=bool)
    gi = np.arange(G)[:, None]
    ti = np.arange(th.size)[None, :]
    for k in range(E):
        e = err[:, k, :][:, None, :]  # (G, 1, M)
        cand = (e < th[None, :, None]) & ~taken
        best = np.where(cand, e, np.inf).argmin(axis=-1)  # first minimum = lowest gt_id
        has = cand.any(axis=-1)
        out[:, :, k] = np.where(has, best, -1)
        taken[gi, ti, best] |= has
    return out


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """COCO-style 101-point interpolated AP of one precision/recall curve (the toolkit's ``calc_ap``:
    the curve is extended by (0, 0) and (1, 0); at each recall level the largest precision at a
    recall >= that level).

    >>> average_precision(np.array([0.5, 1.0]), np.array([1.0, 1.0]))
    1.0
    >>> round(average_precision(np.array([0.5]), np.array([1.0])), 6)  # 51 levels <= 0.5 of 101
    0.50495
    """
    mrec = np.concatenate(([0.0], np.asarray(recall, dtype=np.float64), [1.0]))
    mpre = np.concatenate(([0.0], np.asarray(precision, dtype=np.float64), [0.0]))
    order = np.argsort(mrec, kind="stable")
    mrec, mpre = mrec[order], mpre[order]
    suffix_max = np.maximum.accumulate(mpre[::-1])[::-1]
    first = np.searchsorted(mrec, RECALL_LEVELS, side="left")  # first index with mrec >= level
    vals = np.where(first < mrec.size, suffix_max[np.minimum(first, mrec.size - 1)], 0.0)
    return float(np.mean(vals))


def detection_ap(scores: np.ndarray, matched_visible: np.ndarray, ignored: np.ndarray, n_positives: int) -> float:
    """AP of one object at one threshold (the toolkit's ``calc_pose_detection_scores``).

    :param scores: (N,) estimate scores, in the toolkit's estimate order (ties keep it).
    :param matched_visible: (N,) bool, matched to a GT with visib_fract >= visib_gt_min (true positive).
    :param ignored: (N,) bool, matched to a less visible GT (dropped).
    :param n_positives: number of GTs of the object with visib_fract >= visib_gt_min (> 0).

    >>> detection_ap(np.array([0.9, 0.8]), np.array([False, True]), np.array([False, False]), 1)
    0.5
    """
    keep = ~np.asarray(ignored, dtype=bool)
    s = np.asarray(scores, dtype=np.float64)[keep]
    tp = np.asarray(matched_visible, dtype=bool)[keep]
    order = np.argsort(-s, kind="stable")
    tp = tp[order]
    tp_c = np.cumsum(tp)
    fp_c = np.cumsum(~tp)
    recall = tp_c / float(n_positives)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = tp_c / (tp_c + fp_c)
    precision[~np.isfinite(precision)] = 0.0
    return average_precision(recall, precision)
