"""BOP19 estimate / GT selection, greedy matching and recalls on hand-made cases."""

from __future__ import annotations

import numpy as np

from bop_toolkit_adapter.metrics.matching import greedy_match, pad_errors, top_estimates, valid_gt_ids
from bop_toolkit_adapter.metrics.recall import auc_recall_curve, recalls

INF = np.inf


def test_top_estimates_ties_keep_file_order():
    assert top_estimates([0.5, 0.9, 0.9, 0.1], 2) == [1, 2]
    assert top_estimates([0.9, 0.9, 0.9], 1) == [0]
    assert top_estimates([0.2, 0.3], 5) == [1, 0]  # fewer estimates than instances
    assert top_estimates([], 1) == []


def test_valid_gts_are_the_most_visible_per_object():
    objs = [1, 1, 2, 1, 3]
    vis = [0.2, 0.9, 0.5, 0.9, 0.8]
    # object 1: 2 instances wanted -> gt 1 and 3 (0.9, ties in gt order); object 2: 1; object 3 no target
    assert valid_gt_ids(objs, vis, {1: 2, 2: 1}) == [1, 2, 3]
    assert valid_gt_ids(objs, vis, {1: 1}) == [1]
    assert valid_gt_ids(objs, vis, {1: 5}) == [0, 1, 3]


def test_greedy_matching_by_score_with_strict_thresholds():
    # one group, estimates best first, 2 valid GTs
    err = np.array([[[1.0, 2.0], [1.5, 3.0]]])
    m = greedy_match(err, np.array([1.0, 1.2, 2.5, 3.0, 3.5]))
    assert m.shape == (1, 5, 2)
    assert m[0].tolist() == [
        [False, False],  # 1.0 is not < 1.0: strictly below
        [True, False],  # est 0 -> gt 0; est 1: 1.5 and 3.0 too big
        [True, False],  # est 1 cannot take gt 0 any more, 3.0 >= 2.5
        [True, False],  # 3.0 not < 3.0
        [True, True],
    ]


def test_greedy_is_not_optimal_assignment():
    # est 0 takes its best GT (gt 0), leaving est 1 (which only fits gt 0) unmatched
    err = np.array([[[1.0, 2.0], [1.5, INF]]])
    assert greedy_match(err, np.array([3.0]))[0, 0].tolist() == [True, False]


def test_error_ties_go_to_the_lowest_gt_id_and_duplicates_match_once():
    err = np.array([[[2.0, 2.0], [2.0, 2.0]]])
    m = greedy_match(err, np.array([2.5]))
    assert m[0, 0].tolist() == [True, True]
    m = greedy_match(err[:, :1], np.array([2.5]))
    assert m[0, 0].tolist() == [True, False]
    # two identical estimates for a single GT: one match, the other is a false positive
    m = greedy_match(np.array([[[1.0], [1.0]]]), np.array([2.0]))
    assert m[0, 0].tolist() == [True]


def test_padding_nan_and_missing_estimates():
    blocks = [np.array([[0.5]]), np.zeros((0, 1)), np.array([[np.nan, 0.1]])]
    err = pad_errors(blocks)
    assert err.shape == (3, 1, 2) and np.isinf(err[1]).all()
    m = greedy_match(err, np.array([1.0]))
    assert m[:, 0].tolist() == [[True, False], [False, False], [False, True]]


def test_recall_is_pooled_over_targets_with_breakdowns():
    # 3 groups: obj 1 with 1 GT matched, obj 1 with 2 GTs (1 matched), obj 2 with 1 GT unmatched
    matched = np.zeros((3, 2, 2), dtype=bool)
    matched[0, :, 0] = True
    matched[1, 0, 1] = True
    n_valid = np.array([1, 2, 1])
    pooled, per = recalls(matched, n_valid, np.array([1, 1, 2]))
    assert pooled.tolist() == [2 / 4, 1 / 4]
    assert per[1].tolist() == [2 / 3, 1 / 3] and per[2].tolist() == [0.0, 0.0]
    # mean of per-object recalls differs from the pooled recall
    assert np.mean([per[1][0], per[2][0]]) != pooled[0]


def test_auc_of_a_single_error():
    # one GT, error 25 mm: recall 1 for thresholds above 25 of 0..100 mm -> AUC 0.75
    auc = auc_recall_curve(np.array([[[25.0]]]), np.array([1]), 100.0, n_steps=1000)
    assert abs(auc - 0.75) < 1e-3
    assert auc_recall_curve(np.array([[[INF]]]), np.array([1])) == 0.0
    assert auc_recall_curve(np.array([[[0.0]]]), np.array([1])) == 1.0
