"""Recalls from matching results, as the toolkit's ``score.calc_localization_scores`` (n_top = -1):
recall = matched valid GTs / all valid GTs, pooled over the whole dataset; per object and per
scene the same ratio restricted to their GTs (0 where a key has no valid GT); AR = mean recall
over the thresholds. Also the ADD(-S) area under the accuracy-threshold curve (0-10 cm).

Papers: recalls and the average recall AR, T. Hodaň, M. Sundermeyer et al., "BOP Challenge 2020 on
6D Object Localization", ECCV Workshops 2020; the ADD(-S) AUC, Y. Xiang, T. Schmidt, V.
Narayanan, D. Fox, "PoseCNN: A Convolutional Neural Network for 6D Object Pose Estimation in
Cluttered Scenes", RSS 2018.
"""

from __future__ import annotations

import numpy as np

from .matching import greedy_match


def recalls(matched: np.ndarray, n_valid: np.ndarray, keys: np.ndarray | None = None):
    """Recall per threshold, as the toolkit's ``score.calc_localization_scores`` (bop_toolkit_lib/score.py).

    :param matched: (G, T, M) bool from :func:`~.matching.greedy_match`.
    :param n_valid: (G,) number of valid GTs of each group.
    :param keys: optional (G,) labels (object or scene ids) for a breakdown.
    :return: (T,) pooled recall, and with ``keys`` also {key: (T,) recall}.
    """
    matched = np.asarray(matched, dtype=bool)
    n_valid = np.asarray(n_valid, dtype=np.int64)
    tp = matched.sum(axis=-1)  # (G, T)
    total = int(n_valid.sum())
    pooled = tp.sum(axis=0) / float(total) if total > 0 else np.zeros(matched.shape[1])
    if keys is None:
        return pooled
    keys = np.asarray(keys)
    per = {}
    for k in np.unique(keys):
        sel = keys == k
        n = int(n_valid[sel].sum())
        per[k.item()] = tp[sel].sum(axis=0) / float(n) if n > 0 else np.zeros(matched.shape[1])
    return pooled, per


def auc_recall_curve(
    errors_mm: np.ndarray,
    n_valid: np.ndarray,
    max_threshold_mm: float = 100.0,
    n_steps: int = 1000,
    keys: np.ndarray | None = None,
):
    """Area under the recall-vs-threshold curve for thresholds 0..``max_threshold_mm`` (the ADD(-S)
    AUC of 0-10 cm that papers report, PoseCNN style), normalised to [0, 1].

    Recall at each threshold uses the same greedy matching as the BOP scores; the area is the
    mean recall at the centres of ``n_steps`` equal bins (midpoint rule).

    :param errors_mm: (G, E, M) unnormalised errors in mm (+inf padding).
    """
    th = (np.arange(n_steps) + 0.5) * (max_threshold_mm / n_steps)
    matched = greedy_match(errors_mm, th)
    if keys is None:
        return float(recalls(matched, n_valid).mean())
    pooled, per = recalls(matched, n_valid, keys)
    return float(pooled.mean()), {k: float(v.mean()) for k, v in per.items()}
