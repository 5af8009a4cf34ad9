"""``evaluate``: BOP19 scoring of a results CSV with the bundled scorers.

Reproduces the official toolkit (scripts/eval_bop19_pose.py with n_top = -1, visib_gt_min = -1,
plus eval_calc_errors.py / eval_calc_scores.py for ad, add, adi at 0.1 x diameter): selection
(:mod:`.selection`), raw errors (:mod:`.pose_errors`, :mod:`.vsd_stage`, split by image over
``workers`` processes by :mod:`.parallel`), matching and recalls (:mod:`.scoring`). Also reported:
ADD(-S) AUC over 0-10 cm, per-object and per-scene breakdowns, timings and peak memory.
"""

from __future__ import annotations

import resource
import time
from collections import defaultdict
from typing import Sequence

import numpy as np

from ..errors import BopInputError
from ..formats.dataset import BopDataset
from ..formats.submission import average_time_per_image
from .constants import ALL_ERRORS, DEFAULT_ERRORS
from .parallel import parallel_errors
from .report import warm_plotting, write_outputs
from .scoring import score_errors
from .selection import build_groups, foreign_obj_rows, load_estimates


def _memory_mb(workers_mem: dict) -> dict:
    """Peak memory in MB: the main process, the largest worker, and the total estimate = main + each
    worker's growth above the pages it shares with the main process after the fork."""
    main = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB
    return {
        "main": round(main, 1),
        "largest_worker": round(workers_mem["largest_worker"] / 2**20, 1),
        "total_estimate": round(main + workers_mem["workers_growth"] / 2**20, 1),
    }


def evaluate(
    dataset: BopDataset,
    estimates_or_csv,
    out_dir=None,
    *,
    targets_filename: str = "test_targets_bop19.json",
    errors: Sequence[str] = DEFAULT_ERRORS,
    device=None,
    progress: bool = True,
    method: str | None = None,
    workers: int = 1,
) -> dict:
    """Score estimates (a CSV path or a list of :class:`~..submission.Estimate`) with the BOP19
    protocol; returns the scores dict (toolkit keys ``bop19_average_recall[_vsd|_mssd|_mspd]``,
    ``bop19_average_time_per_image``, plus ``add_s_0.1d`` / ``add_0.1d`` / ``adi_0.1d`` (as asked by
    ``errors``), ``add_s_auc``, ``per_object``, ``per_scene``, ``recalls``, counts, ``timings_s``
    and ``peak_rss_mb``) and writes the outputs to ``out_dir``. ``workers`` > 1 computes the errors
    in that many processes split by image (the same scores for any number)."""
    unknown = set(errors) - set(ALL_ERRORS)
    if unknown:
        raise BopInputError(f"unknown error type(s) {sorted(unknown)} (known: {', '.join(ALL_ERRORS)})")
    errors = tuple(e for e in ALL_ERRORS if e in errors)
    timings = defaultdict(float)
    t_all = time.perf_counter()
    ests, csv_path = load_estimates(estimates_or_csv)
    foreign = foreign_obj_rows(dataset, ests, csv_path)
    groups, pairs = build_groups(dataset, ests, dataset.targets(targets_filename))
    timings["loading"] += time.perf_counter() - t_all
    err, timings, mem = parallel_errors(
        dataset,
        pairs,
        errors,
        device,
        max(1, int(workers)),
        progress,
        timings,
        while_waiting=warm_plotting if out_dir is not None else None,
    )
    t0 = time.perf_counter()
    sc = score_errors(dataset, groups, pairs, err, errors)
    timings["matching"] += time.perf_counter() - t0
    ar = sc["ar"]
    scores = {f"bop19_average_recall_{k}": ar[k] for k in ("vsd", "mssd", "mspd") if k in ar}
    if all(k in ar for k in ("vsd", "mssd", "mspd")):
        scores["bop19_average_recall"] = float(np.mean([ar["vsd"], ar["mssd"], ar["mspd"]]))
    scores["bop19_average_time_per_image"] = average_time_per_image(ests)
    scores.update(sc["extra"])
    timings["total"] = time.perf_counter() - t_all
    n_skipped = int(timings.pop("vsd_skipped_pairs", 0))
    scores.update(
        {
            "dataset": dataset.name,
            "split": dataset.split_name,
            "method": method or (csv_path.stem.split("_")[0] if csv_path is not None else None),
            "results_file": str(csv_path) if csv_path is not None else None,
            "n_targets": sc["n_targets"],
            "n_estimates": len(ests),
            "n_estimates_scored": int(sum(len(g.est_idx) for g in groups)),
            # rows whose obj_id is not an object of the dataset (ignored, as the toolkit does)
            "n_estimates_foreign_obj": int(sum(foreign.values())),
            "foreign_obj_ids": {str(k): v for k, v in sorted(foreign.items())},
            "n_vsd_pairs_not_rendered": n_skipped,
            "workers": max(1, int(workers)),
            "per_object": sc["per_object"],
            "per_scene": sc["per_scene"],
            "recalls": {k: [float(x) for x in v] for k, v in sc["recalls"].items()},
            "timings_s": {k: round(float(v), 4) for k, v in timings.items()},
            "peak_rss_mb": _memory_mb(mem),
        }
    )
    if out_dir is not None:
        write_outputs(scores, out_dir)
    return scores
