"""From raw errors to the BOP19 scores (scripts/eval_calc_scores.py, bop_toolkit_lib/score.py and
scripts/eval_bop19_pose.py of the toolkit): MSSD, ADD(-S), ADD, ADI divided by the diameter, MSPD
multiplied by 640 / image width; greedy matching per group at every threshold (pose_matching.py,
correct = error strictly below the threshold); recall = matched valid GTs / all valid GTs pooled over
the dataset (per object and per scene: the same ratio on their GTs); AR_e = mean recall over that
error's thresholds (and taus for VSD); AR = mean of AR_VSD, AR_MSSD, AR_MSPD."""

from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np

from ..formats.dataset import BopDataset
from ..metrics.matching import greedy_match
from ..metrics.recall import auc_recall_curve, recalls
from .constants import (
    AD_THRESHOLD,
    AUC_MAX_MM,
    MSPD_THRESHOLDS,
    MSSD_THRESHOLDS,
    OBJECT_NAMES,
    VSD_TAUS,
    VSD_THRESHOLDS,
)
from .selection import Group, Pairs, to_group_array


class _Scorer:
    """Matching + recalls of one set of groups (pooled, per object, per scene)."""

    def __init__(self, groups: list[Group], pairs: Pairs):
        self.groups, self.pairs = groups, pairs
        self.n_valid = np.array([len(g.gt_ids) for g in groups], dtype=np.int64)
        self.g_obj = np.array([g.obj_id for g in groups], dtype=np.int64)
        self.g_scene = np.array([g.scene_id for g in groups], dtype=np.int64)

    def __call__(self, values: np.ndarray, thresholds: np.ndarray):
        matched = greedy_match(to_group_array(self.groups, self.pairs, values), thresholds)
        pooled, per_o = recalls(matched, self.n_valid, self.g_obj)
        _, per_s = recalls(matched, self.n_valid, self.g_scene)
        return pooled, per_o, per_s


def _vsd_recalls(score: _Scorer, vsd: np.ndarray, per_obj, per_scene) -> np.ndarray:
    pooled_all, po_all, ps_all = [], defaultdict(list), defaultdict(list)
    for ti in range(len(VSD_TAUS)):
        pooled, per_o, per_s = score(vsd[:, ti], VSD_THRESHOLDS)
        pooled_all.append(pooled)
        for k, v in per_o.items():
            po_all[k].append(v)
        for k, v in per_s.items():
            ps_all[k].append(v)
    for k, v in po_all.items():
        per_obj[k]["AR_VSD"] = float(np.mean(np.concatenate(v)))
    for k, v in ps_all.items():
        per_scene[k]["AR_VSD"] = float(np.mean(np.concatenate(v)))
    return np.concatenate(pooled_all)


def _mean3(d: dict) -> dict:
    if all(k in d for k in ("AR_VSD", "AR_MSSD", "AR_MSPD")):
        d["AR"] = float(np.mean([d["AR_VSD"], d["AR_MSSD"], d["AR_MSPD"]]))
    return d


def score_errors(
    dataset: BopDataset, groups: list[Group], pairs: Pairs, err: dict[str, np.ndarray], errors: Sequence[str]
) -> dict:
    """Scores from raw errors: {"ar": {error: AR}, "recalls": {error: (T,)}, "extra": {add_s_0.1d,
    add_0.1d, adi_0.1d, add_s_auc}, "per_object": {...}, "per_scene": {...}}."""
    W, _ = dataset.params.im_size
    score = _Scorer(groups, pairs)
    diam = np.array([dataset.models_info[int(o)].diameter for o in pairs.obj], dtype=np.float64)
    per_obj, per_scene = defaultdict(dict), defaultdict(dict)
    ar, rec, extra = {}, {}, {}
    if "vsd" in errors:
        rec["vsd"] = _vsd_recalls(score, err["vsd"], per_obj, per_scene)
        ar["vsd"] = float(np.mean(rec["vsd"]))
    for name, key, th in (("mssd", "AR_MSSD", MSSD_THRESHOLDS), ("mspd", "AR_MSPD", MSPD_THRESHOLDS)):
        if name in errors:
            vals = err[name] / diam if name == "mssd" else (640.0 / W) * err[name]
            pooled, per_o, per_s = score(vals, th)
            rec[name], ar[name] = pooled, float(np.mean(pooled))
            for k, v in per_o.items():
                per_obj[k][key] = float(np.mean(v))
            for k, v in per_s.items():
                per_scene[k][key] = float(np.mean(v))
    for name, key in (("ad", "add_s_0.1d"), ("add", "add_0.1d"), ("adi", "adi_0.1d")):
        if name in errors:
            pooled, per_o, per_s = score(err[name] / diam, np.array([AD_THRESHOLD]))
            extra[key] = float(pooled[0])
            for k, v in per_o.items():
                per_obj[k][key] = float(v[0])
            for k, v in per_s.items():
                per_scene[k][key] = float(v[0])
    if "ad" in errors:
        auc, auc_o = auc_recall_curve(
            to_group_array(groups, pairs, err["ad"]), score.n_valid, AUC_MAX_MM, keys=score.g_obj
        )
        extra["add_s_auc"] = auc
        for k, v in auc_o.items():
            per_obj[k]["add_s_auc"] = v
    names = OBJECT_NAMES.get(dataset.name, {})
    n_t_obj = defaultdict(int)
    for g, n in zip(score.g_obj, score.n_valid):
        n_t_obj[int(g)] += int(n)
    per_object = {
        str(o): {"name": names.get(int(o)), "n_targets": n_t_obj[int(o)], **_mean3(per_obj[o])} for o in sorted(per_obj)
    }
    per_scene_out = {str(s): _mean3(per_scene[s]) for s in sorted(per_scene)}
    return {
        "ar": ar,
        "recalls": rec,
        "extra": extra,
        "per_object": per_object,
        "per_scene": per_scene_out,
        "n_targets": int(score.n_valid.sum()),
    }
