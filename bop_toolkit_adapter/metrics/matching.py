"""BOP19 selection of estimates and valid GTs, and the toolkit's greedy matching
(pose_matching.match_poses), vectorised over groups and thresholds.

A *group* is one target (scene, image, object). Its estimates are the ``inst_count`` best-scored
estimates of that object in that image (descending score, ties in file order: Python's stable
sort, as the toolkit); its valid GTs are the ``inst_count`` instances of that object with the
largest visib_fract (ties in gt_id order). Matching: estimates in that order each take the
still-unmatched valid GT with the smallest error strictly below the threshold (ties: the first
GT column, which :mod:`..eval.selection` orders as the toolkit visits them).

Paper: the BOP19 protocol (targets, valid GTs, greedy matching), T. Hodaň, M. Sundermeyer et al.,
"BOP Challenge 2020 on 6D Object Localization", ECCV Workshops 2020.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Group:
    """One BOP19 target with its kept estimates and valid GTs (indices into the caller's lists)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    est_idx: list[int] = field(default_factory=list)  # into the estimates, best first
    gt_ids: list[int] = field(default_factory=list)  # valid GT ids, ascending gt_id


def top_estimates(scores: list[float], inst_count: int) -> list[int]:
    """Indices (into ``scores``, which are in file order) of the ``inst_count`` best, best first;
    equal scores keep file order."""
    order = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)
    return order[: max(int(inst_count), 0)]


def valid_gt_ids(gt_obj_ids: list[int], visib_fracts: list[float], inst_counts: dict[int, int]) -> list[int]:
    """GT ids that are valid for the image's targets: per target object the ``inst_count`` most
    visible instances (sorted by visib_fract, descending, stable), returned in ascending gt_id."""
    order = sorted(range(len(gt_obj_ids)), key=lambda g: visib_fracts[g], reverse=True)
    left = dict(inst_counts)
    valid = []
    for g in order:
        o = gt_obj_ids[g]
        if left.get(o, 0) > 0:
            valid.append(g)
            left[o] -= 1
    return sorted(valid)


def greedy_match(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Greedy matching of all groups at all thresholds at once: the toolkit's
    ``pose_matching.match_poses`` (estimates by descending score; each takes the still-unmatched GT
    with the smallest error strictly below the threshold, the first of equal ones in column order).

    :param errors: (G, E, M) float errors of estimate e (best first) against valid GT m of group g;
        +inf (or NaN) where there is no estimate or GT (padding). Already normalised as the
        thresholds (e.g. MSSD / diameter).
    :param thresholds: (T,) correctness thresholds (correct = error < threshold, strictly).
    :return: (G, T, M) bool, True where valid GT m is matched at threshold t.
    """
    err = np.asarray(errors, dtype=np.float64)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    G, E, M = err.shape
    matched = np.zeros((G, th.size, M), dtype=bool)
    if G == 0 or M == 0:
        return matched
    err = np.where(np.isnan(err), np.inf, err)
    gi = np.arange(G)[:, None]
    ti = np.arange(th.size)[None, :]
    for k in range(E):  # the few estimates of one group, in score order
        e = err[:, k, :][:, None, :]  # (G, 1, M)
        cand = (e < th[None, :, None]) & ~matched  # (G, T, M)
        masked = np.where(cand, e, np.inf)
        best = masked.argmin(axis=-1)  # first minimum = lowest gt_id among ties
        has = cand.any(axis=-1)
        sel = matched[gi, ti, best] | has
        matched[gi, ti, best] = sel
    return matched


def pad_errors(blocks: list[np.ndarray], max_e: int | None = None, max_m: int | None = None) -> np.ndarray:
    """Stack per-group (E_g, M_g) error blocks into a (G, E, M) array padded with +inf."""
    if not blocks:
        return np.zeros((0, 0, 0))
    E = max_e if max_e is not None else max(b.shape[0] for b in blocks)
    M = max_m if max_m is not None else max(b.shape[1] for b in blocks)
    out = np.full((len(blocks), max(E, 1), max(M, 1)), np.inf)
    for i, b in enumerate(blocks):
        if b.size:
            out[i, : b.shape[0], : b.shape[1]] = b
    return out
