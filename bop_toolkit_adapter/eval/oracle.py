"""The best-of-K oracle of a results CSV: per target, the estimate the bundled BOP19 scorer itself
would rate best, what AR the CSV would reach if its score had always ranked that one first.

Each estimate's *quality* is its own recall against its target's valid GT instances, from the
bundled scorer's per-pair errors (eval.parallel.parallel_errors, the same VSD / MSSD / MSPD errors
and thresholds as the BOP19 score):

    quality = mean(share of the 10 x 10 (tau, threshold) VSD pairs with e_VSD < threshold,
                   share of the 10 MSSD thresholds with e_MSSD / diameter < threshold,
                   share of the 10 MSPD thresholds with e_MSPD * 640 / W < threshold)

taking, per estimate, the best of its target's valid GTs (0 when the target has none; NaN for an
estimate of no target). An estimate of quality 1 is correct at every threshold; a target's AR
contribution when it alone is kept is its quality. The oracle CSV scores each estimate
``quality + 1e-6 * score`` (the run's own order breaks ties) and is scored by the same bundled
scorer: ``oracle AR - AR`` is what the CSV's selection loses, ``1 - oracle AR`` what the
estimates themselves lose.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import replace

import numpy as np

from ..formats.dataset import BopDataset
from ..metrics.matching import valid_gt_ids
from .constants import MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_THRESHOLDS
from .core import evaluate
from .parallel import parallel_errors
from .selection import _pairs, image_gts, load_estimates

QUALITY_ERRORS = ("vsd", "mssd", "mspd")


def estimate_quality(dataset: BopDataset, estimates_or_csv, targets_filename: str, workers: int = 1) -> np.ndarray:
    """(E,) quality of every estimate (module docstring), in the order of the estimates (the CSV's
    rows); NaN for an estimate whose (image, object) is not a target."""
    ests, _ = load_estimates(estimates_or_csv)
    by_key: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    for i, e in enumerate(ests):
        by_key[(e.scene_id, e.im_id, e.obj_id)].append(i)
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for tg in dataset.targets(targets_filename):
        by_image.setdefault((tg.scene_id, tg.im_id), {})[tg.obj_id] = tg.inst_count
    quality = np.full(len(ests), np.nan)
    rows = []
    for (scene_id, im_id), inst in by_image.items():
        gts = image_gts(dataset, scene_id, im_id)
        valid = valid_gt_ids([g.obj_id for g in gts], [g.visib_fract for g in gts], inst)
        for obj_id in inst:
            cand = by_key.get((scene_id, im_id, obj_id), [])
            quality[cand] = 0.0
            gt_ids = [g for g in valid if gts[g].obj_id == obj_id]
            rows += [(0, 0, 0, ei, obj_id, scene_id, im_id, g) for ei in cand for g in gt_ids]
    if not rows:
        return quality
    pairs = _pairs(dataset, ests, rows)
    err, _, _ = parallel_errors(dataset, pairs, QUALITY_ERRORS, workers=max(1, int(workers)))
    W, _ = dataset.params.im_size
    diam = np.array([dataset.models_info[int(o)].diameter for o in pairs.obj], dtype=np.float64)
    q_vsd = (err["vsd"][:, :, None] < VSD_THRESHOLDS[None, None, :]).mean((1, 2))
    q_mssd = ((err["mssd"] / diam)[:, None] < MSSD_THRESHOLDS[None, :]).mean(1)
    q_mspd = (((640.0 / W) * err["mspd"])[:, None] < MSPD_THRESHOLDS[None, :]).mean(1)
    q_pair = (q_vsd + q_mssd + q_mspd) / 3.0
    np.maximum.at(quality, pairs.est, q_pair)
    return quality


def oracle_estimates(estimates_or_csv, quality: np.ndarray) -> list:
    """The estimates re-scored ``quality + 1e-6 * score`` (0 for NaN quality)."""
    ests, _ = load_estimates(estimates_or_csv)
    q = np.nan_to_num(np.asarray(quality, dtype=np.float64), nan=0.0)
    return [replace(e, score=float(qi + 1e-6 * e.score)) for e, qi in zip(ests, q)]


def oracle_scores(
    dataset: BopDataset, estimates_or_csv, targets_filename: str, workers: int = 1, out_dir=None
) -> tuple[dict, dict, np.ndarray]:
    """(scores of the estimates as they are, scores of their oracle ranking, per-estimate quality),
    both scores dicts from the bundled BOP19 scorer (eval.core.evaluate) on ``targets_filename``."""
    ests, _ = load_estimates(estimates_or_csv)
    quality = estimate_quality(dataset, ests, targets_filename, workers)
    kw = dict(targets_filename=targets_filename, progress=False, workers=workers)
    as_run = evaluate(dataset, ests, None if out_dir is None else f"{out_dir}/as_run", **kw)
    best = evaluate(dataset, oracle_estimates(ests, quality), None if out_dir is None else f"{out_dir}/oracle", **kw)
    return as_run, best, quality
