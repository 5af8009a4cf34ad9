"""BOP 2024 6D-detection scoring of a results CSV (``scores_bop24.json``), and its command line.

Reproduces the official toolkit's ``scripts/eval_bop24_pose.py`` (thodan/bop_toolkit, commit
cea62d6, with ``eval_calc_errors.py`` and ``eval_calc_scores.py`` in ``--eval_mode=detection``):

- targets: ``test_targets_bop24.json``, a list of images {scene_id, im_id} (no objects);
- per image only the 100 best-scored estimates count (200 for xyzibd; ties in file order);
  estimates of images that are not targets, and of objects without a GT instance in the image,
  are not scored at all (they are neither true nor false positives: the toolkit's behaviour);
- errors against every GT instance of the same object in the image: MSSD (mm; infinite when
  ||te - tg|| >= diameter), MSPD (px, x 640 / image width), symmetries with
  max_sym_disc_step 0.01 (:mod:`.metrics.errors`, :mod:`.metrics.symmetries`);
- thresholds: MSSD 0.05:0.05:0.5 x diameter (``mssd``) and 2:2:20 mm (``mssd_mm``), MSPD
  5:5:50 px (``mspd``); matching and AP: :mod:`.metrics.detection` (visib_gt_min 0.1: less
  visible GTs can be matched but their estimates are ignored, and they are no positives);
- mAP of an error type = mean over the objects with at least one positive of the mean AP over
  its thresholds. ``bop24_mAP`` = mean(mAP_mssd, mAP_mspd); ``bop25_mAP`` = mAP_mssd;
  ``bop25_mAP_mm`` = mAP_mssd_mm; ``bop24_average_time_per_image`` over the kept estimates' images
  (-1 when any time is negative).

``scores_bop24.json`` holds exactly the toolkit's seven keys; ``scores_bop24_details.json`` adds
per-object APs and counts.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from bop_oneviewall.io import atomic_write_text

from ..errors import BopInputError
from ..formats.dataset import BopDataset, read_image_targets
from ..formats.submission import Estimate, read_csv
from ..metrics import errors as perr
from ..metrics.detection import cap_per_image, detection_ap, greedy_match_estimates
from ..metrics.symmetries import symmetry_transformations
from .args import add_scoring_inputs
from .publish import Staging
from .selection import foreign_obj_rows, image_gts

# thresholds exactly as the toolkit builds them (np.arange floats, e.g. 0.15000000000000002)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_MM_THRESHOLDS = np.arange(2, 21, 2).astype(np.float64)
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)
VISIB_GT_MIN = 0.1
MAX_ESTIMATES_PER_IMAGE = 100
MAX_SYM_DISC_STEP = 0.01
SCORE_KEYS = (
    "bop24_average_time_per_image",
    "bop24_mAP",
    "bop24_mAP_mspd",
    "bop24_mAP_mssd",
    "bop24_mAP_mssd_mm",
    "bop25_mAP",
    "bop25_mAP_mm",
)


def _time_per_image(ests: list[Estimate]) -> float:
    """The toolkit's check_consistent_timings + mean: first time per image (in the kept order);
    a time differing by more than 1e-3 s within an image is an error; -1 when any time < 0."""
    times: dict[tuple[int, int], float] = {}
    available = True
    for e in ests:
        if e.time < 0:
            available = False
            continue
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > 0.001:
            raise BopInputError(
                f"scene {e.scene_id}, image {e.im_id}: the time differs between estimates "
                "(every estimate of one image must carry the same time, within 1e-3 s)"
            )
        times.setdefault(key, e.time)
    return float(np.mean(list(times.values()))) if available and times else -1.0


def _scored_entries(dataset: BopDataset, ests: list[Estimate], targets: dict[int, list[int]]):
    """The toolkit's error entries: per target image, per object with a GT there (order of first
    appearance in scene_gt), the kept estimates of that object (best first). Returns the entries
    [(scene, im, obj, est index)] and the GT lists per image."""
    by_key: dict[tuple[int, int, int], list[int]] = {}
    for i, e in enumerate(ests):
        by_key.setdefault((e.scene_id, e.im_id, e.obj_id), []).append(i)
    entries, gts_of = [], {}
    for scene_id, im_ids in targets.items():
        for im_id in im_ids:
            gts = image_gts(dataset, scene_id, im_id)
            gts_of[(scene_id, im_id)] = gts
            for obj_id in dict.fromkeys(g.obj_id for g in gts):
                entries += [(scene_id, im_id, obj_id, i) for i in by_key.get((scene_id, im_id, obj_id), [])]
    return entries, gts_of


def mssd_pointwise(R_e, t_e, R_g, t_g, pts, sym_R, sym_t) -> torch.Tensor:
    """(N,) MSSD in mm computed in the toolkit's order (pose_error.mssd): both posed point sets
    first, then max over vertices of the distance, min over symmetries (R_gs = R_g R_s,
    t_gs = R_g t_s + t_g). The same value as :func:`.metrics.errors.mssd` up to rounding, but
    rounded like the toolkit, which decides estimates whose error sits exactly on a threshold
    (e.g. a pure 6 mm shift against the 6 mm threshold)."""
    dev = pts.device
    sR = torch.as_tensor(sym_R, dtype=torch.float64, device=dev)
    st = torch.as_tensor(sym_t, dtype=torch.float64, device=dev)
    out = torch.empty(R_e.shape[0], dtype=torch.float64, device=dev)
    step = max(1, perr.CHUNK_ELEMS // max(sR.shape[0] * pts.shape[0], 1))
    for s in range(0, R_e.shape[0], step):
        sl = slice(s, s + step)
        pe = pts @ R_e[sl].transpose(1, 2) + t_e[sl][:, None]  # (n, V, 3)
        Rgs = R_g[sl][:, None] @ sR[None]  # (n, S, 3, 3)
        tgs = (R_g[sl][:, None] @ st[None, :, :, None]).squeeze(-1) + t_g[sl][:, None]
        pg = pts @ Rgs.transpose(-1, -2) + tgs[:, :, None]  # (n, S, V, 3)
        d = torch.linalg.norm(pe[:, None] - pg, dim=-1)
        out[sl] = d.amax(dim=-1).amin(dim=-1)
    return out


def _mssd_like_toolkit(R_e, t_e, R_g, t_g, pts, sym_R, sym_t, diameter: float) -> torch.Tensor:
    """MSSD (mm) by the fast formula, recomputed with :func:`mssd_pointwise` where it lies within
    1e-9 relative of a threshold (mm, or a fraction x ``diameter``): only there can rounding decide."""
    v = perr.mssd(R_e, t_e, R_g, t_g, pts, sym_R, sym_t)
    th = torch.as_tensor(
        np.concatenate([MSSD_MM_THRESHOLDS, MSSD_THRESHOLDS * float(diameter)]), dtype=torch.float64, device=v.device
    )
    near = ((v[:, None] - th[None]).abs() <= 1e-9 * th[None]).any(dim=1).nonzero().squeeze(1)
    if near.numel():
        v[near] = mssd_pointwise(R_e[near], t_e[near], R_g[near], t_g[near], pts, sym_R, sym_t)
    return v


def _pair_errors(dataset: BopDataset, ests, entries, gts_of, device) -> tuple[dict, list]:
    """MSSD (mm, inf rule) and MSPD (px, x 640 / width) of every (entry, GT of its object) pair.
    Returns {"mssd": (P,), "mspd": (P,)} and the pairs [(entry index, gt index in image)]."""
    pairs = [(k, g.gt_id) for k, (s, i, o, _) in enumerate(entries) for g in gts_of[(s, i)] if g.obj_id == o]
    P = len(pairs)
    err = {"mssd": np.full(P, np.inf), "mspd": np.full(P, np.inf)}
    if P == 0:
        return err, pairs
    pk = np.array([p[0] for p in pairs])
    p_obj = np.array([entries[k][2] for k in pk])
    width = float(dataset.params.im_size[0])
    for obj_id in np.unique(p_obj):
        sel = np.nonzero(p_obj == obj_id)[0]
        info = dataset.models_info.get(int(obj_id))
        if info is None:
            raise BopInputError(f"object {obj_id} has no entry", dataset.models_dir(True) / "models_info.json")
        pts = torch.as_tensor(dataset.model(int(obj_id), eval_models=True).vertices, dtype=torch.float64, device=device)
        sR, st = symmetry_transformations(info, MAX_SYM_DISC_STEP)
        ent = [entries[pk[j]] for j in sel]
        gt = [gts_of[(e[0], e[1])][pairs[j][1]] for e, j in zip(ent, sel)]
        Re = torch.as_tensor(np.stack([ests[e[3]].R for e in ent]), device=device)
        te = torch.as_tensor(np.stack([ests[e[3]].t for e in ent]), device=device)
        Rg = torch.as_tensor(np.stack([g.R for g in gt]), device=device)
        tg = torch.as_tensor(np.stack([g.t for g in gt]), device=device)
        K = torch.as_tensor(np.stack([dataset.scene(e[0]).K(e[1]) for e in ent]), device=device)
        ov = perr.spheres_overlap(te, tg, info.diameter).nonzero().squeeze(1)
        v = torch.full((len(sel),), math.inf, dtype=torch.float64, device=device)
        if ov.numel():
            v[ov] = _mssd_like_toolkit(Re[ov], te[ov], Rg[ov], tg[ov], pts, sR, st, info.diameter)
        err["mssd"][sel] = v.cpu().numpy()
        err["mspd"][sel] = (640.0 / width) * perr.mspd(Re, te, Rg, tg, K, pts, sR, st).cpu().numpy()
    return err, pairs


def _match_all(entries, pairs, gts_of, values: np.ndarray, thresholds: np.ndarray):
    """(N, T) int: gt_id matched by each entry at each threshold (-1: none), groups = (image, object)."""
    groups: dict[tuple[int, int, int], list[int]] = {}
    for k, (s, i, o, _) in enumerate(entries):
        groups.setdefault((s, i, o), []).append(k)
    col: dict[tuple[int, int], int] = {}  # (entry, gt_id) -> pair index
    for j, (k, g) in enumerate(pairs):
        col[(k, g)] = j
    keys = list(groups)
    E = max([len(v) for v in groups.values()] + [1])
    gt_ids = [[g.gt_id for g in gts_of[(s, i)] if g.obj_id == o] for (s, i, o) in keys]
    M = max([len(v) for v in gt_ids] + [1])
    block = np.full((len(keys), E, M), np.inf)
    for gi, key in enumerate(keys):
        for e, k in enumerate(groups[key]):
            for m, g in enumerate(gt_ids[gi]):
                block[gi, e, m] = values[col[(k, g)]]
    cols = greedy_match_estimates(block, thresholds)  # (G, T, E)
    out = np.full((len(entries), len(thresholds)), -1, dtype=np.int64)
    for gi, key in enumerate(keys):
        for e, k in enumerate(groups[key]):
            c = cols[gi, :, e]
            out[k] = np.where(c >= 0, np.array(gt_ids[gi] + [-1])[c], -1)
    return out


def _map_of(entries, ests, gts_of, matched: np.ndarray, obj_ids: Sequence[int], visib_gt_min: float):
    """mAP over objects (with >= 1 positive) of the mean AP over thresholds; also per object."""
    e_obj = np.array([e[2] for e in entries], dtype=np.int64)
    e_score = np.array([ests[e[3]].score for e in entries], dtype=np.float64)
    vis_of = {(s, i, g.gt_id): g.visib_fract for (s, i), gts in gts_of.items() for g in gts}
    e_vis = np.full(matched.shape, -1.0)
    for k, (s, i, _, _) in enumerate(entries):
        for t in range(matched.shape[1]):
            if matched[k, t] >= 0:
                e_vis[k, t] = vis_of[(s, i, int(matched[k, t]))]
    per_obj, n_pos = {}, {}
    for obj_id in obj_ids:
        n = sum(1 for gts in gts_of.values() for g in gts if g.obj_id == obj_id and g.visib_fract >= visib_gt_min)
        n_pos[int(obj_id)] = n
        if n == 0:
            continue
        sel = e_obj == obj_id
        aps = []
        for t in range(matched.shape[1]):
            hit = matched[sel, t] >= 0
            visible = e_vis[sel, t] >= visib_gt_min
            aps.append(detection_ap(e_score[sel], hit & visible, hit & ~visible, n))
        per_obj[int(obj_id)] = float(np.mean(aps))
    m = float(np.mean(list(per_obj.values()))) if per_obj else math.nan
    return m, per_obj, n_pos


def _load(estimates_or_csv):
    if isinstance(estimates_or_csv, (str, Path)):
        return read_csv(estimates_or_csv), Path(estimates_or_csv)
    return [e if isinstance(e, Estimate) else Estimate(**e) for e in estimates_or_csv], None


def evaluate_bop24(
    dataset: BopDataset,
    csv_or_estimates,
    out_dir=None,
    *,
    targets_filename: str = "test_targets_bop24.json",
    device=None,
    max_estimates_per_image: int | None = None,
    visib_gt_min: float = VISIB_GT_MIN,
) -> dict:
    """Score estimates (a CSV path or a list of :class:`~.submission.Estimate`) on the BOP 2024 6D
    detection task. Returns the toolkit's keys (:data:`SCORE_KEYS`) plus ``per_object`` ({error type:
    {obj_id: mAP over thresholds}}), ``n_positives``, ``n_estimates`` and ``n_estimates_scored``;
    writes ``scores_bop24.json`` (toolkit keys only) and ``scores_bop24_details.json`` to ``out_dir``.

    ``max_estimates_per_image``: default 100 (the toolkit's; 200 for xyzibd)."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    ests, csv_path = _load(csv_or_estimates)
    foreign = foreign_obj_rows(dataset, ests, csv_path)  # ignored below (no GT of theirs), counted here
    cap = max_estimates_per_image or (200 if dataset.name == "xyzibd" else MAX_ESTIMATES_PER_IMAGE)
    kept = [ests[i] for i in cap_per_image([(e.scene_id, e.im_id) for e in ests], [e.score for e in ests], cap)]
    avg_time = _time_per_image(kept)
    targets = read_image_targets(dataset, targets_filename)
    entries, gts_of = _scored_entries(dataset, kept, targets)
    err, pairs = _pair_errors(dataset, kept, entries, gts_of, dev)
    diam = np.array([dataset.models_info[entries[k][2]].diameter for k, _ in pairs], dtype=np.float64)
    settings = {
        "mssd": (err["mssd"] / diam if pairs else err["mssd"], MSSD_THRESHOLDS),
        "mssd_mm": (err["mssd"], MSSD_MM_THRESHOLDS),
        "mspd": (err["mspd"], MSPD_THRESHOLDS),
    }
    obj_ids = dataset.params.obj_ids
    maps, per_object, n_pos = {}, {}, {}
    for name, (values, th) in settings.items():
        matched = _match_all(entries, pairs, gts_of, values, th)
        maps[name], per_object[name], n_pos = _map_of(entries, kept, gts_of, matched, obj_ids, visib_gt_min)
    if not per_object["mssd"]:
        raise BopInputError(
            f"no GT instance with visib_fract >= {visib_gt_min} in the target images", dataset.root / targets_filename
        )
    scores = {
        "bop24_average_time_per_image": avg_time,
        "bop24_mAP": float(np.mean([maps["mssd"], maps["mspd"]])),
        "bop24_mAP_mspd": maps["mspd"],
        "bop24_mAP_mssd": maps["mssd"],
        "bop24_mAP_mssd_mm": maps["mssd_mm"],
        "bop25_mAP": maps["mssd"],
        "bop25_mAP_mm": maps["mssd_mm"],
    }
    details = dict(scores)
    details.update(
        {
            "dataset": dataset.name,
            "split": dataset.split_name,
            "results_file": str(csv_path) if csv_path is not None else None,
            "per_object": {k: {str(o): v for o, v in d.items()} for k, d in per_object.items()},
            "n_positives": {str(o): n for o, n in n_pos.items()},
            "n_estimates": len(ests),
            "n_estimates_kept": len(kept),
            "n_estimates_scored": len(entries),
            "n_estimates_foreign_obj": int(sum(foreign.values())),
            "foreign_obj_ids": {str(k): v for k, v in sorted(foreign.items())},
        }
    )
    if out_dir is not None:  # the two files as one set (eval.publish): both or neither
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        staging = Staging(out)
        try:
            atomic_write_text(staging.path("scores_bop24.json"), json.dumps(scores, indent=2, sort_keys=True) + "\n")
            atomic_write_text(staging.path("scores_bop24_details.json"), json.dumps(details, indent=2) + "\n")
            staging.publish()
        finally:
            staging.discard()
    return details


# ---------------------------------------------------------------------------------------------
# command line (hook: ``bop-oneviewall eval --task bop24``, or ``python -m bop_toolkit_adapter.eval.bop24``)
# ---------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of the BOP24 scorer (the same names as ``bop-oneviewall eval``)."""
    return add_scoring_inputs(p, "test_targets_bop24.json")


def main_bop24(args) -> int:
    """Validate the CSV (as ``check``), score it (``evaluation.evaluate_run``), publish the outputs
    into ``--out`` as one set (eval.publish: the folder locked, both files or neither), print the
    toolkit's keys. Exit
    status: 0 scored; 1 the CSV fails the check or nothing of it is scored (nothing written);
    BopInputError (2) for bad input or a locked ``--out``.

    ``args``: the namespace of :func:`add_arguments`, or of ``bop-oneviewall eval`` (a ``--targets``
    left at the BOP19 default means ``test_targets_bop24.json``; a missing ``device`` means CPU)."""
    from .evaluation import EvalOptions, score_into

    targets = getattr(args, "targets", None)
    if not targets or targets == "test_targets_bop19.json":
        targets = "test_targets_bop24.json"
    ds = BopDataset(args.dataset, args.bop_path, split=getattr(args, "split", "test"))
    options = EvalOptions(task="bop24", targets=targets, device=getattr(args, "device", None), check_csv=True)
    scores = score_into(ds, args.results, args.out, options, f"in an image of {targets}")
    if scores is None:
        return 1
    for k in SCORE_KEYS:
        print(f"{k}: {scores[k]:.6f}")
    print(f"wrote {Path(args.out) / 'scores_bop24.json'}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    """``python -m bop_toolkit_adapter.eval.bop24 ...``; bad input exits 2 with the message."""

    args = add_arguments(argparse.ArgumentParser(prog="eval_bop24", description=__doc__.split("\n")[0])).parse_args(
        argv
    )
    from ..integrity.interrupt import sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():
            return main_bop24(args)
    except BopInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: nothing was written to {args.out}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(cli())
